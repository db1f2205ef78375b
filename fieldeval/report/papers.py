"""``fieldeval tables``: the papers' tables and figures regenerated from logs.

zhou2021: Table 1 (pooled d_u/d_l per experiment E1-E3, and each separately), the paper
versus measured comparison, the correct-spray / saving summary next to the paper's
99.1 % and 46.8 %, Fig 15 (deviation boxes) and Fig 16 (instantaneous and accumulated
volume). nasir2023: the run summary of the tobacco log (savings, correct spray, detection).
Each table is written as Markdown, LaTeX and CSV, and all of a paper's tables together
as ``tables.json``; every caption points at docs/metrics.md for the columns.

Each log is replayed into ``RUNS/<log name>`` (what ``fieldeval run LOGS --out RUNS``
writes), so ``--runs out`` after ``fieldeval run sample_logs/*.mcap --out out`` takes every
stage from that run's cache. Nothing timed goes into the tables unless asked
(``timings=True``: Nasir Table 5's frames per second, ``table5_fps``), so ``reports/``
regenerates bit for bit.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from ..run import RunOutcome, run_log
from .figures import plot_deviation_boxes, plot_volume
from .tables import (TABLE1_COLUMNS, COMPARISON_COLUMNS, run_summary_rows, write_table, write_tables_json,
                     zhou_table1_comparison, zhou_table1_rows)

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

DEPOSITION_COLUMNS = ["height_m", "droplets", "deposition_rate", "deposition_rate_std", "cv", "cv_std"]

#: Where every table column and metrics.json figure is defined (named in each caption).
GLOSSARY = "docs/metrics.md"

SUMMARY_COLUMNS = ["experiment", "n_targets", "n_not_evaluated", "n_correct", "correct_rate", "correct_rate_ci95",
                   "full_coverage_rate", "n_stray_sprays", "saving", "precision", "recall", "f1"]


def sample_logs_dir() -> Path:
    return Path(__file__).resolve().parent.parent.parent / "sample_logs"


def _logs_for(paper: str, logs: list[str] | None) -> dict[str, Path]:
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


def _say(progress: bool, text: str) -> None:
    if progress:
        print(f"  {text}", file=sys.stderr, flush=True)


def _run_all(logs: dict[str, Path], runs_dir: Path, progress: bool) -> dict[str, RunOutcome]:
    """Replay each log into ``runs_dir/<log name>`` with that folder's own stage cache, as
    ``fieldeval run LOGS --out runs_dir`` does (so an earlier run there is reused)."""
    out = {}
    dirs = [runs_dir / _stem(p) for p in logs.values()]
    if len(set(dirs)) != len(dirs):
        raise FieldevalError("several logs share a name; their run folders would collide: "
                             + ", ".join(str(p) for p in logs.values()))
    for (name, log), run_dir in zip(logs.items(), dirs):
        _say(progress, f"[{log.name}] {name}: replaying into {run_dir} ...")
        t0 = time.perf_counter()
        run = run_log(log, run_dir)
        cached = run.metrics["performance"]["stages_from_cache"]
        _say(progress, f"[{log.name}] {name}: done in {time.perf_counter() - t0:.1f} s "
                       f"({sum(cached.values())} of {len(cached)} stages from the cache)")
        out[name] = run
    return out


def _stem(log: Path) -> str:
    return log.name.removesuffix(".mcap").removesuffix(".bag")


def _table(run: RunOutcome, name: str) -> pd.DataFrame | None:
    """The run's table ``stage.table``, None when the run did not make one."""
    return run.table(name) if name in run.table_files else None


def m_hydraulic(metrics: dict) -> bool:
    """Whether the run's chemical volume came from the hydraulics (else the orifice flow)."""
    return str(metrics.get("chemical", {}).get("model", "")).startswith("hydraulics")


def _summary_rows(paper: str, metrics: dict[str, dict]) -> list[dict]:
    ref = {c: PAPER_SUMMARY[paper].get(c) for c in SUMMARY_COLUMNS}
    return run_summary_rows(metrics) + [ref]


def _max_error_note(devs: dict[str, pd.DataFrame]) -> str:
    """Which plant gives each experiment's ME (maximum |d|), and how long its band was: one
    plant decides ME, so an outlier shows here and not in AE or RMSE."""
    parts = []
    for name, dev in devs.items():
        worst = pd.concat([pd.DataFrame({"abs_mm": dev[f"{edge}_mm"].abs().to_numpy(), "edge": edge,
                                         "row": np.arange(len(dev))}) for edge in ("d_u", "d_l")])
        worst = worst.dropna(subset=["abs_mm"]).sort_values("abs_mm", ascending=False, kind="stable")
        if worst.empty:
            continue
        edge = str(worst["edge"].iloc[0])
        r = dev.iloc[int(worst["row"].iloc[0])]
        band_m = float(r["y_end_m"] - r["y_start_m"])
        plant_m = band_m - (float(r["d_u_mm"]) + float(r["d_l_mm"])) / 1000.0
        parts.append(f"{name} plant {int(r['plant_id'])}, {edge} = {float(r[f'{edge}_mm']):.1f} mm "
                     f"(band {band_m:.2f} m over a {plant_m:.2f} m plant)")
    return ("ME is the single largest |d| of an experiment, one plant: " + "; ".join(parts) + ".") if parts else ""


