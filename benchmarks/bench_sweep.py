"""Cost of a sweep point after an ``[evaluate]``-only change, relative to a cold run
(target: <= 5 %, issue 13).

Usage: .venv/bin/python benchmarks/bench_sweep.py [--log sample_logs/zhou2021_E1.mcap] [--repeat 3]
    [--set evaluate.bootstrap_samples=500] [--set evaluate.detection_iou=0.4]

In one process (imports and JIT paid by a warm-up replay first): a cold replay with an
empty stage cache, then, on that cache, one replay per ``--set`` value (each changes an
[evaluate] key only, so every stage but evaluate is loaded from the cache). Wall time of
``run_log`` (reading the log's hash, loading the cached stages, evaluating, writing
metrics.json, manifest.json and the tables), median of ``--repeat`` fresh caches.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from fieldeval.run import run_log  # noqa: E402
from fieldeval.runs.sweep import parse_set  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--log", default=str(REPO / "sample_logs" / "zhou2021_E1.mcap"))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--set", action="append", dest="sets",
                    help="SECTION.KEY=VALUE of an [evaluate]-only point (repeatable)")
    args = ap.parse_args()
    sets = args.sets or ["evaluate.bootstrap_samples=500", "evaluate.detection_iou=0.4"]
    points = [dict([(k, v[0])]) for k, v in map(parse_set, sets)]
    tmp = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    try:
        run_log(args.log, tmp / "warmup", cache_dir=tmp / "warmup-cache")
        cold, warm = [], {i: [] for i in range(len(points))}
        evaluate_s = {i: [] for i in range(len(points))}
        for r in range(args.repeat):
            cache = tmp / f"cache{r}"
            t = time.perf_counter()
            run_log(args.log, tmp / f"cold{r}", cache_dir=cache)
            cold.append(time.perf_counter() - t)
            for i, p in enumerate(points):
                t = time.perf_counter()
                out = run_log(args.log, tmp / f"point{r}-{i}", cache_dir=cache, overrides=p)
                warm[i].append(time.perf_counter() - t)
                perf = out.metrics["performance"]
                assert [s for s, c in perf["stages_from_cache"].items() if not c] == ["evaluate", "summary"], perf
                evaluate_s[i].append(perf["stage_seconds"]["evaluate"])
        c = statistics.median(cold)
        print(f"{Path(args.log).name}: cold replay {c:.2f} s (median of {args.repeat})")
        for i, p in enumerate(points):
            w = statistics.median(warm[i])
            print(f"  point {p}: {w:.3f} s = {100 * w / c:.1f} % of cold "
                  f"(evaluate stage {statistics.median(evaluate_s[i]):.3f} s, the rest: cache loads and writing)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
