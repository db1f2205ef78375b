"""Paper-style figures (matplotlib, Agg): Zhou 2021 Fig 15 (deviation boxes) and Fig 16
(target versus uniform spray volume).

Deterministic files: the figure is drawn on a bare ``Figure`` + Agg canvas (no pyplot state)
under matplotlib's default style, with fixed size and dpi, and saved without the
``Software`` (PNG) or creator/producer/date (PDF) metadata; same inputs and same matplotlib
give identical bytes. The file type follows the path's suffix (``.png`` or ``.pdf``).
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from pathlib import Path

import matplotlib.style
import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..errors import FieldevalError
from ..evaluation.deviation import require_columns
from ..evaluation.stats import chemical_saving, cumulative_volume_l
from ..io import atomic_write_bytes

DPI = 150
BOX_FIGSIZE_IN = (7.0, 4.0)
VOLUME_FIGSIZE_IN = (10.0, 4.0)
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


def _deviation_arrays(devs: Mapping[str, np.ndarray], experiment: str) -> tuple[np.ndarray, np.ndarray]:
    out = []
    for key in ("d_u", "d_l"):
        v = devs.get(key, devs.get(f"{key}_mm"))
        if v is None:
            raise FieldevalError(f"plot_deviation_boxes: experiment {experiment} has no {key} (or {key}_mm) values")
        a = np.asarray(v, dtype=float).ravel()
        out.append(a[np.isfinite(a)])
    return out[0], out[1]


def plot_deviation_boxes(dev_by_experiment: Mapping[str, Mapping[str, np.ndarray]], path: str | Path) -> Path:
    """Zhou 2021 Fig 15: for each experiment a U (d_u) and an L (d_l) box of the deviations in
    mm. As the figure's caption says: whiskers at the minimum and maximum, box from the first
    to the third quartile, band = median, red dot = mean. With min/max whiskers no point
    lies outside them, so the outlier crosses of the caption never appear (the caption's
    'cross' would need 1.5 IQR whiskers, which contradicts its min/max whiskers).
    ``dev_by_experiment``: ``{experiment: {"d_u": values, "d_l": values}}`` (``*_mm`` keys
    accepted); NaNs are dropped."""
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
        fig.tight_layout()
        return _save(fig, path)


def plot_volume(flow_by_experiment: Mapping[str, pd.DataFrame], path: str | Path) -> Path:
    """Zhou 2021 Fig 16: (a) instantaneous volume rate (L/min) of target and uniform
    (broadcast) spray over time, (b) accumulated volume (L, trapezoidal rule), with the
    saving ``1 - target/uniform`` at the end of each run in the legend. Each frame has
    columns ``t_s, target_lpm, broadcast_lpm``."""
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
        fig.tight_layout()
        return _save(fig, path)