def zhou2021(out_dir: Path, logs: list[str] | None, runs_dir: Path, progress: bool,
             timings: bool = False) -> list[Path]:
    runs = _run_all(_logs_for("zhou2021", logs), runs_dir, progress)
    metrics = {name: run.metrics for name, run in runs.items()}
    devs = {}
    for name, run in runs.items():
        dev = _table(run, "evaluate.plant_deviations")
        if dev is not None:   # the population of Table 1: evaluated plants with a band of their own
            devs[name] = dev[dev["evaluated"] & (dev["n_plants_in_group"] <= 1)]
    stats_note = (f"AE: mean |d|, ME: maximum |d|, RMSE: root mean square of d, ci80 / ci95: the central "
                  f"80 % / 95 % of the deviations ({GLOSSARY}).")
    tables = {
        "table1": zhou_table1_rows(metrics, "pooled"),
        "table1_d_u": zhou_table1_rows(metrics, "d_u"),
        "table1_d_l": zhou_table1_rows(metrics, "d_l"),
        "table1_vs_paper": zhou_table1_comparison(metrics, which="pooled"),
        "table1_onboard": zhou_table1_rows({n: m["onboard"] for n, m in metrics.items() if "onboard" in m}, "pooled"),
        "summary": _summary_rows("zhou2021", metrics),
    }
    captions = {
        "table1": "Descriptive statistics for spray deviation (mm), d_u and d_l pooled (Zhou et al. 2021, Table 1). "
                  "plants: evaluated plants with a band of their own, the population of the statistics (n = their "
                  "d_u and d_l values); shared_band_plants: evaluated plants whose band also served a neighbour, "
                  "left out here (metrics.json spray_deviation.shared_bands). d_u / d_l: how far the band went "
                  f"beyond the plant's leading / trailing edge (negative: that edge was left dry). {stats_note} "
                  + _max_error_note(devs),
        "table1_d_u": f"Spray deviation d_u (mm, leading edge) per experiment. {stats_note}",
        "table1_d_l": f"Spray deviation d_l (mm, trailing edge) per experiment. {stats_note}",
        "table1_vs_paper": f"Table 1: paper versus this replay (mm); difference_mm = measured - paper ({GLOSSARY}).",
        "table1_onboard": "Table 1 of the machine itself: its recorded commands' surveyed stains against the "
                          "surveyed plants (mm), the measurement Zhou et al. made with a ruler. " + stats_note,
        "summary": "Correct spray action, coverage, saving versus uniform spray and detection per experiment. "
                   "n_targets: surveyed targets the log covered (n_not_evaluated more were cut by the log's "
                   "start, end or damage). " + SUMMARY_NOTE,
    }
    columns = {"table1": TABLE1_COLUMNS, "table1_d_u": TABLE1_COLUMNS, "table1_d_l": TABLE1_COLUMNS,
               "table1_onboard": TABLE1_COLUMNS,
               "table1_vs_paper": COMPARISON_COLUMNS, "summary": SUMMARY_COLUMNS}
    written: list[Path] = []
    for name, rows in tables.items():
        digits = {"*": 1, "correct_rate": 3, "saving": 3, "precision": 3, "recall": 3, "f1": 3,
                  "full_coverage_rate": 3, "correct_rate_ci95": 3}
        written += write_table(rows, columns[name], out_dir, name, caption=captions[name], float_digits=digits).values()
    written.append(write_tables_json(tables, out_dir / "tables.json"))

    flows = {}
    for name, run in runs.items():
        flow = _table(run, "control.flow")  # the model behind chemical.saving
        if flow is None or m_hydraulic(run.metrics) is False:
            flow = _table(run, "actuate.flow")
        if flow is not None:
            flows[name] = pd.DataFrame({"t_s": (flow["t_ns"] - flow["t_ns"].iloc[0]) / 1e9,
                                        "target_lpm": flow["target_lpm"], "broadcast_lpm": flow["broadcast_lpm"]})
    if devs:
        written.append(plot_deviation_boxes({n: {"d_u": d["d_u_mm"].to_numpy(), "d_l": d["d_l_mm"].to_numpy()}
                                             for n, d in devs.items()}, out_dir / "fig15_spray_deviation.png"))
    if flows:
        savings = {n: metrics[n].get("chemical", {}).get("saving") for n in flows}
        orifice = [n for n in flows if not m_hydraulic(metrics[n])]
        caption = None if not orifice else (
            "Zhou et al. 2021, Fig 16: (a) volume rate of the targeted spray (solid) and of uniform spraying "
            "with every nozzle open over the same stretch (dashed), through the boom hydraulics, or the orifice "
            f"flow at the recorded pressure for {', '.join(orifice)}; (b) the accumulated volumes. The saving in "
            f"the legend is metrics.json chemical.saving ({GLOSSARY}).")
        written.append(plot_volume(flows, out_dir / "fig16_volume.png", savings=savings, caption=caption))
    _say(progress, "deposition sweep (Zhou Fig 11-13: the paper's heights, droplet counts and repeats) ...")
    written += deposition_sweep(out_dir, tables)
    return written


