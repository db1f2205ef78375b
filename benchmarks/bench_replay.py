"""Replay throughput and memory (issue: end-to-end deterministic replay).

Measures, on one core:
  * decode-only throughput: iterating the log's frames and JPEG-decoding them (same decode
    settings as the pipeline), frames/s;
  * full replay throughput: ``run_log`` with a cold cache, frames/s and x real time, and
    its ratio to decode-only;
  * peak RSS of a replay (separate process) for a log and for the same scenario 10x longer.

Usage: python benchmarks/bench_replay.py [--scenario zhou2021_E2] [--width 640 --height 480 --fps 30]
Targets: >= 30x real time at 640x480 30 fps, >= 0.8 of decode-only throughput, RSS ratio <= 1.2.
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


def one_core() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    import cv2

    cv2.setNumThreads(1)


def decode_only(log_path: Path, reduction: int) -> tuple[int, float]:
    import numpy as np

    from fieldeval.logs import images
    from fieldeval.logs.reader import open_log
    from fieldeval.stages.detect import decode_frame

    t0 = time.perf_counter()
    n = 0
    with open_log(log_path) as log:
        for frame in images.iter_frames(log, "/camera/image/compressed"):
            img = decode_frame(frame, reduction)
            n += img is not None and bool(np.any(img[:1, :1] >= 0))
    return n, time.perf_counter() - t0


def replay_rss(log_path: Path) -> dict:
    """Run one replay in a fresh process; return its peak RSS (MiB) and wall time.

    Peak RSS is the child's VmHWM (/proc/self/status), which starts afresh at exec;
    getrusage's ru_maxrss would carry over this parent's peak across the exec."""
    code = ("import sys, json, time, tempfile; from fieldeval.run import run_log;"
            "t=time.perf_counter(); m=run_log(sys.argv[1], tempfile.mkdtemp());"
            "hwm=[l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1];"
            "print(json.dumps({'rss_mib': int(hwm)/1024, 'wall_s': time.perf_counter()-t,"
            "'frames': m['performance']['frames']}))")
    out = subprocess.run([sys.executable, "-c", code, str(log_path)], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="zhou2021_E2")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--length-factor", type=float, default=1.0)
    ap.add_argument("--no-rss", action="store_true", help="skip the memory part")
    args = ap.parse_args()
    one_core()

    from fieldeval.config import load_pipeline
    from fieldeval.run import run_log
    from fieldeval.sim import simulate

    work = Path(tempfile.mkdtemp(prefix="fieldeval-bench-"))
    log = work / f"{args.scenario}_{args.width}x{args.height}_{args.fps:g}fps.mcap"
    info = simulate(args.scenario, log, width_px=args.width, height_px=args.height, fps=args.fps,
                    length_factor=args.length_factor)
    duration_s = float(info["duration_s"])
    print(f"log: {log.name}: {info['n_frames']} frames, {duration_s:.1f} s, {log.stat().st_size / 1e6:.1f} MB")

    from fieldeval.logs import images
    from fieldeval.logs.reader import open_log
    from fieldeval.run import pipeline_for_log
    from fieldeval.stages.detect import decode_reduction_for
    import fieldeval.hydraulics.replay  # noqa: F401  (import time is start-up, not throughput)

    with open_log(log) as lg:
        params = load_pipeline(pipeline_for_log(lg, None))["detect"]
        reduction = decode_reduction_for(next(images.iter_frames(lg, "/camera/image/compressed")), params)
    n_full, t_full = decode_only(log, 1)
    n_dec, t_dec = decode_only(log, reduction)
    t0 = time.perf_counter()
    m = run_log(log, work / "run")
    t_run = time.perf_counter() - t0
    n = m["performance"]["frames"]
    res = {
        "frames": n,
        "decode_only_full_fps": n_full / t_full,
        "decode_reduction": reduction,
        "decode_only_fps": n_dec / t_dec,
        "replay_fps": n / t_run,
        "replay_x_realtime": duration_s / t_run,
        "replay_over_decode": (n / t_run) / (n_dec / t_dec),
        "stage_seconds": m["performance"]["stage_seconds"],
    }
    print(f"decode only : {res['decode_only_full_fps']:8.0f} frames/s at full size, "
          f"{res['decode_only_fps']:.0f} frames/s at 1/{reduction} (the pipeline's decode)")
    print(f"full replay : {res['replay_fps']:8.0f} frames/s = {res['replay_x_realtime']:.1f}x real time "
          f"= {res['replay_over_decode']:.2f} of decode-only")
    print("stage seconds:", {k: round(v, 3) for k, v in res["stage_seconds"].items()})
    if not args.no_rss:
        long_log = work / "long.mcap"
        simulate(args.scenario, long_log, width_px=args.width, height_px=args.height, fps=args.fps,
                 length_factor=10 * args.length_factor)
        a, b = replay_rss(log), replay_rss(long_log)
        res.update(rss_mib=a["rss_mib"], rss_10x_mib=b["rss_mib"], rss_ratio=b["rss_mib"] / a["rss_mib"],
                   frames_10x=b["frames"])
        print(f"peak RSS    : {a['rss_mib']:.0f} MiB ({a['frames']} frames), {b['rss_mib']:.0f} MiB "
              f"({b['frames']} frames): ratio {res['rss_ratio']:.2f}")
    print(json.dumps({k: v for k, v in res.items() if k != "stage_seconds"}))


if __name__ == "__main__":
    main()
