"""Replay speed and memory on one core (issue 12), in one run:

  * whole process: ``fieldeval run LOG --quiet`` in a fresh process (start-up, imports, numba
    kernels and all), wall time, x real time, peak RSS;
  * in-process: ``run_log`` in this (warm) process, with its stage seconds;
  * decode-only: a plain loop over the same frames (the log reader + ``cv2.imdecode`` at the
    pipeline's reduced size, the pipeline's decode), and the ratio decode-only / whole process
    (1.0 = the replay costs no more than decoding its frames);
  * a table of whole-process time and peak RSS for several log lengths (``--lengths``);
  * with ``--jobs N``: the whole process with ``-j N`` on the main log (frame workers), on all
    cores, next to one process on all cores; reported apart from the one-core figures.

Times are wall seconds and CPU seconds (user + system of the process; on a shared machine
the CPU figure is the one that other people's load disturbs least).

Logs are made with ``fieldeval simulate --scenario S --length-factor N --width W --height H
--fps F`` into ``--logs`` (kept there and reused; the 16x one takes minutes to generate).

Usage (one core):
    taskset -c 0 .venv/bin/python benchmarks/bench_replay.py [--lengths 1,4,16] [--main 4]
        [--scenario zhou2021_E2] [--width 640 --height 480 --fps 30] [--logs /tmp/fieldeval-bench] [--jobs 2]
Targets: >= 30x real time and >= 0.8 of decode-only on the 4x log; peak RSS 10x log <= 1.1x.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def one_core() -> None:
    """This process (and its children) on one CPU, one OpenCV / BLAS thread."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})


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


def whole_process(path: Path, jobs: int = 1, cpus: set[int] | None = None) -> dict:
    """``fieldeval run LOG --quiet [-j jobs]`` in a fresh process (on ``cpus`` if given, else
    this process's): wall s, CPU s and peak RSS (MiB) of that process (not its workers)."""
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        pin = (lambda: os.sched_setaffinity(0, cpus)) if cpus else None
        p = subprocess.Popen([*fieldeval_cmd(), "run", str(path), "--out", out, "--quiet", "-j", str(jobs)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, preexec_fn=pin)
        _, status, usage = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        err = p.stderr.read().decode(errors="replace")
        p.stderr.close()
        p.returncode = os.waitstatus_to_exitcode(status)
        if p.returncode != 0:
            raise SystemExit(f"fieldeval run {path} failed ({p.returncode}): {err[-2000:]}")
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime, "rss_mib": usage.ru_maxrss / 1024}


def decode_only(path: Path) -> tuple[float, float]:
    """Wall and CPU seconds of the plain loop: read every frame, decode it at the pipeline's
    reduction."""
    import cv2
    import numpy as np

    from fieldeval.logs import images
    from fieldeval.logs.reader import open_log

    try:
        from fieldeval.logs.decode import decode_frame, decode_reduction_for
    except ImportError:                                  # before the decode module split
        from fieldeval.stages.detect import decode_frame, decode_reduction_for
    from fieldeval.config import load_pipeline
    from fieldeval.run import pipeline_for_log

    cv2.setNumThreads(1)
    with open_log(path) as log:
        pipe = load_pipeline(pipeline_for_log(log, None))
        detect = pipe.detect if hasattr(pipe, "detect") else pipe["detect"]
        reduction = decode_reduction_for(next(images.iter_frames(log)), detect)
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    with open_log(path) as log:
        for frame in images.iter_frames(log):
            img = decode_frame(frame, reduction)
            n += img is not None and bool(np.any(img[:1, :1] >= 0))
    return time.perf_counter() - t0, time.process_time() - c0


