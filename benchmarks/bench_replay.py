"""Replay speed and memory against the floor of the pipeline's work (issue 22 item 4), in one run.

For each log length (``--lengths``, factors of the sample's length):

  * floor: a plain loop over the same log, in this process, on one core: every frame read
    (fieldeval's frame reader, which slices the JPEG out of the CDR), decoded at half size
    (``cv2.imdecode(IMREAD_REDUCED_COLOR_2)``) and run through a lean ExG + Otsu +
    connected-components pass (``cv2.transform`` for ExG = 2G - R - B, saturated to uint8,
    ``cv2.threshold(THRESH_OTSU)``, ``cv2.connectedComponentsWithStats``). Its read / decode /
    detect seconds are reported apart;
  * replay: ``fieldeval run LOG --quiet`` as a whole process (start-up, imports, numba kernels,
    outputs and the registry all in), on one core: wall and CPU seconds, x real time (log
    seconds / wall seconds), peak RSS (``ru_maxrss`` of the child from ``wait4``: the largest
    of it and the processes it reaped), and floor / replay (1.0 = the replay costs no more
    than its frames' decode and detection);
  * with ``--jobs N`` (default 2), on all cores: ``fieldeval run LOG -j N`` (frame workers)
    against one process, and ``--many M`` (default 8) links to the same log under M names
    replayed by one ``fieldeval run L1 .. LM --out D`` with ``-j N`` against ``-j 1`` (each
    log has its own output folder and stage cache there, so every replay is cold). The 8 logs
    are copies of one log (links), as benchmarks/bench_executors.py links the sample logs.

Times are wall seconds unless said (CPU = user + system of the process and its reaped
children). ``--repeat R`` takes the fastest of R runs of each timing. On a shared machine every
figure is noisy: compare figures only within one run of this script.

Logs are made once with ``fieldeval simulate --scenario S --length-factor N --width W --height H
--fps F`` into ``--logs`` and reused (the 16x one takes minutes to generate).

Usage:
    .venv/bin/python benchmarks/bench_replay.py [--lengths 1,4,16] [--jobs 2] [--many 8] [--repeat 1]
        [--scenario zhou2021_E2] [--width 640 --height 480 --fps 30] [--logs /tmp/fieldeval-bench] [--json OUT]
        [--baseline TREE]   # e.g. git worktree add /tmp/old <commit>: both trees, length by length
Targets (issue 22, 16x log): floor / replay >= 0.8; -j 2 on one log >= 1.6x; 8 logs -j 2 >= 1.8x;
peak RSS 16x <= 1.1 x 1x.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TARGETS = {"floor_over_replay": 0.8, "frame_workers_speed_up": 1.6, "many_logs_speed_up": 1.8, "rss_over_1x": 1.1}


def first_cpu(cpus: set[int] | None) -> set[int] | None:
    return {min(cpus)} if cpus else None


def fieldeval_cmd() -> list[str]:
    """What the ``fieldeval`` console script runs, with this interpreter (so that PYTHONPATH
    and the current folder pick the same fieldeval as this process)."""
    return [sys.executable, "-c", "import sys; from fieldeval.cli import main; sys.exit(main())"]


def make_log(args, factor: float) -> Path:
    path = Path(args.logs) / f"{args.scenario}_{factor:g}x_{args.width}x{args.height}_{args.fps:g}fps.mcap"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".partial.mcap")
        subprocess.run([*fieldeval_cmd(), "simulate", "--scenario", args.scenario, "--length-factor", f"{factor:g}",
                        "--width", str(args.width), "--height", str(args.height), "--fps", f"{args.fps:g}",
                        "--out", str(tmp)], check=True, stdout=subprocess.DEVNULL)
        tmp.rename(path)
    return path


def log_span_s(path: Path) -> tuple[float, int]:
    """(duration in s, frames) of a log."""
    from fieldeval.logs.reader import open_log

    with open_log(path) as log:
        frames = log.topics()["/camera/image/compressed"].message_count
        return (log.end_ns - log.start_ns) / 1e9, frames


#: Source tree whose fieldeval the replays run (``--baseline``; None: the one this process imports).
TREE: list[Path | None] = [None]


def fieldeval_run(logs: list[Path], jobs: int, cpus: set[int] | None) -> dict:
    """``fieldeval run LOG... --quiet -j jobs`` in a fresh process on ``cpus``, into a fresh
    output folder: wall s, CPU s and peak RSS (MiB) of that process."""
    env = {**os.environ, "PYTHONPATH": str(TREE[0] or REPO)}   # run outside the repository: only this tree is seen
    with tempfile.TemporaryDirectory() as out:
        pin = (lambda: os.sched_setaffinity(0, cpus)) if cpus else None
        t0 = time.perf_counter()
        p = subprocess.Popen([*fieldeval_cmd(), "run", *map(str, logs), "--out", out, "--quiet", "-j", str(jobs)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, preexec_fn=pin, env=env, cwd=out)
        err = p.stderr.read().decode(errors="replace")   # drained as it runs: a full pipe would block the run
        _, status, usage = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        p.stderr.close()
        p.returncode = os.waitstatus_to_exitcode(status)
        if p.returncode != 0:
            raise SystemExit(f"fieldeval run {logs[0]} ... failed ({p.returncode}): {err[-2000:]}")
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime, "rss_mib": usage.ru_maxrss / 1024}


def fastest(repeat: int, fn, *a) -> dict:
    """The run of ``fn(*a)`` with the smallest wall time out of ``repeat``."""
    return min((fn(*a) for _ in range(max(1, repeat))), key=lambda r: r["wall_s"])


def floor_loop(path: Path) -> dict:
    """The floor: read every frame, decode it at half size, lean ExG + Otsu + connected
    components with OpenCV. Wall seconds of each part, and what it found (so nothing is
    optimized away)."""
    import cv2
    import numpy as np

    from fieldeval.logs import images
    from fieldeval.logs.reader import open_log

    cv2.setNumThreads(1)
    exg = np.array([[-1.0, 2.0, -1.0]], np.float32)        # BGR -> 2G - R - B
    t_read = t_dec = t_det = 0.0
    n_frames = n_blobs = 0
    t0 = time.perf_counter()
    with open_log(path) as log:
        frames = images.iter_frames(log)
        while True:
            a = time.perf_counter()
            frame = next(frames, None)
            b = time.perf_counter()
            t_read += b - a
            if frame is None:
                break
            img = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_REDUCED_COLOR_2)
            c = time.perf_counter()
            g = cv2.transform(img, exg)
            _, mask = cv2.threshold(g, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
            n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
            n_blobs += int(np.count_nonzero(stats[1:, cv2.CC_STAT_AREA] >= 10))
            d = time.perf_counter()
            t_dec += c - b
            t_det += d - c
            n_frames += 1
    return {"wall_s": time.perf_counter() - t0, "read_s": t_read, "decode_s": t_dec, "detect_s": t_det,
            "frames": n_frames, "blobs": n_blobs}


def many_logs(path: Path, copies: int, jobs: int, cpus: set[int] | None, repeat: int) -> dict:
    """``copies`` links to one log replayed by one ``fieldeval run`` with ``-j jobs`` and ``-j 1``."""
    with tempfile.TemporaryDirectory() as tmp:
        links = []
        for k in range(copies):
            links.append(Path(tmp) / f"{path.stem}_{k}.mcap")
            os.symlink(path.resolve(), links[-1])
        one = fastest(repeat, fieldeval_run, links, 1, cpus)
        par = fastest(repeat, fieldeval_run, links, jobs, cpus)
    return {"logs": copies, "jobs": jobs, "one_process_s": one["wall_s"], "jobs_s": par["wall_s"],
            "speed_up": one["wall_s"] / par["wall_s"]}


def one_length(args, factor: float, log: Path, all_cpus: set[int] | None) -> dict:
    dur, frames = log_span_s(log)
    floor = min((floor_loop(log) for _ in range(max(1, args.repeat))), key=lambda r: r["wall_s"])
    rep = fastest(args.repeat, fieldeval_run, [log], 1, first_cpu(all_cpus))
    row = {"length_factor": factor, "log": log.name, "frames": frames, "duration_s": dur, "floor": floor,
           "replay": rep, "floor_over_replay": floor["wall_s"] / rep["wall_s"], "x_realtime": dur / rep["wall_s"],
           "floor_ms_per_frame": 1e3 * floor["wall_s"] / max(frames, 1)}
    if args.jobs > 1:
        one = fastest(args.repeat, fieldeval_run, [log], 1, all_cpus)
        par = fastest(args.repeat, fieldeval_run, [log], args.jobs, all_cpus)
        row["frame_workers"] = {"jobs": args.jobs, "one_process_s": one["wall_s"], "jobs_s": par["wall_s"],
                                "speed_up": one["wall_s"] / par["wall_s"], "x_realtime": dur / par["wall_s"],
                                "rss_mib": par["rss_mib"]}
        if args.many > 1:
            row["many_logs"] = many_logs(log, args.many, args.jobs, all_cpus, args.repeat)
    return row


def print_table(res: dict) -> None:
    rows, jobs = res["lengths"], res["jobs"]
    one_log, many = f"-j{jobs} 1 log", f"{res['many']} logs -j{jobs}"
    print(f"\n{'length':>6} {'frames':>6} {'log s':>6} | {'floor s':>7} {'read':>5} {'dec':>5} {'det':>5} | "
          f"{'replay s':>8} {'CPU s':>6} {'floor/rep':>9} {'x real':>6} {'RSS MiB':>7} {'/1x':>5} | "
          f"{one_log:>10} {many:>12}")
    for r in rows:
        f, p = r["floor"], r["replay"]
        fw = r.get("frame_workers")
        ml = r.get("many_logs")
        print(f"{r['length_factor']:6g} {r['frames']:6d} {r['duration_s']:6.1f} | {f['wall_s']:7.2f} {f['read_s']:5.2f} "
              f"{f['decode_s']:5.2f} {f['detect_s']:5.2f} | {p['wall_s']:8.2f} {p['cpu_s']:6.2f} "
              f"{r['floor_over_replay']:9.2f} {r['x_realtime']:6.1f} {p['rss_mib']:7.0f} {r['rss_over_first']:5.2f} | "
              + (f"{fw['speed_up']:9.2f}x" if fw else f"{'-':>10}") + " "
              + (f"{ml['speed_up']:11.2f}x" if ml else f"{'-':>12}"))
    for r in rows:
        if "frame_workers" in r:
            fw, ml = r["frame_workers"], r.get("many_logs")
            print(f"{r['length_factor']:g}x, all {res['cpus']} cores: one process {fw['one_process_s']:.2f} s, -j {jobs} "
                  f"{fw['jobs_s']:.2f} s" + (f"; {ml['logs']} logs: -j 1 {ml['one_process_s']:.2f} s, -j {jobs} "
                                              f"{ml['jobs_s']:.2f} s" if ml else ""))
    print("targets (16x log): " + ", ".join(f"{k} {'>=' if k != 'rss_over_1x' else '<='} {v}" for k, v in TARGETS.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--scenario", default="zhou2021_E2")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--lengths", default="1,4,16", help="length factors of the logs (default 1,4,16)")
    ap.add_argument("--logs", default=str(Path(tempfile.gettempdir()) / "fieldeval-bench"),
                    help="folder of the generated logs (reused)")
    ap.add_argument("--jobs", type=int, default=2, help="-j of the all-cores figures (0 or 1: none)")
    ap.add_argument("--many", type=int, default=8, help="logs of the many-logs figure (0 or 1: none)")
    ap.add_argument("--repeat", type=int, default=1, help="take the fastest of this many runs of each timing")
    ap.add_argument("--json", metavar="OUT", help="also write the figures as JSON")
    ap.add_argument("--baseline", metavar="TREE", type=Path,
                    help="also time the fieldeval of this source tree (e.g. a git worktree of an older commit), "
                         "length by length right before this one's, and print its table too")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")          # one OpenCV / BLAS thread per process
    all_cpus = set(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    if all_cpus:
        os.sched_setaffinity(0, first_cpu(all_cpus))      # the floor loop on one core, like the replay
    lengths = [float(v) for v in args.lengths.split(",") if v.strip()]
    trees = ([("baseline", args.baseline.resolve())] if args.baseline else []) + [("this tree", None)]
    runs = {name: {"scenario": args.scenario, "size": [args.width, args.height], "fps": args.fps, "jobs": args.jobs,
                   "many": args.many, "cpus": len(all_cpus or ()), "repeat": args.repeat, "targets": TARGETS,
                   "tree": str(tree or REPO), "lengths": []} for name, tree in trees}
    for _, tree in trees:                   # their bytecode, as `make setup` writes it
        subprocess.run([sys.executable, "-m", "compileall", "-q", str((tree or REPO) / "fieldeval")], check=True,
                       stdout=subprocess.DEVNULL)
    for f in lengths:
        log = make_log(args, f)
        for name, tree in trees:
            TREE[0] = tree
            res = runs[name]
            row = one_length(args, f, log, all_cpus)
            row["rss_over_first"] = row["replay"]["rss_mib"] / (res["lengths"] or [row])[0]["replay"]["rss_mib"]
            res["lengths"].append(row)
            print(f"{name}, {f:g}x: floor {row['floor']['wall_s']:.2f} s, replay {row['replay']['wall_s']:.2f} s "
                  f"(floor / replay {row['floor_over_replay']:.2f})", flush=True)
    for name, _ in trees:
        print(f"\n{name}: {runs[name]['tree']}", end="")
        print_table(runs[name])
    if args.json:
        Path(args.json).write_text(json.dumps(runs if args.baseline else runs["this tree"], indent=1) + "\n")


if __name__ == "__main__":
    main()
