"""Many logs: one process against ``-j N`` worker processes (issue 13: 8 logs, 2 workers vs
1, target speed-up >= 1.7x on 2 cores). Prints figures, asserts nothing.

The 8 logs are the committed sample logs, each twice (linked under two names), replayed
cold (a fresh output folder, so no stage comes from a cache) by
:func:`fieldeval.executors.run_logs`; the results of the two executors are compared (metrics
less ``performance``) so a speed-up never hides a difference.

Usage: python benchmarks/bench_executors.py [--jobs 2] [--copies 2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from fieldeval.executors import run_logs  # noqa: E402
from fieldeval.run import RunFailure  # noqa: E402


def _logs(folder: Path, copies: int) -> list[Path]:
    out = []
    for src in sorted((ROOT / "sample_logs").glob("*.mcap")):
        for k in range(copies):
            dst = folder / f"{src.stem}_{k}.mcap"
            os.symlink(src, dst)
            out.append(dst)
    return out


def _timed(logs: list[Path], out: Path, jobs: int) -> tuple[float, list]:
    t0 = time.perf_counter()
    res = run_logs(logs, out, jobs=jobs)
    wall = time.perf_counter() - t0
    failed = [r for r in res if isinstance(r, RunFailure)]
    if failed:
        raise SystemExit(f"{len(failed)} logs failed: {failed[0].error}")
    return wall, res


def _deterministic(res) -> list[str]:
    return [json.dumps({k: v for k, v in r.metrics.items() if k != "performance"}, sort_keys=True) for r in res]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--copies", type=int, default=2, help="replays of each sample log (default: 2, 8 logs)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "logs").mkdir()
        logs = _logs(tmp / "logs", args.copies)
        serial_s, serial = _timed(logs, tmp / "serial", 1)
        parallel_s, parallel = _timed(logs, tmp / "parallel", args.jobs)
    same = _deterministic(serial) == _deterministic(parallel)
    print(f"{len(logs)} logs, cold: 1 process {serial_s:.1f} s, -j {args.jobs} {parallel_s:.1f} s, "
          f"speed-up {serial_s / parallel_s:.2f}x on {os.cpu_count()} CPUs; results identical: {same}")


if __name__ == "__main__":
    main()
