"""The paper's spray-height experiment (Zhou et al. 2021, "Simulation experiments", Fig 11-13).

A nozzle at height h passes over the plant at ``speed_m_s`` for ``duration_s``; every
``step_s`` it releases n droplets (p = duration / step spray steps). Each (h, n) setting is
repeated R times with independent draws; xi (Eq 20) and c_v (Eq 21-22) are averaged over the
repeats. The paper: h = 0.1 .. 0.5 m, n = 5 .. 100, R = 10, 1 m/s, 0.15 s, 0.01 s steps.

That full sweep is the default (``PAPER_*``) and takes a few seconds on one core, e.g.
``fieldeval spray simulate --out reports/spray`` or, from Python,
``run_sweep(PAPER_HEIGHTS_M, PAPER_DROPLET_COUNTS, PAPER_REPEATS)``.

Seeding: repeat r of setting (h, n) draws from ``default_rng([seed, round(h / 1 um), n, r])``,
so a row does not depend on which other heights or counts were run with it.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..errors import FieldevalError
from .droplets import SourceParams, emit
from .flight import FlightParams, Landing, fly
from .hits import CloudIndex, build_index
from .metrics import DEFAULT_POINTS_PER_AREA, deposition_cv, deposition_rate
from .plant import PAPER_SPACING_M, default_cabbage

PAPER_HEIGHTS_M = (0.1, 0.2, 0.3, 0.4, 0.5)
PAPER_DROPLET_COUNTS = (5, 10, 20, 30, 50, 80, 100)
PAPER_REPEATS = 10

ROW_FIELDS = (
    "height_m", "droplets", "steps", "repeats",
    "deposition_rate", "deposition_rate_std", "cv", "cv_std", "cv_repeats",
)  # fmt: skip


def spray_steps(duration_s: float, step_s: float) -> int:
    """Number of spray steps p (at least 1)."""
    if not (duration_s > 0 and step_s > 0):
        raise FieldevalError(f"spray duration and step must be > 0 s, got {duration_s}, {step_s}")
    return max(1, int(round(duration_s / step_s)))


def nozzle_positions_m(
    height_m: float,
    speed_m_s: float,
    duration_s: float,
    step_s: float,
    center_xy_m: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """Nozzle position (p, 3) at each spray step: along +y, centred on ``center_xy_m``.

    Step j releases at t_j = (j + 1/2) step, from y = y_c + speed (t_j - duration / 2).
    """
    p = spray_steps(duration_s, step_s)
    t = (np.arange(p) + 0.5) * step_s
    y = center_xy_m[1] + speed_m_s * (t - p * step_s / 2.0)
    return np.stack([np.full(p, center_xy_m[0]), y, np.full(p, height_m)], axis=1)


def release(
    nozzles_m: np.ndarray,
    droplets_per_step: int,
    rng: np.random.Generator,
    source: SourceParams,
    speed_m_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Droplets of all steps of one pass: positions, velocities, diameters (p * n rows)."""
    parts = [emit(nz, droplets_per_step, source, rng, (0.0, speed_m_s, 0.0)) for nz in nozzles_m]
    return tuple(np.concatenate(x) for x in zip(*parts))  # type: ignore[return-value]


def _check(heights_m, droplet_counts, repeats, speed_m_s, seed) -> None:
    if len(heights_m) == 0 or len(droplet_counts) == 0:
        raise FieldevalError("spray sweep needs at least one height and one droplet count")
    for h in heights_m:
        if not (np.isfinite(h) and h > 0):
            raise FieldevalError(f"spray height must be > 0 m above the ground, got {h}")
    for n in droplet_counts:
        if int(n) != n or n < 1:
            raise FieldevalError(f"droplets per spray step must be a positive integer, got {n}")
    if int(repeats) != repeats or repeats < 1:
        raise FieldevalError(f"repeats must be a positive integer, got {repeats}")
    if not (np.isfinite(speed_m_s) and speed_m_s >= 0):
        raise FieldevalError(f"nozzle speed must be >= 0 m/s, got {speed_m_s}")
    if int(seed) != seed or seed < 0:
        raise FieldevalError(f"seed must be a non-negative integer, got {seed}")