def in_process(path: Path) -> tuple[float, float, dict]:
    """Wall and CPU seconds of ``run_log`` in this process, and its stage seconds."""
    from fieldeval.run import run_log

    with tempfile.TemporaryDirectory() as out:
        t0, c0 = time.perf_counter(), time.process_time()
        m = run_log(path, out)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    m = getattr(m, "metrics", m)
    return wall, cpu, m["performance"]["stage_seconds"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--scenario", default="zhou2021_E2")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--lengths", default="1,4,16", help="length factors of the RSS/time table")
    ap.add_argument("--main", type=float, default=4.0, help="length factor of the headline figures")
    ap.add_argument("--logs", default=str(Path(tempfile.gettempdir()) / "fieldeval-bench"),
                    help="folder of the generated logs (reused)")
    ap.add_argument("--json", metavar="OUT", help="also write the figures as JSON")
    ap.add_argument("--jobs", type=int, default=0, help="also time -j JOBS (frame workers) on all cores")
    args = ap.parse_args()
    all_cpus = set(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    one_core()
    lengths = [float(v) for v in args.lengths.split(",") if v.strip()]
    logs = {f: make_log(args, f) for f in sorted(set(lengths) | {args.main})}

    main_log = logs[args.main]
    dur, frames = log_span_s(main_log)
    whole = whole_process(main_log)
    t_dec, c_dec = decode_only(main_log)
    t_in, c_in, stages = in_process(main_log)
    t_in2, c_in2, stages2 = in_process(main_log)          # warm: numba kernels and caches loaded
    res = {"log": main_log.name, "frames": frames, "duration_s": dur,
           "whole_process_s": whole["wall_s"], "whole_process_cpu_s": whole["cpu_s"],
           "whole_process_x_realtime": dur / whole["wall_s"], "whole_process_x_realtime_cpu": dur / whole["cpu_s"],
           "in_process_s": t_in, "in_process_cpu_s": c_in, "in_process_warm_s": t_in2, "in_process_warm_cpu_s": c_in2,
           "decode_only_s": t_dec, "decode_only_cpu_s": c_dec,
           "ratio_decode_over_whole": t_dec / whole["wall_s"], "ratio_decode_over_whole_cpu": c_dec / whole["cpu_s"],
           "ratio_decode_over_in_process_cpu": c_dec / c_in2,
           "stage_seconds": stages, "stage_seconds_warm": stages2, "table": []}
    print(f"log {main_log.name}: {frames} frames, {dur:.1f} s  (wall s / CPU s of the process)")
    print(f"whole process : {whole['wall_s']:7.2f} s / {whole['cpu_s']:6.2f} s = {dur / whole['wall_s']:5.1f}x / "
          f"{dur / whole['cpu_s']:5.1f}x real time, peak RSS {whole['rss_mib']:.0f} MiB")
    print(f"in process    : {t_in:7.2f} s / {c_in:6.2f} s first, {t_in2:.2f} s / {c_in2:.2f} s again")
    print(f"decode only   : {t_dec:7.2f} s / {c_dec:6.2f} s; ratio decode/whole {t_dec / whole['wall_s']:.2f} / "
          f"{c_dec / whole['cpu_s']:.2f}, decode/in-process (again, CPU) {c_dec / c_in2:.2f}")
    print("stage seconds :", {k: round(v, 3) for k, v in stages.items()})
    print("  (again)     :", {k: round(v, 3) for k, v in stages2.items()})
    print(f"{'length':>6} {'frames':>7} {'log s':>7} {'wall s':>7} {'CPU s':>7} {'x real':>7} {'x CPU':>7} "
          f"{'RSS MiB':>8} {'RSS / 1st':>9}")
    first = None
    for f in lengths:
        d, n = log_span_s(logs[f])
        w = whole if f == args.main else whole_process(logs[f])
        first = first or w["rss_mib"]
        row = {"length_factor": f, "frames": n, "duration_s": d, **w, "x_realtime": d / w["wall_s"],
               "x_realtime_cpu": d / w["cpu_s"]}
        res["table"].append(row)
        print(f"{f:6g} {n:7d} {d:7.1f} {w['wall_s']:7.2f} {w['cpu_s']:7.2f} {d / w['wall_s']:7.1f} "
              f"{d / w['cpu_s']:7.1f} {w['rss_mib']:8.0f} {w['rss_mib'] / first:9.2f}")
    if args.jobs > 1:
        serial = whole_process(main_log, 1, all_cpus)
        par = whole_process(main_log, args.jobs, all_cpus)
        res["frame_workers"] = {"jobs": args.jobs, "cpus": len(all_cpus or ()), "one_process_s": serial["wall_s"],
                                "frame_workers_s": par["wall_s"], "speed_up": serial["wall_s"] / par["wall_s"]}
        print(f"all {len(all_cpus or ())} cores: one process {serial['wall_s']:.2f} s, -j {args.jobs} "
              f"{par['wall_s']:.2f} s: {serial['wall_s'] / par['wall_s']:.2f}x ({dur / par['wall_s']:.1f}x real time)")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    if shutil.which("taskset") is None and not hasattr(os, "sched_setaffinity"):
        print("note: could not pin to one core on this system")


if __name__ == "__main__":
    main()
