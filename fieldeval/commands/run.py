"""Sub-commands ``run`` and ``tables`` (the others live next to their libraries)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import FieldevalError


def _progress(log_name: str):
    def report(stage_name: str, state: str) -> None:
        print(f"  [{log_name}] {stage_name}: {state}", file=sys.stderr, flush=True)

    return report


def cmd_run(args: argparse.Namespace) -> int:
    from ..frames.workers import one_opencv_thread, start_early

    if len(args.logs) == 1 and not args.scheduler and args.jobs > 1:   # the frame workers' forkserver
        detector = _detector_named(args.pipeline, Path(args.logs[0]))     # imports beside this process
        if detector != "recorded":                                         # (the log's boxes: no frames)
            start_early(args.jobs, cnn=detector == "cnn")
    one_opencv_thread()    # a process uses one core; -j N uses N (OpenCV's pool burnt CPU for no wall time)
    from ..executors import output_dirs, run_logs
    from ..run import RunFailure, run_log

    logs = [Path(p) for p in args.logs]
    _check_pipeline_arg(args.pipeline)
    outs = output_dirs(logs, Path(args.out))
    registry = Path(args.registry) if args.registry else Path(args.out) / "runs.duckdb"
    if args.jobs < 1:
        raise FieldevalError(f"-j/--jobs must be at least 1, got {args.jobs}")
    overrides = _survey_overrides(args, logs)
    if len(logs) == 1 and not args.scheduler:  # one log: errors propagate as one line, per-stage progress
        run = run_log(logs[0], outs[0], pipeline=args.pipeline, cache_dir=args.cache,
                      progress=None if args.quiet else _progress(logs[0].name), salvage=args.salvage,
                      keep=[registry, registry.with_name(registry.name + ".wal")], frame_workers=args.jobs,
                      overrides=overrides)
        print(f"fieldeval run: {logs[0]} -> {outs[0]}/metrics.json, {run.pipeline_line()}", file=sys.stderr)
        from ..runs.registry import record_runs  # the registry (and duckdb) only once the run is done

        (run_id,) = record_runs([run], registry)
        print(f"fieldeval run: registry {registry} (run {run_id})", file=sys.stderr)
        print(summary_line(logs[0].name, run.metrics))
        _write_html(args, outs[0])
        if args.rerun:
            from ..report.rerun_export import export_rerun

            recording = export_rerun(logs[0], outs[0], args.rerun, run.pipeline.topics.to_dict(), args.salvage)
            print(f"fieldeval run: Rerun recording {recording}", file=sys.stderr)
        return 0
    if args.rerun:
        raise FieldevalError("--rerun takes one log")

    def done(log: Path, res) -> None:
        if isinstance(res, RunFailure):
            print(f"fieldeval run: {log}: error: {res.error}", file=sys.stderr)
        else:
            print(summary_line(log.name, res.metrics))
            print(f"  -> {res.out_dir}/metrics.json, {res.pipeline_line()}", file=sys.stderr)
            _write_html(args, Path(res.out_dir))

    results = run_logs(logs, Path(args.out), pipeline=args.pipeline, cache_dir=args.cache, jobs=args.jobs,
                       on_done=done, salvage=args.salvage, scheduler=args.scheduler)
    from ..runs.registry import record_runs

    recorded = record_runs(results, registry)
    print(f"fieldeval run: registry {registry} ({len(recorded)} runs recorded)", file=sys.stderr)
    failed = sum(isinstance(r, RunFailure) for r in results)
    if failed:
        print(f"fieldeval run: {failed} of {len(logs)} logs failed", file=sys.stderr)
    return 2 if failed else 0


def _survey_overrides(args: argparse.Namespace, logs: list[Path]) -> dict[str, str]:
    """``--truth FILE`` (repeated) as pipeline overrides ``survey.plants`` / ``survey.stains``,
    each file's kind read from its header (absolute paths: a relative one is relative to the
    current folder here, not to the pipeline file), recorded like ``--set``. A survey is of one
    field run: one log."""
    from ..inputs import require_regular_file
    from ..logs.survey import survey_kind

    if args.truth and (len(logs) != 1 or args.scheduler):
        raise FieldevalError(f"--truth takes one log (a survey is of one field run); got {len(logs)} logs"
                             + (" and --scheduler" if args.scheduler else ""))
    given: dict[str, str] = {}
    for name in args.truth or ():
        path = require_regular_file(name, "--truth file").resolve()
        kind = survey_kind(path)
        if kind in given:
            raise FieldevalError(f"--truth: {given[kind]} and {path} are both {kind} surveys; give one of each kind")
        given[kind] = str(path)
    return {f"survey.{kind}": path for kind, path in given.items()}


def _detector_named(pipeline: str | None, log: Path) -> str | None:
    """The detector the run's pipeline names, read cheaply before the run's imports (the
    pipeline's TOML; without ``--pipeline``, the one an MCAP log's summary names), so that the
    frame workers' forkserver can import torch beside them for the CNN, and is not started for
    ``recorded``. None wherever that cannot be told: the run then finds out itself, and reports
    any problem in its own words."""
    import tomllib

    from ..resources import resolve_pipeline_path, shipped_pipeline

    try:
        if pipeline:
            path = resolve_pipeline_path(pipeline)
        elif log.is_file():        # a regular file (never a FIFO): its summary, as the open reads it first
            from ..logs.mcap_index import index_from_summary

            with open(log, "rb") as f:
                index = index_from_summary(f, log.stat().st_size)
            path = shipped_pipeline(dict(index.metadata)["fieldeval"]["pipeline"], str(log))
        else:
            return None
        detector = tomllib.loads(path.read_text()).get("detect", {}).get("detector")
        return detector if isinstance(detector, str) else None
    except Exception:              # a guess for speed alone: any doubt is "don't know"
        return None


def _check_pipeline_arg(pipeline: str | None) -> None:
    """A --pipeline that names an existing path must be a regular file (a FIFO would block
    the TOML reader); a bare name is looked up under pipelines/ later."""
    import os

    from ..inputs import require_regular_file

    if pipeline and os.path.lexists(pipeline):
        require_regular_file(pipeline, "pipeline file")


def _write_html(args: argparse.Namespace, out_dir: Path) -> None:
    """``OUT/report.html`` with the evidence cards (issue 24) with ``--html``; a failure to
    write it is one line, not a failed run (metrics.json is complete)."""
    if not getattr(args, "html", False):
        return
    from ..runs.html_report import LAST_TIMINGS, write_run_html

    try:
        page = write_run_html(out_dir, summary=summary_line)
    except (FieldevalError, OSError) as exc:   # OSError: another run replaced OUT meanwhile
        print(f"fieldeval run: {out_dir}/report.html not written: {exc}", file=sys.stderr)
        return
    print(f"fieldeval run: {page} ({LAST_TIMINGS.get('cards', 0)} evidence cards, "
          f"{LAST_TIMINGS.get('total_s', 0.0):.2f} s)", file=sys.stderr)


def summary_line(name: str, m: dict) -> str:
    """One line per log: the headline numbers, and what data_quality says was left out."""
    from ..metrics import not_clean

    parts = [name]
    dev = m.get("spray_deviation", {})
    if "pooled_mm" in dev:
        p = dev["pooled_mm"]
        parts.append(f"d_u/d_l n={p['n']} AE={_f(p['AE'])} mm RMSE={_f(p['RMSE'])} mm")
    cs = m.get("correct_spray", {})
    if "rate" in cs:
        parts.append(f"correct spray {cs['n_correct']}/{cs['n_targets']} = {_f(None if cs['rate'] is None else 100 * cs['rate'])} %")
    ch = m.get("chemical", {})
    if "saving" in ch:
        parts.append(f"saving {_f(None if ch['saving'] is None else 100 * ch['saving'])} %")
    det = m.get("detection", {})
    if "f1" in det:
        parts.append(f"detection F1 {_f(det['f1'], 3)}")
    perf = m.get("performance", {})
    if perf.get("frames_per_s"):
        parts.append(f"{perf['frames_per_s']:.0f} frames/s")
    dropped, skipped, _ = not_clean(m)
    if dropped or skipped:
        left_out = [f"{n} {what}{'s' * (n != 1)} {how}" for n, what, how in
                    ((dropped, "sample", "dropped"), (skipped, "frame", "skipped")) if n]
        parts.append(f"not clean: {', '.join(left_out)} (data_quality)")
    return " | ".join(parts)


def _f(x, digits: int = 1) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def cmd_tables(args: argparse.Namespace) -> int:
    from ..papers import PAPERS, build_paper_tables

    if args.logs and not args.paper:
        raise FieldevalError("--logs needs --paper (zhou2021 or nasir2023): the logs stand in for that paper's "
                             "sample logs, e.g. --paper zhou2021 --logs e1.mcap e2.mcap e3.mcap")
    papers = [args.paper] if args.paper else list(PAPERS)
    for paper in papers:
        out = Path(args.out) / paper if args.out else Path("reports") / paper
        written = build_paper_tables(paper, out, logs=args.logs, runs_dir=args.runs,
                                     progress=not args.quiet, timings=args.timings)
        print(f"fieldeval tables: {paper}: wrote {len(written)} files to {out} "
              f"({sum(p.suffix == '.png' for p in written)} figures; tables as .md, .tex, .csv and tables.json)")
    return 0


def add_subcommands(sub) -> None:
    p = sub.add_parser("run", help="replay and evaluate one or more logs",
                       description="Re-run detection, localization, registration, nozzle timing, valve "
                                   "response and footprint over each log and evaluate it against its ground "
                                   "truth. Writes OUT/metrics.json (OUT/<log name>/metrics.json for several logs); "
                                   "docs/metrics.md explains every figure in it.",
                       epilog="example:\n"
                              "  fieldeval run sample_logs/zhou2021_E3.mcap --out out/zhou2021_E3\n"
                              "  fieldeval run sample_logs/*.mcap --out out -j 2\n"
                              "  fieldeval run my_bag/ --pipeline pipelines/zhou2021.toml --out out/my_bag\n"
                              "  fieldeval run cut.mcap --salvage --out out/cut\n"
                              "  fieldeval run my_bag/ --pipeline draft.toml --truth plants.csv "
                              "--truth stains.csv --out out/my_bag")
    p.add_argument("logs", nargs="+", metavar="LOG", help="MCAP file, ROS 2 bag folder or ROS 1 .bag file")
    p.add_argument("--pipeline", help="pipeline file (default: the one the log names in its metadata)")
    p.add_argument("--out", default="out", help="output folder (default: %(default)s)")
    p.add_argument("--cache", help="stage cache folder (default: OUT/.fieldeval-cache)")
    p.add_argument("-j", "--jobs", type=int, default=1,
                   help="worker processes (default: %(default)s): several logs are replayed in parallel, one log "
                        "per worker; a single log has its frames decoded and detected in parallel, and the stages "
                        "that do not wait for detection (pressure control) run beside it. Results are the same "
                        "for any number")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the logs on this running dask.distributed scheduler (tcp://host:port), one task "
                        "per log; its workers must see the same paths (docs/cluster.md)")
    p.add_argument("--registry", metavar="FILE",
                   help="record each run in this run registry, a DuckDB file (default: OUT/runs.duckdb; "
                        "`fieldeval runs list`, docs/compare.md)")
    p.add_argument("--rerun", metavar="FILE.rrd",
                   help="also write a Rerun recording of the replay (one log only; open with `rerun FILE.rrd`)")
    p.add_argument("--html", action=argparse.BooleanOptionalAction, default=False,
                   help="write OUT/report.html: the summary, data quality, tables, figures and evidence cards of the "
                        "run, about 1-2 s more (default: %(default)s; `fieldeval report RUN --out DIR` writes it later)")
    p.add_argument("--salvage", action="store_true",
                   help="evaluate a damaged MCAP log anyway: only the chunks that pass their checks are "
                        "read, and metrics.json records what was lost (without it a damaged log stops "
                        "with one line saying what is lost and what survives, exit status 2)")
    p.add_argument("--truth", metavar="FILE", action="append",
                   help="ground truth from a field survey, in the field frame (repeat for each file; the kind is "
                        "read from the header): surveyed plants, CSV plant_id,x_min_m,x_max_m,y_min_m,y_max_m[,row], "
                        "or measured stains, CSV nozzle,y_start_m,y_end_m, or a ground-truth JSON file; sets "
                        "[survey].plants / .stains for this run (one log; it wins over ground truth in the log; "
                        "docs/own-logs.md)")
    p.add_argument("-q", "--quiet", action="store_true", help="no per-stage progress")
    p.set_defaults(func=cmd_run)

    t = sub.add_parser("tables", help="regenerate the papers' tables and figures",
                       description="Regenerate paper-style tables (Markdown, LaTeX, CSV, tables.json) and "
                                   "figures. With no arguments: every paper, on the committed sample logs, "
                                   "into reports/ (bit for bit the committed files: nothing timed goes there). "
                                   "docs/metrics.md defines every column.",
                       epilog="example:\n"
                              "  fieldeval tables --runs out                 # reuse `fieldeval run sample_logs/*.mcap --out out`\n"
                              "  fieldeval tables --paper zhou2021 --logs e1.mcap e2.mcap e3.mcap --out my_reports\n"
                              "  fieldeval tables --paper nasir2023 --out my_reports --timings")
    t.add_argument("--paper", choices=["zhou2021", "nasir2023"], help="only this paper")
    t.add_argument("--out", help="output folder (default: reports/)")
    t.add_argument("--logs", nargs="+", metavar="LOG",
                   help="with --paper: logs to use instead of the sample logs (zhou2021: one per experiment, "
                        "in order E1 E2 E3)")
    t.add_argument("--runs", metavar="DIR",
                   help="replay each log into DIR/<log name>, as `fieldeval run LOGS --out DIR` does, reusing "
                        "what a run left there (its stage cache) (default: OUT/.runs/<paper>)")
    t.add_argument("--timings", action="store_true",
                   help="also time the detectors (nasir2023 table5_fps: frames/s, wall clock, differs between "
                        "runs; never written into the committed reports/ by default)")
    t.add_argument("-q", "--quiet", action="store_true", help="no progress per log")
    t.set_defaults(func=cmd_tables)