def _index_for(plant: np.ndarray | CloudIndex | None, spacing_m: float | None) -> CloudIndex:
    if isinstance(plant, CloudIndex):
        return plant
    if plant is None:
        return build_index(
            default_cabbage(spacing_m=spacing_m or PAPER_SPACING_M), spacing_m=spacing_m or PAPER_SPACING_M
        )
    return build_index(np.asarray(plant, dtype=float), spacing_m=spacing_m)


def simulate_pass(
    index: CloudIndex | None,
    height_m: float,
    droplets_per_step: int,
    rng: np.random.Generator,
    *,
    speed_m_s: float = 1.0,
    duration_s: float = 0.15,
    step_s: float = 0.01,
    center_xy_m: tuple[float, float] = (0.0, 0.0),
    source: SourceParams = SourceParams(),
    flight: FlightParams = FlightParams(),
) -> Landing:
    """One nozzle pass over the plant (``index``; None = bare ground): where every droplet ended."""
    nozzles = nozzle_positions_m(height_m, speed_m_s, duration_s, step_s, center_xy_m)
    pos, vel, diam = release(nozzles, droplets_per_step, rng, source, speed_m_s)
    return fly(pos, vel, diam, index, flight)


def run_sweep(
    heights_m,
    droplet_counts,
    repeats: int,
    speed_m_s: float = 1.0,
    duration_s: float = 0.15,
    step_s: float = 0.01,
    seed: int = 0,
    plant: np.ndarray | CloudIndex | None = None,
    *,
    source: SourceParams = SourceParams(),
    flight: FlightParams = FlightParams(),
    spacing_m: float | None = None,
    points_per_area: int = DEFAULT_POINTS_PER_AREA,
) -> list[dict]:
    """xi and c_v for every (height, droplets per step), mean and sample std over ``repeats``.

    ``plant``: a prepared cloud (N, 3) (see ``plant.prepare_cloud``; its hit radius follows from
    ``spacing_m``, else from its median point spacing), a ``CloudIndex``, or None for the
    procedural cabbage at 2 mm. The nozzle passes over the origin (x = 0, y from
    -speed * duration / 2 to +speed * duration / 2): centre the plant there
    (``plant.place_on_ground``). Rows are sorted by height, then droplet count.
    """
    _check(heights_m, droplet_counts, repeats, speed_m_s, seed)
    source.validate()
    flight.validate()
    index = _index_for(plant, spacing_m)
    p = spray_steps(duration_s, step_s)
    heights = sorted({float(h) for h in heights_m})
    counts = sorted({int(n) for n in droplet_counts})
    # all passes are independent: release them all, fly them together, split afterwards
    pos, vel, diam, group = [], [], [], []
    keys = [(h, n, r) for h in heights for n in counts for r in range(int(repeats))]
    for g, (h, n, r) in enumerate(keys):
        rng = np.random.default_rng([int(seed), int(round(h * 1e6)), n, r])
        nozzles = nozzle_positions_m(h, speed_m_s, duration_s, step_s)
        a, b, c = release(nozzles, n, rng, source, speed_m_s)
        pos.append(a), vel.append(b), diam.append(c), group.append(np.full(len(c), g))
    landing = fly(np.concatenate(pos), np.concatenate(vel), np.concatenate(diam), index, flight)
    group = np.concatenate(group)
    bounds = np.searchsorted(group, np.arange(len(keys) + 1))
    n_pts = len(index.points_m)
    results: dict[tuple[float, int], list[tuple[float, float]]] = {}
    for g, (h, n, _r) in enumerate(keys):
        sl = slice(bounds[g], bounds[g + 1])
        m, pt = landing.mass_kg[sl], landing.point_index[sl]
        xi = deposition_rate(m, pt >= 0)
        cv = deposition_cv(pt, m, n_pts, points_per_area)
        results.setdefault((h, n), []).append((xi, cv))
    rows = []
    for (h, n), vals in results.items():
        xi = np.array([v[0] for v in vals])
        cv = np.array([v[1] for v in vals])
        cv_ok = cv[np.isfinite(cv)]
        rows.append(
            {
                "height_m": h,
                "droplets": n,
                "steps": p,
                "repeats": len(vals),
                "deposition_rate": float(xi.mean()),
                "deposition_rate_std": float(xi.std(ddof=1)) if len(xi) > 1 else float("nan"),
                "cv": float(cv_ok.mean()) if cv_ok.size else float("nan"),
                "cv_std": float(cv_ok.std(ddof=1)) if cv_ok.size > 1 else float("nan"),
                "cv_repeats": int(cv_ok.size),
            }
        )
    return rows


