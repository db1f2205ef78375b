"""Fig 11-13-style plots of the spray simulation (Zhou et al. 2021).

Figures are built with ``matplotlib.figure.Figure`` (no pyplot state, no GUI backend) and saved
atomically as PNG without the matplotlib version stamp, so identical data give identical files
for a given matplotlib.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ..io import atomic_write_bytes
from .flight import PLANT, Landing


def save(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Write a figure as PNG (atomic, no 'Software' metadata)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    return atomic_write_bytes(path, buf.getvalue())


def _by_height(rows: list[dict]) -> dict[float, list[dict]]:
    out: dict[float, list[dict]] = {}
    for r in sorted(rows, key=lambda r: (r["height_m"], r["droplets"])):
        out.setdefault(float(r["height_m"]), []).append(r)
    return out


def _nan(v) -> float:
    return float("nan") if v is None else float(v)


def sweep_figure(rows: list[dict]) -> Figure:
    """Fig 11: (a) xi and (b) c_v against droplets per step, one line per spray height (+- 1 std)."""
    fig = Figure(figsize=(10, 4.2))
    ax_xi, ax_cv = fig.subplots(1, 2)
    for h, rs in _by_height(rows).items():
        n = [r["droplets"] for r in rs]
        for ax, key in ((ax_xi, "deposition_rate"), (ax_cv, "cv")):
            y = np.array([_nan(r[key]) for r in rs])
            e = np.array([_nan(r.get(key + "_std")) for r in rs])
            ax.errorbar(n, y, yerr=np.nan_to_num(e), marker="o", ms=3, capsize=2, label=f"{h:.2f} m")
    ax_xi.set(
        xlabel="droplets per spray step", ylabel="deposition rate xi", title="(a) deposition rate (Eq 20)"
    )
    ax_cv.set(xlabel="droplets per spray step", ylabel="c_v", title="(b) coefficient of variation (Eq 21-22)")
    ax_xi.legend(title="spray height", fontsize=8)
    for ax in (ax_xi, ax_cv):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def height_figure(rows: list[dict]) -> Figure:
    """xi and c_v against spray height at the largest droplet count of the sweep."""
    n_max = max(r["droplets"] for r in rows)
    rs = sorted((r for r in rows if r["droplets"] == n_max), key=lambda r: r["height_m"])
    h = [r["height_m"] for r in rs]
    fig = Figure(figsize=(5.5, 4))
    ax = fig.subplots()
    ax.errorbar(h, [_nan(r["deposition_rate"]) for r in rs], yerr=np.nan_to_num([_nan(r["deposition_rate_std"]) for r in rs]),
                marker="o", capsize=2, label="deposition rate xi")  # fmt: skip
    ax.errorbar(h, [_nan(r["cv"]) for r in rs], yerr=np.nan_to_num([_nan(r["cv_std"]) for r in rs]),
                marker="s", capsize=2, label="c_v")  # fmt: skip
    ax.set(xlabel="spray height (m)", ylabel="value", title=f"{n_max} droplets per step")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


def _scatter_deposits(ax, cloud: np.ndarray, lnd: Landing, a: int, b: int) -> None:
    ax.scatter(cloud[:, a], cloud[:, b], s=0.3, c="0.75", rasterized=True)
    on = lnd.fate == PLANT
    ax.scatter(lnd.position_m[~on, a], lnd.position_m[~on, b], s=2, c="tab:blue", label="ground")
    ax.scatter(lnd.position_m[on, a], lnd.position_m[on, b], s=3, c="tab:red", label="plant")


def top_views_figure(cloud: np.ndarray, views: list[tuple[float, Landing]], droplets: int) -> Figure:
    """Fig 12: top view of the deposit for each spray height (grey: plant points)."""
    fig = Figure(figsize=(3.2 * len(views), 3.4))
    axes = np.atleast_1d(fig.subplots(1, len(views)))
    lo, hi = cloud.min(axis=0), cloud.max(axis=0)
    half = 0.75 * float(max(hi[0] - lo[0], hi[1] - lo[1]))
    cx, cy = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])
    for ax, (h, lnd) in zip(axes, views):
        _scatter_deposits(ax, cloud, lnd, 0, 1)
        ax.set(title=f"h = {h:.2f} m, {droplets}/step", xlabel="x (m)", ylabel="y (m)", aspect="equal",
               xlim=(cx - half, cx + half), ylim=(cy - half, cy + half))  # fmt: skip
    axes[0].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return fig


def front_oblique_figure(cloud: np.ndarray, lnd: Landing, height_m: float, droplets: int) -> Figure:
    """Fig 13: (a) front view (x-z) and (b) oblique 3-D view of the deposit."""
    fig = Figure(figsize=(10, 4.5))
    ax = fig.add_subplot(1, 2, 1)
    _scatter_deposits(ax, cloud, lnd, 0, 2)
    ax.set(title=f"(a) front view, h = {height_m:.2f} m, {droplets}/step", xlabel="x (m)", ylabel="z (m)")
    ax.legend(fontsize=7)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    ax3.scatter(cloud[:, 0], cloud[:, 1], cloud[:, 2], s=0.3, c="0.7", rasterized=True)
    on = lnd.fate == PLANT
    p = lnd.position_m
    ax3.scatter(p[on, 0], p[on, 1], p[on, 2], s=3, c="tab:red")
    ax3.scatter(p[~on, 0], p[~on, 1], p[~on, 2], s=1, c="tab:blue")
    ax3.view_init(elev=30, azim=-60)
    ax3.set(title="(b) oblique view", xlabel="x (m)", ylabel="y (m)", zlabel="z (m)")
    fig.tight_layout()
    return fig


def deposit_maps_figure(
    cloud: np.ndarray, lnd: Landing, height_m: float, droplets: int, cell_m: float = 0.005
) -> Figure:
    """Top-view deposit maps (mass per ``cell_m`` cell, mg): (a) on the ground, (b) on the plant."""
    from .metrics import deposit_map_kg

    lo, hi = cloud.min(axis=0), cloud.max(axis=0)
    half = 0.75 * float(max(hi[0] - lo[0], hi[1] - lo[1]))
    cx, cy = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])
    xe = cx + np.arange(-half, half + cell_m / 2, cell_m)
    ye = cy + np.arange(-half, half + cell_m / 2, cell_m)
    on = lnd.fate == PLANT
    fig = Figure(figsize=(10, 4.4))
    axes = fig.subplots(1, 2)
    for ax, mask, title in ((axes[0], ~on, "(a) ground"), (axes[1], on, "(b) plant (top view)")):
        grid = deposit_map_kg(lnd.position_m[mask, :2], lnd.mass_kg[mask], xe, ye) * 1e6
        im = ax.pcolormesh(xe, ye, np.ma.masked_equal(grid, 0.0), cmap="viridis", shading="flat")
        ax.set(
            title=f"{title}, h = {height_m:.2f} m, {droplets}/step",
            xlabel="x (m)",
            ylabel="y (m)",
            aspect="equal",
        )
        fig.colorbar(im, ax=ax, label=f"deposit per {cell_m * 1000:.0f} mm cell (mg)")
    axes[1].scatter(cloud[:, 0], cloud[:, 1], s=0.1, c="0.6", alpha=0.3, rasterized=True)
    fig.tight_layout()
    return fig