#: What the run-summary columns mean (both papers' summary tables).
SUMMARY_NOTE = ("correct_rate: share of the evaluated targets that a band of their own nozzle touched (Zhou's "
                "correct spray action), with its Wilson 95 % interval; full_coverage_rate: the stricter share whose "
                "whole length the bands covered without a gap; n_stray_sprays: bands that wetted no plant of their row; "
                "saving: 1 - targeted / uniform volume over the same stretch; precision, recall, f1: the detector "
                f"against the ground-truth boxes (IoU 0.5). Rates are fractions ({GLOSSARY}).")


def deposition_sweep(out_dir: Path, tables: dict[str, list[dict]]) -> list[Path]:
    """Zhou Fig 11-13: the paper's spray-height sweep (heights 0.1-0.5 m, 5-100 droplets,
    10 repeats); adds table ``deposition`` and rewrites tables.json."""
    from ..spray.sweep import PAPER_DROPLET_COUNTS, PAPER_HEIGHTS_M, PAPER_REPEATS, run_sweep, write_sweep_outputs

    rows = run_sweep(PAPER_HEIGHTS_M, PAPER_DROPLET_COUNTS, PAPER_REPEATS, seed=0)
    tables["deposition"] = [{k: r[k] for k in DEPOSITION_COLUMNS} for r in rows]
    written = list(write_table(tables["deposition"], DEPOSITION_COLUMNS, out_dir, "deposition",
                               caption="Deposition rate xi (Eq 20: fraction of the sprayed mass that landed on "
                                       "the plant) and c_v (Eq 21-22: coefficient of variation of the deposit over "
                                       "the plant) by spray height and droplets per step, mean and standard "
                                       f"deviation over 10 repeats (Zhou et al. 2021, Fig 11; {GLOSSARY}).",
                               float_digits={"*": 3, "height_m": 1}).values())
    written += [p for p in write_sweep_outputs(rows, out_dir, seed=0).values() if p.suffix == ".png"]
    written.append(write_tables_json(tables, out_dir / "tables.json"))
    return written


def nasir2023(out_dir: Path, logs: list[str] | None, runs_dir: Path, progress: bool,
              timings: bool = False) -> list[Path]:
    """The tobacco log's run summary, and Tables 4, 6, 7 and Fig 12 from the boom hydraulics
    under the cascaded controller with and without the feed-forward (Eq 8-11)."""
    from ..hydraulics import experiments

    chosen = _logs_for("nasir2023", logs)
    runs = _run_all(chosen, runs_dir, progress)
    metrics = {name: run.metrics for name, run in runs.items()}
    tables = {"summary": _summary_rows("nasir2023", metrics)}
    which = ("the tobacco sample log (nasir2023_tobacco.mcap)" if not logs
             else "the log(s) " + ", ".join(p.name for p in chosen.values()))
    written = list(write_table(tables["summary"], SUMMARY_COLUMNS, out_dir, "summary",
                               caption=f"Targeted spraying of {which}: correct spray, coverage, saving versus "
                                       f"uniform spray, detection. {SUMMARY_NOTE}",
                               float_digits={"*": 3}).values())
    _say(progress, "boom hydraulics (Nasir Tables 4, 6, 7 and Fig 12) ...")
    written += experiments.write_tables(out_dir)  # tables 4, 6, 7, fig 12 (and a tables.json we replace)
    tables.update(experiments.tables())
    from ..detection.table5 import write_table5

    _say(progress, f"detectors on the frames of {len(chosen)} log(s) (Nasir Table 5"
                   + (", with frames/s)" if timings else ")") + " ...")
    tables["table5"], files = write_table5(chosen, out_dir, timings=timings)  # Table 5 (+ table5_fps)
    written += files
    written.append(write_tables_json(tables, out_dir / "tables.json"))
    return sorted(set(written))


PAPERS: dict[str, Callable[..., list[Path]]] = {"zhou2021": zhou2021, "nasir2023": nasir2023}


def build_paper_tables(paper: str, out_dir: str | Path, *, logs: list[str] | None = None,
                       runs_dir: str | Path | None = None, progress: bool = True,
                       timings: bool = False) -> list[Path]:
    """Run the paper's logs (default: the committed sample logs) into ``runs_dir/<log name>``
    (default ``<out_dir>/../.runs/<paper>``) and write its tables/figures to ``out_dir``.
    ``timings``: also the wall-clock tables (Nasir ``table5_fps``), which differ between runs."""
    if paper not in PAPERS:
        raise FieldevalError(f"unknown paper {paper!r} (known: {', '.join(PAPERS)})")
    out_dir = Path(out_dir)
    runs = Path(runs_dir) if runs_dir else out_dir.parent / ".runs" / paper
    return PAPERS[paper](out_dir, logs, runs, progress, timings)
