"""What the paper builders share: the sample logs, replaying them, the run summary."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pandas as pd

from ..errors import FieldevalError
from ..report.tables import run_summary_rows
from ..resources import sample_logs_dir
from ..run import RunOutcome, run_log

SAMPLE_LOGS = {
    "zhou2021": {"E1": "zhou2021_E1.mcap", "E2": "zhou2021_E2.mcap", "E3": "zhou2021_E3.mcap"},
    "nasir2023": {"tobacco": "nasir2023_tobacco.mcap"},
}

#: What the papers report for the run summary (fractions).
PAPER_SUMMARY = {
    "zhou2021": {"experiment": "paper (Zhou 2021)", "n_targets": 530, "n_correct": 525,
                 "correct_rate": 525 / 530, "saving": 0.468},
    "nasir2023": {"experiment": "paper (Nasir 2023)", "saving": 0.60},
}

#: Where every table column and metrics.json figure is defined (named in each caption).
GLOSSARY = "docs/metrics.md"

SUMMARY_COLUMNS = ["experiment", "n_targets", "n_not_evaluated", "n_correct", "correct_rate", "correct_rate_ci95",
                   "full_coverage_rate", "n_stray_sprays", "saving", "precision", "recall", "f1"]


#: What the run-summary columns mean (both papers' summary tables).
SUMMARY_NOTE = ("correct_rate: share of the evaluated targets that a band of their own nozzle touched (Zhou's "
                "correct spray action), with its Wilson 95 % interval; full_coverage_rate: the stricter share whose "
                "whole length the bands covered without a gap; n_stray_sprays: bands that wetted no plant of their "
                "row; saving: 1 - targeted / uniform volume over the same stretch; precision, recall, f1: the detector "
                f"against the ground-truth boxes (IoU 0.5). Rates are fractions ({GLOSSARY}).")


def logs_for(paper: str, logs: list[str] | None) -> dict[str, Path]:
    names = list(SAMPLE_LOGS[paper])
    if logs:
        if paper == "zhou2021" and len(logs) != len(names):
            raise FieldevalError(f"--logs for zhou2021 takes {len(names)} logs, one per experiment "
                                 f"({' '.join(names)}), got {len(logs)}")
        if paper == "zhou2021":
            return {n: Path(p) for n, p in zip(names, logs)}
        return {Path(p).stem: Path(p) for p in logs}
    found = {n: sample_logs_dir() / f for n, f in SAMPLE_LOGS[paper].items()}
    missing = [str(p) for p in found.values() if not p.exists()]
    if missing:
        raise FieldevalError("sample logs missing: " + ", ".join(missing)
                             + " (regenerate with `fieldeval simulate --scenario NAME --out FILE`)")
    return found


def say(progress: bool, text: str) -> None:
    if progress:
        print(f"  {text}", file=sys.stderr, flush=True)


def run_all(logs: dict[str, Path], runs_dir: Path, progress: bool) -> dict[str, RunOutcome]:
    """Replay each log into ``runs_dir/<log name>`` with that folder's own stage cache, as
    ``fieldeval run LOGS --out runs_dir`` does (so an earlier run there is reused)."""
    out = {}
    dirs = [runs_dir / stem(p) for p in logs.values()]
    if len(set(dirs)) != len(dirs):
        raise FieldevalError("several logs share a name; their run folders would collide: "
                             + ", ".join(str(p) for p in logs.values()))
    for (name, log), run_dir in zip(logs.items(), dirs):
        say(progress, f"[{log.name}] {name}: replaying into {run_dir} ...")
        t0 = time.perf_counter()
        run = run_log(log, run_dir)
        cached = run.metrics["performance"]["stages_from_cache"]
        say(progress, f"[{log.name}] {name}: done in {time.perf_counter() - t0:.1f} s "
                       f"({sum(cached.values())} of {len(cached)} stages from the cache)")
        out[name] = run
    return out


def stem(log: Path) -> str:
    return log.name.removesuffix(".mcap").removesuffix(".bag")


def table_of(run: RunOutcome, name: str) -> pd.DataFrame | None:
    """The run's table ``stage.table``, None when the run did not make one."""
    return run.table(name) if name in run.table_files else None


def m_hydraulic(metrics: dict) -> bool:
    """Whether the run's chemical volume came from the hydraulics (else the orifice flow)."""
    return str(metrics.get("chemical", {}).get("model", "")).startswith("hydraulics")


def summary_rows(paper: str, metrics: dict[str, dict]) -> list[dict]:
    ref = {c: PAPER_SUMMARY[paper].get(c) for c in SUMMARY_COLUMNS}
    return run_summary_rows(metrics) + [ref]
