"""Fig 11-13-style plots of the spray simulation (Zhou et al. 2021), and
:func:`write_outputs`, which writes a sweep's CSV and those figures.

Figures are built with ``matplotlib.figure.Figure`` (no pyplot state, no GUI backend) and saved
atomically as PNG without the matplotlib version stamp, so identical data give identical files
for a given matplotlib. Each figure has its caption under the axes and a key for every mark
(:func:`fieldeval.report.figures.finish`).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import MaxNLocator

from ..errors import FieldevalError
from ..io import atomic_write_bytes, atomic_write_text
from ..spray.flight import PLANT, Landing
from ..spray.hits import CloudIndex
from ..spray.sweep import ROW_FIELDS, SweepSpec, index_for, pass_rng, simulate_pass
from .figures import finish
from .tables import rounded_rows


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


def _repeats(rows: list[dict]) -> str:
    n = sorted({int(r["repeats"]) for r in rows if r.get("repeats") is not None})
    return "/".join(map(str, n)) if n else "the"


XI_LABEL = "deposition rate xi (fraction)"
CV_LABEL = "coefficient of variation c_v (-)"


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
    ax_xi.set(xlabel="droplets per spray step", ylabel=XI_LABEL, title="(a) deposition rate (Eq 20)")
    ax_cv.set(xlabel="droplets per spray step", ylabel=CV_LABEL, title="(b) coefficient of variation (Eq 21-22)")
    ax_xi.legend(title="spray height", fontsize=8)
    for ax in (ax_xi, ax_cv):
        ax.grid(alpha=0.3)
    finish(fig, f"Zhou et al. 2021, Fig 11: deposition rate xi (Eq 20, the fraction of the sprayed mass that "
                f"landed on the plant) and the coefficient of variation c_v of the deposit over the plant "
                f"(Eq 21-22) against the droplets per spray step, one line per spray height; dot: "
                f"mean, bars: +- 1 standard deviation over {_repeats(rows)} repeats (docs/metrics.md).")
    return fig


def height_figure(rows: list[dict]) -> Figure:
    """xi (left axis) and c_v (right axis) against spray height at the largest droplet count of the sweep."""
    n_max = max(r["droplets"] for r in rows)
    rs = sorted((r for r in rows if r["droplets"] == n_max), key=lambda r: r["height_m"])
    h = [r["height_m"] for r in rs]
    fig = Figure(figsize=(6.2, 4))
    ax = fig.subplots()
    ax_cv = ax.twinx()
    xi_std = np.nan_to_num([_nan(r["deposition_rate_std"]) for r in rs])
    a = ax.errorbar(h, [_nan(r["deposition_rate"]) for r in rs], yerr=xi_std,
                    marker="o", capsize=2, color="tab:blue", label="deposition rate xi (left axis)")  # fmt: skip
    b = ax_cv.errorbar(h, [_nan(r["cv"]) for r in rs], yerr=np.nan_to_num([_nan(r["cv_std"]) for r in rs]),
                       marker="s", capsize=2, color="tab:orange", label="c_v (right axis)")  # fmt: skip
    ax.set(xlabel="spray height (m)", title=f"{n_max} droplets per spray step")
    ax.set_ylabel(XI_LABEL, color="tab:blue")
    ax_cv.set_ylabel(CV_LABEL, color="tab:orange")
    ax.tick_params(axis="y", colors="tab:blue")
    ax_cv.tick_params(axis="y", colors="tab:orange")
    ax.grid(alpha=0.3)
    ax.legend(handles=[a, b], loc="upper right", fontsize=8)
    finish(fig, "Deposition rate xi (Eq 20: fraction of the sprayed mass on the plant, left axis) and c_v "
                f"(Eq 21-22, right axis) against the spray height at {n_max} droplets per step; bars: +- 1 "
                f"standard deviation over {_repeats(rs)} repeats.")
    return fig


def _scatter_deposits(ax, cloud: np.ndarray, lnd: Landing, a: int, b: int) -> None:
    ax.scatter(cloud[:, a], cloud[:, b], s=0.3, c="0.75", rasterized=True, label="plant point cloud")
    on = lnd.fate == PLANT
    ax.scatter(lnd.position_m[~on, a], lnd.position_m[~on, b], s=2, c="tab:blue", label="droplet on the ground")
    ax.scatter(lnd.position_m[on, a], lnd.position_m[on, b], s=3, c="tab:red", label="droplet on the plant")


def _key() -> tuple[list, list[str]]:
    """The figure-wide key of the deposit scatters (marks as :func:`_scatter_deposits` draws them)."""
    handles = [Line2D([], [], linestyle="none", marker="o", markersize=3, color="0.75"),
               Line2D([], [], linestyle="none", marker="o", markersize=3, color="tab:blue"),
               Line2D([], [], linestyle="none", marker="o", markersize=3, color="tab:red")]
    return handles, ["plant point cloud", "droplet on the ground", "droplet on the plant"]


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
    finish(fig, f"Zhou et al. 2021, Fig 12: where the droplets of one pass landed, seen from above, for each "
                f"spray height h ({droplets} droplets per spray step); x across the row, y along travel.",
           legend=_key())
    return fig


def front_oblique_figure(cloud: np.ndarray, lnd: Landing, height_m: float, droplets: int) -> Figure:
    """Fig 13: (a) front view (x-z) and (b) oblique 3-D view of the deposit."""
    fig = Figure(figsize=(10, 4.5))
    ax = fig.add_subplot(1, 2, 1)
    _scatter_deposits(ax, cloud, lnd, 0, 2)
    ax.set(title=f"(a) front view, h = {height_m:.2f} m, {droplets}/step", xlabel="x (m)", ylabel="z (m)")
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    ax3.scatter(cloud[:, 0], cloud[:, 1], cloud[:, 2], s=0.3, c="0.7", rasterized=True)
    on = lnd.fate == PLANT
    p = lnd.position_m
    ax3.scatter(p[on, 0], p[on, 1], p[on, 2], s=3, c="tab:red")
    ax3.scatter(p[~on, 0], p[~on, 1], p[~on, 2], s=1, c="tab:blue")
    ax3.view_init(elev=30, azim=-60)
    for axis in (ax3.xaxis, ax3.yaxis, ax3.zaxis):
        axis.set_major_locator(MaxNLocator(4))
    ax3.set_title("(b) oblique view")
    ax3.set_xlabel("x (m)", labelpad=8)
    ax3.set_ylabel("y (m)", labelpad=14)
    ax3.set_zlabel("z (m)", labelpad=8)
    finish(fig, f"Zhou et al. 2021, Fig 13: the deposit of one pass at h = {height_m:.2f} m with {droplets} "
                "droplets per spray step, (a) seen from the front (x across the row, z up), (b) from an "
                "oblique angle.", legend=_key())
    return fig


def deposit_maps_figure(
    cloud: np.ndarray, lnd: Landing, height_m: float, droplets: int, cell_m: float = 0.005
) -> Figure:
    """Top-view deposit maps (mass per ``cell_m`` cell, mg): (a) on the ground, (b) on the plant."""
    from ..spray.metrics import deposit_map_kg

    lo, hi = cloud.min(axis=0), cloud.max(axis=0)
    half = 0.75 * float(max(hi[0] - lo[0], hi[1] - lo[1]))
    cx, cy = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])
    xe = cx + np.arange(-half, half + cell_m / 2, cell_m)
    ye = cy + np.arange(-half, half + cell_m / 2, cell_m)
    on = lnd.fate == PLANT
    fig = Figure(figsize=(10, 4.4))
    axes = fig.subplots(1, 2)
    for ax, mask, title in ((axes[0], ~on, "(a) on the ground"), (axes[1], on, "(b) on the plant (top view)")):
        grid = deposit_map_kg(lnd.position_m[mask, :2], lnd.mass_kg[mask], xe, ye) * 1e6
        im = ax.pcolormesh(xe, ye, np.ma.masked_equal(grid, 0.0), cmap="viridis", shading="flat")
        ax.set(title=title, xlabel="x (m)", ylabel="y (m)", aspect="equal")
        fig.colorbar(im, ax=ax, label=f"deposit per {cell_m * 1000:.0f} mm cell (mg)")
    axes[1].scatter(cloud[:, 0], cloud[:, 1], s=0.1, c="0.6", alpha=0.3, rasterized=True)
    handles = [Line2D([], [], linestyle="none", marker="o", markersize=3, color="0.6", alpha=0.5)]
    finish(fig, f"Deposit maps of one pass at h = {height_m:.2f} m with {droplets} droplets per spray step: "
                f"sprayed mass per {cell_m * 1000:.0f} mm x {cell_m * 1000:.0f} mm cell seen from above, "
                "(a) on the ground, (b) on the plant; white: no deposit.",
           legend=(handles, ["plant point cloud (b)"]))
    return fig


def _csv_cell(v) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return ""
    return repr(float(v)) if isinstance(v, float) else str(v)


def write_outputs(rows: list[dict], out_dir: str | Path, spec: SweepSpec = SweepSpec(),
                  plant: np.ndarray | CloudIndex | None = None, view_droplets: int = 80) -> dict[str, Path]:
    """CSV of the rows and Fig 11-13-style figures in ``out_dir``; returns name -> path.

    Fig 11: xi and c_v against droplet count per height (``fig11_sweep.png``) and against
    height (``fig11_height.png``). Fig 12: top views of one pass per height (up to four) with
    ``view_droplets`` droplets per step (``fig12_top_views.png``). Fig 13: front and oblique
    views at 0.2 m, or the swept height nearest to it (``fig13_views.png``), and that pass's
    deposit maps on the ground and on the plant (``deposit_maps.png``). The passes for the
    views are re-simulated with ``spec``'s pass, source, flight and seed (same seeding as the
    sweep's first repeat).
    """
    if not rows:
        raise FieldevalError("no sweep rows to write")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    cells = rounded_rows([{k: row.get(k) for k in ROW_FIELDS} for row in rows])   # what the repeats support
    lines = [",".join(ROW_FIELDS)] + [",".join(_csv_cell(row[k]) for k in ROW_FIELDS) for row in cells]
    paths["csv"] = atomic_write_text(out / "spray_sweep.csv", "\n".join(lines) + "\n")
    paths["fig11_sweep"] = save(sweep_figure(rows), out / "fig11_sweep.png")
    paths["fig11_height"] = save(height_figure(rows), out / "fig11_height.png")
    index = index_for(plant, spec.spacing_m)
    heights = sorted({float(r["height_m"]) for r in rows})
    views = [(h, simulate_pass(index, h, view_droplets, pass_rng(spec.seed, h, view_droplets, 0), spec))
             for h in heights[:4]]
    paths["fig12_top_views"] = save(
        top_views_figure(index.points_m, views, view_droplets), out / "fig12_top_views.png"
    )
    h13 = min(heights, key=lambda h: (abs(h - 0.2), h))
    lnd = simulate_pass(index, h13, view_droplets, pass_rng(spec.seed, h13, view_droplets, 0), spec)
    paths["fig13_views"] = save(
        front_oblique_figure(index.points_m, lnd, h13, view_droplets), out / "fig13_views.png"
    )
    paths["deposit_maps"] = save(
        deposit_maps_figure(index.points_m, lnd, h13, view_droplets), out / "deposit_maps.png"
    )
    return paths