def sweep_parameters(
    heights_m, droplet_counts, repeats, speed_m_s, duration_s, step_s, seed, *,
    source: SourceParams = SourceParams(), flight: FlightParams = FlightParams(),
    plant: str = "procedural cabbage", spacing_m: float | None = None,
    points_per_area: int = DEFAULT_POINTS_PER_AREA,
) -> dict:  # fmt: skip
    """The ``parameters`` record written next to the rows (JSON-ready)."""
    src = {k: v for k, v in asdict(source).items() if k not in ("stain_directions", "stain_diameters_m")}
    if source.stain_directions is not None:
        src["stain_count"] = int(len(source.stain_directions))
    return {
        "heights_m": [float(h) for h in heights_m],
        "droplet_counts": [int(n) for n in droplet_counts],
        "repeats": int(repeats),
        "speed_m_s": float(speed_m_s),
        "duration_s": float(duration_s),
        "step_s": float(step_s),
        "steps": spray_steps(duration_s, step_s),
        "seed": int(seed),
        "plant": plant,
        "spacing_m": spacing_m,
        "points_per_area": int(points_per_area),
        "source": src,
        "flight": asdict(flight),
    }


def _csv_cell(v) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return ""
    return repr(float(v)) if isinstance(v, float) else str(v)


def write_sweep_outputs(
    rows: list[dict],
    out_dir: str | Path,
    *,
    seed: int = 0,
    plant: np.ndarray | CloudIndex | None = None,
    spacing_m: float | None = None,
    speed_m_s: float = 1.0,
    duration_s: float = 0.15,
    step_s: float = 0.01,
    source: SourceParams = SourceParams(),
    flight: FlightParams = FlightParams(),
    view_droplets: int = 80,
) -> dict[str, Path]:
    """CSV of the rows and Fig 11-13-style figures in ``out_dir``; returns name -> path.

    Fig 11: xi and c_v against droplet count per height (``fig11_sweep.png``) and against
    height (``fig11_height.png``). Fig 12: top views of one pass per height (up to four) with
    ``view_droplets`` droplets per step (``fig12_top_views.png``). Fig 13: front and oblique
    views at 0.2 m, or the swept height nearest to it (``fig13_views.png``), and that pass's
    deposit maps on the ground and on the plant (``deposit_maps.png``). The passes for the
    views are re-simulated (same seeding as the sweep's first repeat).
    """
    from ..io import atomic_write_text
    from . import figures

    if not rows:
        raise FieldevalError("no sweep rows to write")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    lines = [",".join(ROW_FIELDS)] + [",".join(_csv_cell(row.get(k)) for k in ROW_FIELDS) for row in rows]
    paths["csv"] = atomic_write_text(out / "spray_sweep.csv", "\n".join(lines) + "\n")
    paths["fig11_sweep"] = figures.save(figures.sweep_figure(rows), out / "fig11_sweep.png")
    paths["fig11_height"] = figures.save(figures.height_figure(rows), out / "fig11_height.png")
    index = _index_for(plant, spacing_m)
    heights = sorted({float(r["height_m"]) for r in rows})
    views = []
    for h in heights[:4]:
        rng = np.random.default_rng([int(seed), int(round(h * 1e6)), int(view_droplets), 0])
        lnd = simulate_pass(index, h, view_droplets, rng, speed_m_s=speed_m_s, duration_s=duration_s,
                            step_s=step_s, source=source, flight=flight)  # fmt: skip
        views.append((h, lnd))
    paths["fig12_top_views"] = figures.save(
        figures.top_views_figure(index.points_m, views, view_droplets), out / "fig12_top_views.png"
    )
    h13 = min(heights, key=lambda h: (abs(h - 0.2), h))
    rng = np.random.default_rng([int(seed), int(round(h13 * 1e6)), int(view_droplets), 0])
    lnd = simulate_pass(index, h13, view_droplets, rng, speed_m_s=speed_m_s, duration_s=duration_s,
                        step_s=step_s, source=source, flight=flight)  # fmt: skip
    paths["fig13_views"] = figures.save(
        figures.front_oblique_figure(index.points_m, lnd, h13, view_droplets), out / "fig13_views.png"
    )
    paths["deposit_maps"] = figures.save(
        figures.deposit_maps_figure(index.points_m, lnd, h13, view_droplets), out / "deposit_maps.png"
    )
    return paths
