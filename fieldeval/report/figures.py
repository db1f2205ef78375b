"""Paper-style figures (matplotlib, Agg): Zhou 2021 Fig 15 (deviation boxes) and Fig 16
(target versus uniform spray volume). Every figure carries its caption under the axes
(:func:`finish`), and a key for every mark it draws.

Deterministic files: the figure is drawn on a bare ``Figure`` + Agg canvas (no pyplot state)
under matplotlib's default style, with fixed size and dpi, and saved without the
``Software`` (PNG) or creator/producer/date (PDF) metadata; same inputs and same matplotlib
give identical bytes. The file type follows the path's suffix (``.png`` or ``.pdf``).
"""

from __future__ import annotations

import io
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib.style
import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from ..errors import FieldevalError
from ..evaluation.deviation import require_columns
from ..evaluation.stats import chemical_saving, cumulative_volume_l
from ..io import atomic_write_bytes

DPI = 150
BOX_FIGSIZE_IN = (7.0, 4.0)
VOLUME_FIGSIZE_IN = (10.0, 4.0)
CAPTION_PT = 8.0
#: average advance of a caption character in em (DejaVu Sans is about 0.55; a margin on top)
_CHAR_EM = 0.6
_METADATA = {
    ".png": {"Software": None},
    ".pdf": {"Creator": None, "Producer": None, "CreationDate": None},
}


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _METADATA:
        raise FieldevalError(f"figure {path}: unsupported file type {path.suffix!r} (expected .png or .pdf)")
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format=suffix[1:], dpi=DPI, metadata=_METADATA[suffix])
    return atomic_write_bytes(path, buf.getvalue())


