"""Zhou et al. 2021: Table 1 (pooled d_u/d_l per experiment E1-E3, and each separately), the
paper versus measured comparison, the correct-spray / saving summary next to the paper's
99.1 % and 46.8 %, Fig 15 (deviation boxes), Fig 16 (instantaneous and accumulated volume)
and the spray-height sweep of Fig 11-13."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..report.figures import plot_deviation_boxes, plot_volume
from ..report.tables import (
    COMPARISON_COLUMNS,
    TABLE1_COLUMNS,
    write_table,
    write_tables_json,
    zhou_table1_comparison,
    zhou_table1_rows,
)
from .common import GLOSSARY, SUMMARY_COLUMNS, SUMMARY_NOTE, logs_for, m_hydraulic, run_all, say, summary_rows, table_of

DEPOSITION_COLUMNS = ["height_m", "droplets", "deposition_rate", "deposition_rate_std", "cv", "cv_std"]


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


def build(out_dir: Path, logs: list[str] | None, runs_dir: Path, progress: bool,
             timings: bool = False) -> list[Path]:
    runs = run_all(logs_for("zhou2021", logs), runs_dir, progress)
    metrics = {name: run.metrics for name, run in runs.items()}
    devs = {}
    for name, run in runs.items():
        dev = table_of(run, "evaluate.plant_deviations")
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
        "summary": summary_rows("zhou2021", metrics),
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
        written += write_table(rows, columns[name], out_dir, name, caption=captions[name]).values()
    written.append(write_tables_json(tables, out_dir / "tables.json"))

    flows = {}
    for name, run in runs.items():
        flow = table_of(run, "volume.flow")  # the model behind chemical.saving
        if flow is None or m_hydraulic(run.metrics) is False:
            flow = table_of(run, "actuate.flow")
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
    say(progress, "deposition sweep (Zhou Fig 11-13: the paper's heights, droplet counts and repeats) ...")
    written += deposition_sweep(out_dir, tables)
    return written


def deposition_sweep(out_dir: Path, tables: dict[str, list[dict]]) -> list[Path]:
    """Zhou Fig 11-13: the paper's spray-height sweep (heights 0.1-0.5 m, 5-100 droplets,
    10 repeats); adds table ``deposition`` and rewrites tables.json."""
    from ..report.spray import write_outputs
    from ..spray.sweep import SweepSpec, run

    spec = SweepSpec(seed=0)   # the paper's grid: heights 0.1-0.5 m, 5-100 droplets, 10 repeats
    rows = run(spec)
    tables["deposition"] = [{k: r[k] for k in DEPOSITION_COLUMNS} for r in rows]
    written = list(write_table(tables["deposition"], DEPOSITION_COLUMNS, out_dir, "deposition",
                               caption="Deposition rate xi (Eq 20: fraction of the sprayed mass that landed on "
                                       "the plant) and c_v (Eq 21-22: coefficient of variation of the deposit over "
                                       "the plant) by spray height and droplets per step, mean and standard "
                                       f"deviation over 10 repeats (Zhou et al. 2021, Fig 11; {GLOSSARY}).").values())
    written += [p for p in write_outputs(rows, out_dir, spec).values() if p.suffix == ".png"]
    written.append(write_tables_json(tables, out_dir / "tables.json"))
    return written
