"""Figures over runs, in the style of :mod:`fieldeval.report.figures` (bare ``Figure`` on an
Agg canvas, default style, fixed size and dpi, caption under the axes, no file metadata:
same inputs give the same bytes). matplotlib is imported when a figure is drawn."""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

SWEEP_FIGSIZE_IN = (6.0, 3.6)


def save_figure(fig, path: Path) -> Path:
    """PNG without the ``Software`` metadata, written atomically (as figures._save does)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from ..io import atomic_write_bytes
    from ..report.figures import DPI

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    return atomic_write_bytes(path, buf.getvalue())


def _label(row: Mapping[str, Any], others: Sequence[str]) -> str:
    return ", ".join(f"{k} = {row[k]}" for k in others) or "all points"


def plot_metric_against(rows: Sequence[Mapping[str, Any]], key: str, metric: str, others: Sequence[str],
                        path: Path) -> Path:
    """``metric`` against the swept ``key`` (numbers on a numeric axis, anything else as
    categories in sweep order), one line per combination of the ``others`` keys; failed
    points (no value) are left out and said so in the caption."""
    import matplotlib.style
    from matplotlib.figure import Figure

    from ..report.figures import DPI, finish

    xs = list(dict.fromkeys(r[key] for r in rows))
    numeric = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs)
    series: dict[str, list[tuple[Any, float]]] = {}
    missing = 0
    for r in rows:
        if r.get(metric) is None:
            missing += 1
            continue
        x = r[key] if numeric else xs.index(r[key])
        series.setdefault(_label(r, others), []).append((x, float(r[metric])))
    with matplotlib.style.context("default"):
        fig = Figure(figsize=SWEEP_FIGSIZE_IN, dpi=DPI)
        ax = fig.add_subplot()
        for i, (label, pts) in enumerate(series.items()):
            pts.sort()
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", color=f"C{i % 10}", label=label)
        if not numeric:
            ax.set_xticks(range(len(xs)), [str(x) for x in xs])
        ax.set_xlabel(key)
        ax.set_ylabel(metric)
        ax.set_title(f"{metric} against {key}")
        if series and (others or len(series) > 1):
            ax.legend(fontsize="small")
        caption = (f"fieldeval sweep: {metric} (metrics.json) of each grid point against the pipeline key {key}"
                   + (f", one line per value of {', '.join(others)}" if others else "") + "."
                   + (f" {missing} point(s) without a value (failed, or n/a) are not drawn." if missing else ""))
        finish(fig, caption)
        return save_figure(fig, path)


def plot_deviation_ecdf(devs: Mapping[str, Any], path: Path) -> Path:
    """Empirical CDF of d_u and d_l (mm) per group: the share of plants whose deviation is
    at most x (NaNs, plants without a band, left out)."""
    import matplotlib.style
    import numpy as np
    from matplotlib.figure import Figure

    from ..report.figures import DPI, finish

    with matplotlib.style.context("default"):
        fig = Figure(figsize=(10.0, 3.8), dpi=DPI)
        axes = fig.subplots(1, 2, sharey=True)
        for ax, col, name in zip(axes, ("d_u_mm", "d_l_mm"), ("d_u (leading edge)", "d_l (trailing edge)")):
            for i, (label, d) in enumerate(devs.items()):
                x = np.sort(d[col].to_numpy(float))
                x = x[np.isfinite(x)]
                if x.size:
                    ax.step(x, np.arange(1, x.size + 1) / x.size, where="post", color=f"C{i % 10}",
                            label=f"{label} (n = {x.size})")
            ax.axvline(0.0, color="0.6", linewidth=0.8, linestyle="--")
            ax.set_xlabel(f"{name} (mm)")
            ax.set_title(f"ECDF of {name}")
            ax.legend(fontsize="small", loc="lower right")
        axes[0].set_ylabel("share of plants with deviation <= x")
        finish(fig, "Empirical cumulative distribution of the spray deviations of the evaluated plants with a band "
                    "of their own, per group (a group of several runs pools their plants); positive: the band went "
                    "beyond the plant edge, negative: that edge was left dry (docs/metrics.md).")
        return save_figure(fig, path)


def plot_track_errors(d, label: str, path: Path) -> Path:
    """Per-plant d_u and d_l (mm) against the plant's position along the track (the middle
    of its extent, ``(y_start_m + y_end_m) / 2``), one marker per plant and edge."""
    import matplotlib.style
    from matplotlib.figure import Figure

    from ..report.figures import DPI, finish

    y = (d["y_start_m"] + d["y_end_m"]) / 2.0 if {"y_start_m", "y_end_m"} <= set(d.columns) else d["plant_id"]
    with matplotlib.style.context("default"):
        fig = Figure(figsize=(10.0, 3.4), dpi=DPI)
        ax = fig.add_subplot()
        ax.axhline(0.0, color="0.6", linewidth=0.8, linestyle="--")
        ax.plot(y, d["d_u_mm"], "^", color="C0", markersize=4, label="d_u (leading edge)")
        ax.plot(y, d["d_l_mm"], "v", color="C1", markersize=4, label="d_l (trailing edge)")
        ax.set_xlabel("position along the track (m)" if "y_start_m" in d.columns else "plant id")
        ax.set_ylabel("spray deviation (mm)")
        ax.set_title(f"Spray deviation along the track: {label}")
        ax.legend(fontsize="small")
        finish(fig, f"Per-plant spray deviation of {label} against where the plant lies along the track "
                    "(evaluated plants with a band of their own; several runs of a group overlay).")
        return save_figure(fig, path)
