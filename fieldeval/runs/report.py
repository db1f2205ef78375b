"""Reports over a user's own runs (``fieldeval report RUN... --out DIR [--group-by LABEL]``).

Runs are grouped by the value of one metrics.json key (``--group-by log.file``,
``--group-by pipeline.overrides.schedule.margin_m``; default: each run its own group,
named after its folder). Per group:

- Zhou et al. 2021 Table 1 (pooled, d_u, d_l) and the run summary (correct spray, saving,
  detection) as Markdown, LaTeX and CSV (:func:`fieldeval.report.tables.write_table`), and
  ``tables.json``;
- figures: deviation boxes (``fig15_deviation_boxes.png``, Fig 15 style,
  :func:`fieldeval.report.figures.plot_deviation_boxes`), deviation ECDFs
  (``deviation_ecdf.png``), and each group's per-plant deviations along the track
  (``track_<ii>.png``, groups in table order).

A group of several runs is **pooled**, never averaged: Table 1 statistics are computed over
the union of the runs' evaluated own-band plants (:func:`fieldeval.evaluation.stats.spray_deviation_metrics`,
seed and bootstrap samples of the group's first run), rates from summed counts
(correct spray = sum n_correct / sum n_targets, its Wilson interval on those sums), the
saving from summed volumes (1 - sum target_l / sum broadcast_l), precision / recall / F1
from summed tp, fp, fn. A group of one run shows that run's metrics.json figures as they are.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from ..errors import FieldevalError
from .compare import Run, load_run, own_band_deviations
from .registry import flatten_metrics

SUMMARY_COLUMNS = ["experiment", "n_targets", "n_not_evaluated", "n_correct", "correct_rate", "correct_rate_ci95",
                   "full_coverage_rate", "n_stray_sprays", "saving", "precision", "recall", "f1"]


def group_runs(runs: Sequence[Run], group_by: str | None) -> dict[str, list[Run]]:
    """Runs by label, in first-seen order: the folder name (made unique), or the value of
    the flattened metrics.json key ``group_by`` (``n/a`` where a run lacks it)."""
    groups: dict[str, list[Run]] = {}
    if not group_by:
        for r in runs:
            label, i = r.run_dir.name, 2
            while label in groups:
                label, i = f"{r.run_dir.name} ({i})", i + 1
            groups[label] = [r]
        return groups
    flats = [flatten_metrics(r.metrics) for r in runs]
    if not any(group_by in f for f in flats):
        close = difflib.get_close_matches(group_by, sorted({k for f in flats for k in f}), n=3, cutoff=0.5)
        raise FieldevalError(f"--group-by {group_by}: no run's metrics.json has it"
                             + (f"; close: {', '.join(close)}" if close else ""))
    for r, f in zip(runs, flats):
        groups.setdefault(str(f.get(group_by, "n/a")), []).append(r)
    return groups


def _deviations(group: Sequence[Run]) -> pd.DataFrame:
    tables = [own_band_deviations(r.run_dir) for r in group]
    missing = [str(r.run_dir) for r, t in zip(group, tables) if t is None]
    if missing:
        raise FieldevalError(f"{missing[0]}: no tables/evaluate.plant_deviations.parquet (not a complete run folder)")
    return pd.concat(tables, ignore_index=True)


def _resolved(run: Run, section: str, key: str, default: Any) -> Any:
    import json

    try:
        manifest = json.loads((run.run_dir / "manifest.json").read_text())
        return manifest["pipeline"]["resolved"][section][key]
    except (OSError, ValueError, KeyError):
        return default


def _sum(group: Sequence[Run], section: str, key: str) -> float | None:
    vals = [(r.metrics.get(section) or {}).get(key) for r in group]
    return None if any(v is None for v in vals) else sum(vals)


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or not b else a / b


def pooled_metrics(group: Sequence[Run]) -> dict[str, Any]:
    """One metrics.json-shaped dict for a group (module docstring: pooled, not averaged)."""
    from ..evaluation.stats import spray_deviation_metrics, wilson_interval

    if len(group) == 1:
        return group[0].metrics
    first = group[0]
    dev = spray_deviation_metrics(_deviations(group), seed=int(_resolved(first, "pipeline", "seed", 0)),
                                  n_boot=int(_resolved(first, "evaluate", "bootstrap_samples", 2000)))
    dev["n_plants_own_band"] = _sum(group, "spray_deviation", "n_plants_own_band")
    dev["n_plants_shared_band"] = _sum(group, "spray_deviation", "n_plants_shared_band")
    n, k = _sum(group, "correct_spray", "n_targets"), _sum(group, "correct_spray", "n_correct")
    cs = {"n_targets": n, "n_correct": k, "rate": _ratio(k, n),
          "rate_ci95": list(wilson_interval(int(k), int(n))) if n else None,
          "full_coverage_rate": _ratio(_sum(group, "correct_spray", "n_full_coverage"), n),
          "n_stray_sprays": _sum(group, "correct_spray", "n_stray_sprays")}
    target, broadcast = _sum(group, "chemical", "target_l"), _sum(group, "chemical", "broadcast_l")
    tp, fp, fn = (_sum(group, "detection", k) for k in ("tp", "fp", "fn"))
    p = _ratio(tp, None if tp is None or fp is None else tp + fp)
    rc = _ratio(tp, None if tp is None or fn is None else tp + fn)
    det = {"precision": p, "recall": rc, "f1": None if not p or not rc else 2 * p * rc / (p + rc)}
    return {"spray_deviation": dev, "correct_spray": cs,
            "chemical": {"saving": None if target is None or not broadcast else 1.0 - target / broadcast},
            "detection": det,
            "coverage": {"n_targets": _sum(group, "coverage", "n_targets"),
                         "n_evaluated": _sum(group, "coverage", "n_evaluated")}}


def _captions(groups: Mapping[str, list[Run]], group_by: str | None) -> tuple[str, str]:
    how = (f"Groups: runs with the same {group_by}; " if group_by else "One row per run; ") + \
        ("a group of several runs is pooled over its plants, targets and volumes, not averaged "
         "(docs/compare.md). " if any(len(g) > 1 for g in groups.values()) else "")
    table1 = (how + "Spray deviation (mm) of the evaluated plants with a band of their own (Zhou et al. 2021, "
              "Table 1): AE = mean |d|, ME = max |d|, RMSE; ci80 / ci95: central intervals of the deviations "
              "(docs/metrics.md).")
    summary = (how + "Correct spray rate with its Wilson 95 % interval, full coverage, stray sprays, saving "
               "versus uniform spray, detector precision / recall / F1 (fractions; docs/metrics.md).")
    return table1, summary


def write_report(specs: Sequence[str], out: str | Path, *, group_by: str | None = None,
                 registry: str | Path | None = None, html: bool = True, summary=None) -> list[Path]:
    """Tables and figures over the runs ``specs`` (folders or registry ids) into ``out``, and
    (``html``) ``out/report.html`` with every run's evidence cards (:mod:`.html_report`;
    ``summary(label, metrics)`` gives each run's summary line)."""
    from ..report.tables import TABLE1_COLUMNS, run_summary_rows, write_table, write_tables_json, zhou_table1_rows

    if not specs:
        raise FieldevalError("fieldeval report needs at least one RUN (a run folder or a registry id)")
    out = Path(out)
    runs = [load_run(s, registry) for s in specs]
    groups = group_runs(runs, group_by)
    metrics = {label: pooled_metrics(g) for label, g in groups.items()}
    tables = {"table1": zhou_table1_rows(metrics, "pooled"), "table1_d_u": zhou_table1_rows(metrics, "d_u"),
              "table1_d_l": zhou_table1_rows(metrics, "d_l"), "summary": run_summary_rows(metrics)}
    cap1, cap_summary = _captions(groups, group_by)
    written: list[Path] = []
    for name, rows in tables.items():
        cols = SUMMARY_COLUMNS if name == "summary" else TABLE1_COLUMNS
        cap = cap_summary if name == "summary" else cap1 + {"table1": " d_u and d_l pooled.",
                                                             "table1_d_u": " d_u (leading edge).",
                                                             "table1_d_l": " d_l (trailing edge)."}[name]
        written += write_table(rows, cols, out, name, caption=cap).values()
    written.append(write_tables_json(tables, out / "tables.json"))
    figures = write_figures({label: _deviations(g) for label, g in groups.items()}, out, group_by)
    written += figures
    if html:
        from .html_report import write_html

        names = {"table1": "Table 1 (Zhou et al. 2021), d_u and d_l pooled", "table1_d_u": "Table 1, d_u",
                 "table1_d_l": "Table 1, d_l", "summary": "Run summary"}
        page_tables = {names[k]: (rows, SUMMARY_COLUMNS if k == "summary" else TABLE1_COLUMNS,
                                  cap_summary if k == "summary" else cap1) for k, rows in tables.items()}
        labels = [lab for lab, g in groups.items() for _ in g] if not group_by else [r.run_dir.name for r in runs]
        written.append(write_html(out, [(lab, r.run_dir, r.metrics) for lab, r in zip(labels, runs)], page_tables,
                                  [(p.name, p.stem.replace("_", " ")) for p in figures], summary=summary,
                                  title="fieldeval report"))
    return written


def write_figures(devs: Mapping[str, pd.DataFrame], out: Path, group_by: str | None = None) -> list[Path]:
    """Fig 15-style boxes, deviation ECDFs and, per group, the deviations along the track."""
    from ..report.figures import plot_deviation_boxes
    from .plots import plot_deviation_ecdf, plot_track_errors

    written = [plot_deviation_boxes({k: {"d_u": d["d_u_mm"].to_numpy(), "d_l": d["d_l_mm"].to_numpy()}
                                     for k, d in devs.items()}, out / "fig15_deviation_boxes.png"),
               plot_deviation_ecdf(devs, out / "deviation_ecdf.png")]
    for i, (label, d) in enumerate(devs.items()):
        title = f"{group_by} = {label}" if group_by else label
        written.append(plot_track_errors(d, title, out / f"track_{i:02d}.png"))
    return written