def finish(fig: Figure, caption: str, legend: tuple[Sequence, Sequence[str]] | None = None,
           legend_cols: int | None = None) -> Figure:
    """Lay ``fig`` out with, under its axes, an optional figure-wide legend (``(handles,
    labels)``, one row unless ``legend_cols``) and the ``caption`` sentence(s) wrapped to the
    figure width. The figure grows by their height, so the axes keep the size they had."""
    width_in, height_in = (float(v) for v in fig.get_size_inches())
    chars = max(30, int(width_in * 72.0 / (_CHAR_EM * CAPTION_PT)))
    lines = textwrap.wrap(" ".join(caption.split()), chars)
    caption_in = (1.3 * len(lines) + 0.9) * CAPTION_PT / 72.0
    legend_rows = 0
    if legend:
        cols = legend_cols or len(legend[1])
        legend_rows = -(-len(legend[1]) // cols)
    legend_in = (0.22 * legend_rows + 0.1) if legend_rows else 0.0
    total_in = height_in + caption_in + legend_in
    fig.set_size_inches(width_in, total_in)
    fig.text(0.012, 0.45 * CAPTION_PT / 72.0 / total_in, "\n".join(lines), fontsize=CAPTION_PT, ha="left",
             va="bottom", linespacing=1.3)
    if legend_rows:
        fig.legend(*legend, loc="lower center", bbox_to_anchor=(0.5, caption_in / total_in), ncols=cols,
                   fontsize="small", frameon=False)
    fig.tight_layout(rect=(0.0, (caption_in + legend_in) / total_in, 1.0, 1.0))
    return fig


def _deviation_arrays(devs: Mapping[str, np.ndarray], experiment: str) -> tuple[np.ndarray, np.ndarray]:
    out = []
    for key in ("d_u", "d_l"):
        v = devs.get(key, devs.get(f"{key}_mm"))
        if v is None:
            raise FieldevalError(f"plot_deviation_boxes: experiment {experiment} has no {key} (or {key}_mm) values")
        a = np.asarray(v, dtype=float).ravel()
        out.append(a[np.isfinite(a)])
    return out[0], out[1]


def plot_deviation_boxes(dev_by_experiment: Mapping[str, Mapping[str, np.ndarray]], path: str | Path,
                         caption: str | None = None) -> Path:
    """Zhou 2021 Fig 15: for each experiment a U (d_u) and an L (d_l) box of the deviations in
    mm. As the figure's caption says: whiskers at the minimum and maximum, box from the first
    to the third quartile, band = median, red dot = mean. With min/max whiskers no point
    lies outside them, so the outlier crosses of the caption never appear (the caption's
    'cross' would need 1.5 IQR whiskers, which contradicts its min/max whiskers).
    ``dev_by_experiment``: ``{experiment: {"d_u": values, "d_l": values}}`` (``*_mm`` keys
    accepted); NaNs are dropped. The key explains box, band, dot and whiskers; ``caption``
    replaces the default caption."""
    if not dev_by_experiment:
        raise FieldevalError("plot_deviation_boxes: no experiments given")
    data, positions, labels = [], [], []
    for i, (exp, devs) in enumerate(dev_by_experiment.items()):
        d_u, d_l = _deviation_arrays(devs, exp)
        data += [d_u, d_l]
        positions += [3 * i + 1, 3 * i + 2]
        labels += [f"U\n{exp}", f"L\n{exp}"]
    with matplotlib.style.context("default"):
        fig = Figure(figsize=BOX_FIGSIZE_IN, dpi=DPI)
        ax = fig.add_subplot()
        ax.axhline(0.0, color="0.6", linewidth=0.8, linestyle="--", zorder=0)
        ax.boxplot(data, positions=positions, whis=(0, 100), showmeans=True, widths=0.7,
                   medianprops={"color": "tab:blue", "linewidth": 1.5},
                   meanprops={"marker": "o", "markerfacecolor": "red", "markeredgecolor": "red", "markersize": 5},
                   flierprops={"marker": "x", "markeredgecolor": "black"})
        ax.set_xticks(positions, labels)
        ax.set_xlim(0, 3 * len(dev_by_experiment))
        ax.set_ylabel("Spray deviation (mm)")
        ax.set_title(r"Spray deviation $d_u$ (U) and $d_l$ (L) per experiment")
        key = [Patch(facecolor="white", edgecolor="black", label="box: 1st to 3rd quartile"),
               Line2D([], [], color="tab:blue", linewidth=1.5, label="band: median"),
               Line2D([], [], color="red", marker="o", linestyle="none", markersize=5, label="dot: mean"),
               Line2D([], [], color="black", marker="_", markersize=10, label="whiskers: minimum, maximum"),
               Line2D([], [], color="0.6", linewidth=0.8, linestyle="--", label="0 mm: band edge at plant edge")]
        finish(fig, caption or _BOX_CAPTION, legend=(key, [h.get_label() for h in key]), legend_cols=3)
        return _save(fig, path)


_BOX_CAPTION = ("Spray deviation of each evaluated plant with a band of its own (Zhou et al. 2021, Fig 15): "
                "U = d_u at the leading edge, L = d_l at the trailing edge, positive where the band went "
                "beyond the plant edge (docs/metrics.md).")
_VOLUME_CAPTION = ("Zhou et al. 2021, Fig 16: (a) volume rate through the boom hydraulics of the targeted "
                   "spray (solid) and of uniform spraying with every nozzle open over the same stretch "
                   "(dashed); (b) the accumulated volumes. The saving in the legend is metrics.json "
                   "chemical.saving, 1 - targeted / uniform volume (docs/metrics.md).")


def plot_volume(flow_by_experiment: Mapping[str, pd.DataFrame], path: str | Path,
                savings: Mapping[str, float] | None = None, caption: str | None = None) -> Path:
    """Zhou 2021 Fig 16: (a) instantaneous volume rate (L/min) of target and uniform
    (broadcast) spray over time, (b) accumulated volume (L, trapezoidal rule), with the
    saving ``1 - target/uniform`` of each run in the legend: ``savings[experiment]`` where
    given (the figure of metrics.json, so that legend, tables and CLI agree), else the end
    of the plotted curves. Each frame has columns ``t_s, target_lpm, broadcast_lpm``."""
    if not flow_by_experiment:
        raise FieldevalError("plot_volume: no experiments given")
    with matplotlib.style.context("default"):
        fig = Figure(figsize=VOLUME_FIGSIZE_IN, dpi=DPI)
        ax_rate, ax_acc = fig.subplots(1, 2)
        rate_max = 0.0
        for i, (exp, df) in enumerate(flow_by_experiment.items()):
            require_columns(df, ("t_s", "target_lpm", "broadcast_lpm"), f"plot_volume: experiment {exp}")
            t = df["t_s"].to_numpy(float)
            q_t = df["target_lpm"].to_numpy(float)
            q_b = df["broadcast_lpm"].to_numpy(float)
            v_t, v_b = cumulative_volume_l(t, q_t), cumulative_volume_l(t, q_b)
            finite = np.concatenate([q_t, q_b])
            finite = finite[np.isfinite(finite)]
            rate_max = max(rate_max, float(finite.max()) if finite.size else 0.0)
            color = f"C{i % 10}"
            ax_rate.plot(t, q_b, color=color, linestyle="--", linewidth=1.0, label=f"{exp} uniform")
            ax_rate.plot(t, q_t, color=color, linestyle="-", linewidth=1.0, label=f"{exp} target")
            saving = chemical_saving(v_t[-1], v_b[-1])["saving"] if t.size else float("nan")
            if savings is not None and savings.get(exp) is not None:
                saving = float(savings[exp])
            ax_acc.plot(t, v_b, color=color, linestyle="--", linewidth=1.2, label=f"{exp} uniform")
            ax_acc.plot(t, v_t, color=color, linestyle="-", linewidth=1.2,
                        label=f"{exp} target (saving {100.0 * saving:.1f} %)")
        ax_rate.set_xlabel("Time (s)")
        ax_rate.set_ylabel("Volume rate (L/min)")
        ax_rate.set_title("(a) Instantaneous volume rate")
        ax_acc.set_xlabel("Time (s)")
        ax_acc.set_ylabel("Accumulated volume (L)")
        ax_acc.set_title("(b) Accumulated volume")
        # head room above the highest rate so that the legend covers no curve
        ax_rate.set_ylim(0.0, 1.5 * rate_max if rate_max > 0 else 1.0)
        ax_rate.legend(loc="upper right", fontsize="small", ncols=2)
        ax_acc.legend(loc="upper left", fontsize="small")
        finish(fig, caption or _VOLUME_CAPTION)
        return _save(fig, path)
