"""Run registry queries over 1,000 runs (target: < 100 ms each, issue 13).

Usage: .venv/bin/python benchmarks/bench_registry.py [--run DIR] [--n 1000] [--repeat 7]

The rows are synthetic: the metrics.json and manifest.json of one real run (``--run DIR``;
default: a replay of sample_logs/zhou2021_E1.mcap into a temporary folder) copied ``n``
times with another log hash and jittered metrics, bulk-inserted with
``fieldeval.runs.registry.upsert_rows``. Each query is timed as a CLI call pays for it
(open the file read-only, run the query, fetch every row, close) and on an open connection
(median of ``--repeat``); opening a DuckDB database costs about 50 ms on its own.
"""

from __future__ import annotations

import argparse
import hashlib
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from fieldeval.runs.registry import fetch, find_run, run_row, upsert_rows  # noqa: E402

QUERIES = {
    "runs list (9 columns, ordered)": 'SELECT run_id, started_at, log_path, pipeline_path, overrides, '
                                      '"spray_deviation.pooled_mm.RMSE", "correct_spray.rate", "chemical.saving", '
                                      '"detection.f1" FROM runs ORDER BY started_at, run_id',
    "filter + sort": 'SELECT run_id, "spray_deviation.pooled_mm.RMSE" FROM runs '
                     'WHERE "correct_spray.rate" >= 0.95 ORDER BY 2 DESC LIMIT 20',
    "group by log, 3 aggregates": 'SELECT log_sha256, count(*), avg("spray_deviation.pooled_mm.RMSE"), '
                                  'max("chemical.saving") FROM runs GROUP BY 1',
    "SELECT * (all columns)": "SELECT * FROM runs",
}


def synthetic_rows(base: dict, n: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        row = dict(base)
        row["log_sha256"] = hashlib.sha256(f"log {i % 50}".encode()).hexdigest()
        row["run_id"] = hashlib.sha256(f"run {i}".encode()).hexdigest()[:16]
        for k, v in base.items():
            if isinstance(v, float) and not k.startswith("performance."):
                row[k] = v * float(rng.uniform(0.8, 1.2))
        rows.append(row)
    return rows


def timed(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", help="a run folder (default: replay sample_logs/zhou2021_E1.mcap)")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = args.run
        if not run_dir:
            from fieldeval.run import run_log

            run_dir = run_log(REPO / "sample_logs" / "zhou2021_E1.mcap", Path(tmp) / "e1").out_dir
        base = run_row(run_dir)
        reg = Path(tmp) / "runs.duckdb"
        rows = synthetic_rows(base, args.n)
        t = time.perf_counter()
        upsert_rows(rows, reg)
        print(f"insert {args.n} rows x {len(base)} columns (one transaction): {time.perf_counter() - t:.2f} s")
        t = time.perf_counter()
        upsert_rows([dict(rows[0], run_id="0" * 16)], reg)
        print(f"upsert one more row: {1000 * (time.perf_counter() - t):.0f} ms")
        import duckdb

        # first with no connection held by this process (DuckDB reuses an open instance)
        print(f"open + close the file (DuckDB start-up, paid once per CLI call): "
              f"{1000 * timed(lambda: duckdb.connect(str(reg), read_only=True).close(), args.repeat):.1f} ms")
        cold = {name: 1000 * timed(lambda sql=sql: fetch(reg, sql), args.repeat) for name, sql in QUERIES.items()}
        cold["runs show (id prefix)"] = 1000 * timed(lambda: find_run(reg, rows[500]["run_id"][:8]), args.repeat)
        con = duckdb.connect(str(reg), read_only=True)
        for name, sql in QUERIES.items():
            warm = 1000 * timed(lambda sql=sql: con.execute(sql).fetchall(), args.repeat)
            print(f"{name}: {cold[name]:.1f} ms with open/close, {warm:.1f} ms on an open connection "
                  f"({len(con.execute(sql).fetchall())} rows)")
        warm = 1000 * timed(lambda: find_run(reg, rows[500]["run_id"][:8]), args.repeat)
        print(f"runs show (id prefix): {cold['runs show (id prefix)']:.1f} ms with open/close, {warm:.1f} ms "
              "with this process holding a connection")
        con.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
