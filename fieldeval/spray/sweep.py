"""The paper's spray-height experiment (Zhou et al. 2021, "Simulation experiments", Fig 11-13).

A nozzle at height h passes over the plant at ``speed_m_s`` for ``duration_s``; every
``step_s`` it releases n droplets (p = duration / step spray steps). Each (h, n) setting is
repeated R times with independent draws; xi (Eq 20) and c_v (Eq 21-22) are averaged over the
repeats. The paper: h = 0.1 .. 0.5 m, n = 5 .. 100, R = 10, 1 m/s, 0.15 s, 0.01 s steps.

That full sweep is the default of :class:`SweepSpec` (``PAPER_*``) and takes a few seconds on
one core, e.g. ``fieldeval spray simulate --out reports/spray`` or, from Python,
``run(SweepSpec())``; ``write_outputs`` writes its CSV and figures.

Seeding: repeat r of setting (h, n) draws from ``default_rng([seed, round(h / 1 um), n, r])``,
so a row does not depend on which other heights or counts were run with it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import FieldevalError
from .canopy import PAPER_SPACING_M, default_cabbage
from .droplets import SourceParams, emit
from .flight import FlightParams, Landing, fly
from .hits import CloudIndex, build_index
from .metrics import DEFAULT_POINTS_PER_AREA, deposition_cv, deposition_rate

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


@dataclass(frozen=True)
class SweepSpec:
    """The settings of one spray-height sweep (module doc): the (h, n) grid and its repeats, the
    nozzle's pass (speed, spray time, spray step), the seed, the droplet source and flight
    models, the plant cloud's point spacing d_s (None: the cloud's own, or 2 mm for the
    procedural cabbage) and the cloud points per c_v target area (n_cv, Eq 22)."""

    heights_m: Sequence[float] = PAPER_HEIGHTS_M
    droplet_counts: Sequence[int] = PAPER_DROPLET_COUNTS
    repeats: int = PAPER_REPEATS
    speed_m_s: float = 1.0
    duration_s: float = 0.15
    step_s: float = 0.01
    seed: int = 0
    source: SourceParams = field(default_factory=SourceParams)
    flight: FlightParams = field(default_factory=FlightParams)
    spacing_m: float | None = None
    points_per_area: int = DEFAULT_POINTS_PER_AREA

    def validate(self) -> None:
        """FieldevalError naming the first setting that cannot be swept."""
        if len(self.heights_m) == 0 or len(self.droplet_counts) == 0:
            raise FieldevalError("spray sweep needs at least one height and one droplet count")
        for h in self.heights_m:
            if not (np.isfinite(h) and h > 0):
                raise FieldevalError(f"spray height must be > 0 m above the ground, got {h}")
        for n in self.droplet_counts:
            if int(n) != n or n < 1:
                raise FieldevalError(f"droplets per spray step must be a positive integer, got {n}")
        if int(self.repeats) != self.repeats or self.repeats < 1:
            raise FieldevalError(f"repeats must be a positive integer, got {self.repeats}")
        if not (np.isfinite(self.speed_m_s) and self.speed_m_s >= 0):
            raise FieldevalError(f"nozzle speed must be >= 0 m/s, got {self.speed_m_s}")
        if int(self.seed) != self.seed or self.seed < 0:
            raise FieldevalError(f"seed must be a non-negative integer, got {self.seed}")
        self.source.validate()
        self.flight.validate()

    @property
    def steps(self) -> int:
        """Spray steps p per pass."""
        return spray_steps(self.duration_s, self.step_s)

    def nozzles_m(self, height_m: float, center_xy_m: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """Nozzle position at each spray step of a pass at ``height_m`` (:func:`nozzle_positions_m`)."""
        return nozzle_positions_m(height_m, self.speed_m_s, self.duration_s, self.step_s, center_xy_m)

    def parameters(self, plant: str = "procedural cabbage") -> dict:
        """The ``parameters`` record written next to the rows (JSON-ready)."""
        src = {k: v for k, v in asdict(self.source).items() if k not in ("stain_directions", "stain_diameters_m")}
        if self.source.stain_directions is not None:
            src["stain_count"] = int(len(self.source.stain_directions))
        return {
            "heights_m": [float(h) for h in self.heights_m],
            "droplet_counts": [int(n) for n in self.droplet_counts],
            "repeats": int(self.repeats),
            "speed_m_s": float(self.speed_m_s),
            "duration_s": float(self.duration_s),
            "step_s": float(self.step_s),
            "steps": self.steps,
            "seed": int(self.seed),
            "plant": plant,
            "spacing_m": self.spacing_m,
            "points_per_area": int(self.points_per_area),
            "source": src,
            "flight": asdict(self.flight),
        }


def index_for(plant: np.ndarray | CloudIndex | None, spacing_m: float | None) -> CloudIndex:
    if isinstance(plant, CloudIndex):
        return plant
    if plant is None:
        return build_index(
            default_cabbage(spacing_m=spacing_m or PAPER_SPACING_M), spacing_m=spacing_m or PAPER_SPACING_M
        )
    return build_index(np.asarray(plant, dtype=float), spacing_m=spacing_m)


def pass_rng(seed: int, height_m: float, droplets: int, repeat: int) -> np.random.Generator:
    """The generator of repeat ``repeat`` of setting (h, n) (module doc, "Seeding")."""
    return np.random.default_rng([int(seed), int(round(height_m * 1e6)), int(droplets), repeat])


def simulate_pass(
    index: CloudIndex | None,
    height_m: float,
    droplets_per_step: int,
    rng: np.random.Generator,
    spec: SweepSpec = SweepSpec(),
    center_xy_m: tuple[float, float] = (0.0, 0.0),
) -> Landing:
    """One nozzle pass of ``spec`` over the plant (``index``; None = bare ground): where every droplet ended."""
    nozzles = spec.nozzles_m(height_m, center_xy_m)
    pos, vel, diam = release(nozzles, droplets_per_step, rng, spec.source, spec.speed_m_s)
    return fly(pos, vel, diam, index, spec.flight)


def run(spec: SweepSpec, plant: np.ndarray | CloudIndex | None = None) -> list[dict]:
    """xi and c_v for every (height, droplets per step) of ``spec``, mean and sample std over
    its repeats.

    ``plant``: a prepared cloud (N, 3) (see ``canopy.prepare_cloud``; its hit radius follows
    from ``spec.spacing_m``, else from its median point spacing), a ``CloudIndex``, or None for
    the procedural cabbage at 2 mm. The nozzle passes over the origin (x = 0, y from
    -speed * duration / 2 to +speed * duration / 2): centre the plant there
    (``canopy.place_on_ground``). Rows are sorted by height, then droplet count.
    """
    spec.validate()
    index = index_for(plant, spec.spacing_m)
    p = spec.steps
    heights = sorted({float(h) for h in spec.heights_m})
    counts = sorted({int(n) for n in spec.droplet_counts})
    keys = [(h, n, r) for h in heights for n in counts for r in range(int(spec.repeats))]
    landing, bounds = _fly_all(spec, index, keys)
    n_pts = len(index.points_m)
    results: dict[tuple[float, int], list[tuple[float, float]]] = {}
    for g, (h, n, _r) in enumerate(keys):
        sl = slice(bounds[g], bounds[g + 1])
        m, pt = landing.mass_kg[sl], landing.point_index[sl]
        xi = deposition_rate(m, pt >= 0)
        cv = deposition_cv(pt, m, n_pts, spec.points_per_area)
        results.setdefault((h, n), []).append((xi, cv))
    return [_row(h, n, p, vals) for (h, n), vals in results.items()]


def _fly_all(spec: SweepSpec, index: CloudIndex, keys: list[tuple[float, int, int]]) -> tuple[Landing, np.ndarray]:
    """All passes are independent: release them all, fly them together; the landing and the
    bounds of pass g's droplets in it (``bounds[g]:bounds[g + 1]``)."""
    pos, vel, diam, group = [], [], [], []
    for g, (h, n, r) in enumerate(keys):
        a, b, c = release(spec.nozzles_m(h), n, pass_rng(spec.seed, h, n, r), spec.source, spec.speed_m_s)
        pos.append(a), vel.append(b), diam.append(c), group.append(np.full(len(c), g))
    landing = fly(np.concatenate(pos), np.concatenate(vel), np.concatenate(diam), index, spec.flight)
    return landing, np.searchsorted(np.concatenate(group), np.arange(len(keys) + 1))


def _row(h: float, n: int, steps: int, vals: list[tuple[float, float]]) -> dict:
    """One output row (``ROW_FIELDS``) from the (xi, c_v) of the repeats of setting (h, n)."""
    xi = np.array([v[0] for v in vals])
    cv = np.array([v[1] for v in vals])
    cv_ok = cv[np.isfinite(cv)]
    return {
        "height_m": h,
        "droplets": n,
        "steps": steps,
        "repeats": len(vals),
        "deposition_rate": float(xi.mean()),
        "deposition_rate_std": float(xi.std(ddof=1)) if len(xi) > 1 else float("nan"),
        "cv": float(cv_ok.mean()) if cv_ok.size else float("nan"),
        "cv_std": float(cv_ok.std(ddof=1)) if cv_ok.size > 1 else float("nan"),
        "cv_repeats": int(cv_ok.size),
    }
