"""Sub-commands ``runs list|show|sql``, ``compare``, ``sweep`` and ``report`` (docs/compare.md, docs/cluster.md)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from ..errors import FieldevalError

DEFAULT_REGISTRY = str(Path("out") / "runs.duckdb")
LIST_COLUMNS = ["run_id", "started_at", "log_path", "pipeline_path", "overrides",
                "spray_deviation.pooled_mm.RMSE", "correct_spray.rate", "chemical.saving", "detection.f1"]


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def print_table(names: list[str], rows: list[tuple], out=None) -> None:
    """Aligned text columns (NULL as n/a)."""
    out = out or sys.stdout
    cells = [[_fmt(v) for v in r] for r in rows]
    widths = [max([len(n)] + [len(c[i]) for c in cells]) for i, n in enumerate(names)]
    print("  ".join(n.ljust(w) for n, w in zip(names, widths)).rstrip(), file=out)
    for c in cells:
        print("  ".join(v.ljust(w) for v, w in zip(c, widths)).rstrip(), file=out)


def cmd_runs_list(args: argparse.Namespace) -> int:
    from ..runs.registry import TABLE, fetch, quote

    names, _ = fetch(args.registry, f"SELECT * FROM {TABLE} LIMIT 0")
    cols = [c for c in LIST_COLUMNS if c in names]
    names, rows = fetch(args.registry, f"SELECT {', '.join(map(quote, cols))} FROM {TABLE} "
                                       "ORDER BY started_at, run_id")
    print_table(names, rows)
    return 0


def cmd_runs_show(args: argparse.Namespace) -> int:
    from ..runs.registry import find_run

    row = find_run(args.registry, args.id)
    for name, value in row.items():
        if value is not None or args.all:
            print(f"{name} = {_fmt(value)}")
    return 0


def cmd_runs_sql(args: argparse.Namespace) -> int:
    from ..runs.registry import fetch

    names, rows = fetch(args.registry, args.query)
    if args.csv:
        import csv

        w = csv.writer(sys.stdout, lineterminator="\n")
        w.writerow(names)
        w.writerows([["" if v is None else v for v in r] for r in rows])
    else:
        print_table(names, rows)
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    import fnmatch

    from ..runs.compare import check_gates, comparison_rows, deviation_intervals, load_run, numeric_metrics, parse_gate

    if args.bootstrap_samples < 1:
        raise FieldevalError(f"--bootstrap-samples {args.bootstrap_samples}: expected at least 1")
    gates = [parse_gate(g) for g in args.fail_if or []]
    a, b = load_run(args.run_a, args.registry), load_run(args.run_b, args.registry)
    ma, mb = numeric_metrics(a.metrics), numeric_metrics(b.metrics)
    results = check_gates(gates, ma, mb)
    cis, how = deviation_intervals(a, b, samples=args.bootstrap_samples, seed=args.seed)
    rows = [r for r in comparison_rows(ma, mb, cis)
            if not args.metrics or any(fnmatch.fnmatchcase(r["metric"], p) for p in args.metrics)]
    print(f"A = {a.label}\nB = {b.label}")
    if how:
        print(f"ci95 of B - A: percentile bootstrap over plants ({how}, {args.bootstrap_samples} resamples, "
              f"seed {args.seed}); evaluated own-band plants of tables/evaluate.plant_deviations.parquet")
    else:
        print("ci95 of B - A: n/a (a run has no evaluated own-band plants in tables/evaluate.plant_deviations.parquet)")
    print_table(["metric", "A", "B", "B - A", "ci95 of B - A"],
                [(r["metric"], r["a"], r["b"], r["diff"],
                  f"[{r['ci95_lo']:.4g}, {r['ci95_hi']:.4g}]" if r["ci95_lo"] is not None else "") for r in rows])
    for _, line in results:
        print(f"gate {line}")
    if args.html:
        from ..runs.html_report import write_compare_html
        from .run import summary_line

        page = write_compare_html(args.html, (a.label, a.run_dir, a.metrics), (b.label, b.run_dir, b.metrics), rows,
                                  summary=summary_line)
        print(f"fieldeval compare: {page} (the plants whose deviation changed most, A's and B's cards side by side)",
              file=sys.stderr)
    tripped = sum(t for t, _ in results)
    if tripped:
        print(f"fieldeval compare: {tripped} of {len(results)} gates tripped", file=sys.stderr)
    return 1 if tripped else 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from ..run import RunFailure
    from ..runs.sweep import run_sweep

    def done(i: int, res) -> None:
        if isinstance(res, RunFailure):
            print(f"fieldeval sweep: point {i:03d}: error: {res.error}", file=sys.stderr)
        elif not args.quiet:
            print(f"fieldeval sweep: point {i:03d} done -> {res.out_dir}", file=sys.stderr)

    rows = run_sweep(args.log, args.set, args.out, pipeline=args.pipeline, jobs=args.jobs,
                     scheduler=args.scheduler, salvage=args.salvage, on_done=done, plots=not args.no_plots,
                     cache_dir=args.cache)
    failed = sum(r["error"] is not None for r in rows)
    print(f"fieldeval sweep: {len(rows)} points -> {args.out}/sweep.csv, sweep.parquet, runs.duckdb"
          + ("" if args.no_plots else ", plots/") + (f"; {failed} failed" if failed else ""))
    return 2 if failed else 0


def cmd_report(args: argparse.Namespace) -> int:
    from ..runs.report import write_report
    from .run import summary_line

    written = write_report(args.runs, args.out, group_by=args.group_by, registry=args.registry,
                           html=not args.no_html, summary=summary_line)
    print(f"fieldeval report: wrote {len(written)} files to {args.out} "
          f"({sum(p.suffix == '.png' for p in written)} figures; tables as .md, .tex, .csv and tables.json"
          + ("" if args.no_html else "; report.html with the evidence cards") + ")")
    return 0


def add_subcommands(sub) -> None:
    reg_help = "the run registry, a DuckDB file (default: %(default)s)"
    runs = sub.add_parser("runs", help="the run registry: list, show and query recorded runs",
                          description="Query the run registry (a DuckDB file, one row per run, every metric "
                                      "a column; docs/compare.md).",
                          epilog="example:\n  fieldeval runs list --registry out/runs.duckdb\n"
                                 "  fieldeval runs sql 'SELECT run_id, \"spray_deviation.pooled_mm.RMSE\" FROM runs'")
    runs.set_defaults(func=lambda args: (runs.print_help(), 1)[1])
    rs = runs.add_subparsers(dest="runs_command", metavar="SUBCOMMAND")
    p = rs.add_parser("list", help="one line per recorded run",
                      epilog="example:\n  fieldeval runs list --registry out/runs.duckdb")
    p.add_argument("--registry", metavar="FILE", default=DEFAULT_REGISTRY, help=reg_help)
    p.set_defaults(func=cmd_runs_list)
    p = rs.add_parser("show", help="every column of one run",
                      epilog="example:\n  fieldeval runs show 60d43d52 --registry out/runs.duckdb")
    p.add_argument("id", metavar="ID", help="run id, or its first digits")
    p.add_argument("--registry", metavar="FILE", default=DEFAULT_REGISTRY, help=reg_help)
    p.add_argument("--all", action="store_true", help="also the columns that are NULL for this run")
    p.set_defaults(func=cmd_runs_show)
    p = rs.add_parser("sql", help="run a SQL query on the registry (read-only; the table is `runs`)",
                      epilog="example:\n  fieldeval runs sql 'SELECT log_path, avg(\"correct_spray.rate\") FROM runs "
                             "GROUP BY 1'")
    p.add_argument("query", metavar="QUERY", help="SQL (DuckDB); quote dotted column names: \"chemical.saving\"")
    p.add_argument("--registry", metavar="FILE", default=DEFAULT_REGISTRY, help=reg_help)
    p.add_argument("--csv", action="store_true", help="CSV instead of aligned columns")
    p.set_defaults(func=cmd_runs_sql)
    _add_compare(sub, reg_help)
    _add_sweep(sub)
    _add_report(sub, reg_help)


def _add_compare(sub, reg_help: str) -> None:
    from ..runs import BOOTSTRAP_SAMPLES

    p = sub.add_parser("compare", help="compare two runs: each metric, B - A, bootstrap CI; gate with --fail-if",
                       description="Print each numeric metric of runs A and B, the difference B - A and, for the "
                                   "spray deviation statistics, a bootstrap 95 % interval of B - A over plants. "
                                   "Exit status 1 when a --fail-if gate trips, 2 on bad input (docs/compare.md).",
                       epilog="example:\n  fieldeval compare out/base out/faster_valve "
                              "--fail-if 'spray_deviation.pooled_mm.RMSE>+1' --fail-if 'correct_spray.rate<-0.01'\n"
                              "  fieldeval compare 60d43d52 9f1c07aa --registry out/runs.duckdb "
                              "--metrics 'spray_deviation.*'")
    p.add_argument("run_a", metavar="RUN_A", help="run folder (holding metrics.json) or registry run id")
    p.add_argument("run_b", metavar="RUN_B", help="run folder or registry run id")
    p.add_argument("--fail-if", action="append", metavar="EXPR",
                   help="gate: METRIC OP +-T on B - A (e.g. 'correct_spray.rate<-0.01'), or B:METRIC OP T on "
                        "B's value; repeatable")
    p.add_argument("--metrics", nargs="+", metavar="PATTERN", help="print only metrics matching these globs")
    p.add_argument("--html", metavar="FILE", help="also write FILE: the plants whose deviation changed most, with A's "
                                                  "and B's evidence cards side by side (both runs of one log)")
    p.add_argument("--registry", metavar="FILE", default=DEFAULT_REGISTRY, help=reg_help + "; used for run ids")
    p.add_argument("--bootstrap-samples", type=int, default=BOOTSTRAP_SAMPLES, metavar="N",
                   help="bootstrap resamples (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="bootstrap seed (default: %(default)s)")
    p.set_defaults(func=cmd_compare)


def _add_sweep(sub) -> None:
    p = sub.add_parser("sweep", help="what-if: replay one log over a grid of pipeline keys",
                       description="Replay LOG once per point of the grid the --set options span (cartesian "
                                   "product, the first --set varying slowest), each point into DIR/points/NNN "
                                   "with one shared stage cache, so a point re-runs only the stages its keys "
                                   "change. Writes DIR/sweep.csv, DIR/sweep.parquet, DIR/runs.duckdb and "
                                   "DIR/plots/ (docs/compare.md).",
                       epilog="example:\n  fieldeval sweep sample_logs/zhou2021_E1.mcap "
                              "--set schedule.margin_m=0,0.01,0.02 --out sweeps/margin\n"
                              "  fieldeval sweep e1.mcap --set actuate.valve_open_s=0.03,0.05 "
                              "--set detect.detector=exg-otsu,cnn --out sweeps/x -j 2")
    p.add_argument("log", metavar="LOG", help="MCAP file, ROS 2 bag folder or ROS 1 .bag file")
    p.add_argument("--set", action="append", required=True, metavar="SECTION.KEY=V1,V2,...",
                   help="one axis of the grid; values are TOML scalars (a bare word is a string); repeatable")
    p.add_argument("--out", required=True, metavar="DIR", help="sweep folder")
    p.add_argument("--pipeline", help="pipeline file (default: the one the log names in its metadata)")
    p.add_argument("--cache", help="stage cache folder shared by the points (default: DIR/.fieldeval-cache)")
    p.add_argument("-j", "--jobs", type=int, default=1, metavar="N", help="points in parallel on a local Dask cluster "
                                                             "(default: %(default)s)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run the points on this dask.distributed scheduler "
                                                          "(tcp://host:port; docs/cluster.md)")
    p.add_argument("--salvage", action="store_true", help="evaluate a damaged MCAP log anyway (as fieldeval run)")
    p.add_argument("--no-plots", action="store_true", help="no plots/ (no matplotlib)")
    p.add_argument("-q", "--quiet", action="store_true", help="no line per finished point")
    p.set_defaults(func=cmd_sweep)


def _add_report(sub, reg_help: str) -> None:
    p = sub.add_parser("report", help="Table 1, run summary and deviation figures over your own runs",
                       description="Zhou et al. 2021 Table 1 (pooled, d_u, d_l) and the run summary as Markdown, "
                                   "LaTeX and CSV, deviation boxes (Fig 15 style), ECDFs and per-plant deviations "
                                   "along the track, over the given runs; with --group-by, runs sharing a value "
                                   "form one row, pooled over their plants (never averaged; docs/compare.md).",
                       epilog="example:\n  fieldeval report out/E1 out/E2 out/E3 --out my_report\n"
                              "  fieldeval report sweeps/m/points/* --out rep "
                              "--group-by pipeline.overrides.schedule.margin_m")
    p.add_argument("runs", nargs="+", metavar="RUN", help="run folder or registry run id")
    p.add_argument("--out", required=True, metavar="DIR", help="report folder")
    p.add_argument("--group-by", metavar="LABEL", help="a metrics.json key (dotted, e.g. log.file): one row per value")
    p.add_argument("--no-html", action="store_true", help="do not write DIR/report.html (the page with the evidence cards)")
    p.add_argument("--registry", metavar="FILE", default=DEFAULT_REGISTRY, help=reg_help + "; used for run ids")
    p.set_defaults(func=cmd_report)
