"""A droplet's lifecycle: fly until it touches the ground, the plant, or rests (Zhou et al. 2021).

"The lifecycle of a droplet would be over when any of the three situations occur: (1) the
droplet was in touch with the ground, (2) the droplet was in touch with the object, and (3)
the speed of the droplet was zero." A fourth, ``AIRBORNE``, marks droplets still flying after
``max_time_s`` (fine drift); like ground and rest they count as not on the plant (L = 0, Eq 20).

All droplets advance together, vectorised, with the exact exponential step of ``dynamics``.
The step is ``dt_max_s`` away from the plant; near the plant's bounding box it shrinks so that
a path segment is at most ``max_segment_m`` long (default: twice the hit radius), which keeps
the hit test (``hits``) local. Where a step crosses the ground the crossing is solved on the
exact trajectory (Newton), and the plant is tested only on the part of the segment above it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import FieldevalError
from .dynamics import (
    DRAG_LAWS,
    G_M_S2,
    MU_AIR_PA_S,
    POSITION_RULES,
    RHO_WATER_KG_M3,
    droplet_mass_kg,
    relaxation_time_s,
    step,
    step_relaxation_time_s,
)
from .hits import CRITERIA, CloudIndex, segment_hits

GROUND, PLANT, REST, AIRBORNE = 0, 1, 2, 3
FATE_NAMES = {GROUND: "ground", PLANT: "plant", REST: "rest", AIRBORNE: "airborne"}


@dataclass(frozen=True)
class FlightParams:
    """Air, liquid and integration settings (defaults: the paper's Stokes model, no wind)."""

    drag: str = "stokes"
    wind_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rho_kg_m3: float = RHO_WATER_KG_M3
    mu_pa_s: float = MU_AIR_PA_S
    g_m_s2: float = G_M_S2
    position_rule: str = "exact"
    dt_max_s: float = 1e-3
    max_segment_m: float | None = None
    criterion: str = "capsule"
    ground_z_m: float = 0.0
    max_time_s: float = 5.0
    rest_speed_m_s: float = 1e-6

    def validate(self) -> None:
        if self.drag not in DRAG_LAWS:
            raise FieldevalError(f"unknown drag law {self.drag!r}; expected one of {', '.join(DRAG_LAWS)}")
        if self.position_rule not in POSITION_RULES:
            raise FieldevalError(
                f"unknown position rule {self.position_rule!r}; expected one of {', '.join(POSITION_RULES)}"
            )
        if self.criterion not in CRITERIA:
            raise FieldevalError(
                f"unknown hit criterion {self.criterion!r}; expected one of {', '.join(CRITERIA)}"
            )
        if not (self.dt_max_s > 0 and self.max_time_s > 0):
            raise FieldevalError(
                f"dt_max_s and max_time_s must be > 0, got {self.dt_max_s}, {self.max_time_s}"
            )
        if self.max_segment_m is not None and not self.max_segment_m > 0:
            raise FieldevalError(f"max_segment_m must be > 0 m, got {self.max_segment_m}")
        if len(self.wind_m_s) != 3:
            raise FieldevalError(f"wind must be a 3-vector in m/s, got {self.wind_m_s}")


@dataclass(frozen=True)
class Landing:
    """Where each droplet ended: ``fate`` (GROUND/PLANT/REST/AIRBORNE), final ``position_m`` (the hit
    cloud point for PLANT), ``point_index`` into the cloud (-1 if not on the plant), ``time_s``
    of flight (exact for the ground; the end of the hitting step for the plant), ``mass_kg``."""

    fate: np.ndarray
    position_m: np.ndarray
    point_index: np.ndarray
    time_s: np.ndarray
    mass_kg: np.ndarray

    @property
    def on_plant(self) -> np.ndarray:
        return self.fate == PLANT


def _ground_crossing(p0, v0, dt, tau, z0, z1, params, wind) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time into the step, position and velocity where z reaches the ground (Newton on the exact path)."""
    zg = params.ground_z_m
    s = dt * np.clip((p0[:, 2] - zg) / np.where(z0 - z1 > 0, z0 - z1, 1.0), 0.0, 1.0)
    for _ in range(4):
        p, v = step(p0, v0, s, tau, wind, params.g_m_s2, params.position_rule)
        vz = v[:, 2]
        upd = np.where(vz < -1e-12, (p[:, 2] - zg) / np.where(vz < -1e-12, vz, -1.0), 0.0)
        s = np.clip(s - upd, 0.0, dt)
    p, v = step(p0, v0, s, tau, wind, params.g_m_s2, params.position_rule)
    p[:, 2] = zg
    return s, p, v


def _checked_droplets(pos_m, vel_m_s, diameter_m, ground_z_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions (N, 3), velocities (N, 3) and diameters (N,) as float copies, checked."""
    pos = np.array(pos_m, dtype=float).reshape(-1, 3)
    vel = np.array(vel_m_s, dtype=float).reshape(-1, 3)
    diam = np.broadcast_to(np.asarray(diameter_m, dtype=float), (len(pos),)).copy()
    n = len(pos)
    if vel.shape != pos.shape:
        raise FieldevalError(f"droplet positions {pos.shape} and velocities {vel.shape} differ in shape")
    if n and (np.any(diam <= 0) or not np.all(np.isfinite(pos)) or not np.all(np.isfinite(vel))):
        raise FieldevalError("droplets need finite positions and velocities and diameters > 0")
    if n and np.any(pos[:, 2] < ground_z_m):
        raise FieldevalError(f"droplets start below the ground (z < {ground_z_m} m)")
    return pos, vel, diam


def _step_dt(p0: np.ndarray, v0: np.ndarray, t0: np.ndarray, index: CloudIndex | None, params: FlightParams,
             wind_speed: float, seg_max: float | None) -> np.ndarray:
    """Step length (s) per airborne droplet: ``dt_max_s`` (never past ``max_time_s``), and
    near the plant's bounding box short enough that one step moves at most ``seg_max``."""
    dt = np.minimum(params.dt_max_s, params.max_time_s - t0)
    if index is not None:
        lo, hi = index.lo_m, index.hi_m
        speed = np.sqrt(np.einsum("ij,ij->i", v0, v0))
        margin = (
            index.hit_radius_m
            + (np.maximum(speed, wind_speed) + params.g_m_s2 * params.dt_max_s) * params.dt_max_s
        )
        near = np.ones(len(p0), dtype=bool)
        for c in range(3):
            near &= (p0[:, c] + margin >= lo[c]) & (p0[:, c] - margin <= hi[c])
        dt = np.where(near, np.minimum(dt, seg_max / np.maximum(speed, 1e-12)), dt)
    return dt


def fly(
    pos_m: np.ndarray,
    vel_m_s: np.ndarray,
    diameter_m: np.ndarray,
    index: CloudIndex | None = None,
    params: FlightParams = FlightParams(),
) -> Landing:
    """Fly droplets (N, 3) positions, (N, 3) velocities, (N,) diameters until each one's life ends."""
    params.validate()
    pos, vel, diam = _checked_droplets(pos_m, vel_m_s, diameter_m, params.ground_z_m)
    n = len(pos)
    wind = np.asarray(params.wind_m_s, dtype=float)
    fate = np.full(n, AIRBORNE, dtype=np.int8)
    final = pos.copy()
    point = np.full(n, -1, dtype=np.int64)
    t_end = np.zeros(n)
    seg_max = None
    if index is not None:
        seg_max = params.max_segment_m if params.max_segment_m is not None else 2.0 * index.hit_radius_m
    wind_speed = float(np.linalg.norm(wind))
    stokes_tau = relaxation_time_s(
        diam, vel, wind, "stokes", rho_kg_m3=params.rho_kg_m3, mu_pa_s=params.mu_pa_s
    )
    # state of the droplets still in the air, compacted as droplets finish
    ids = np.arange(n)
    p0, v0, d, t0, tau0 = pos, vel, diam, np.zeros(n), stokes_tau
    while ids.size:
        dt = _step_dt(p0, v0, t0, index, params, wind_speed, seg_max)
        if params.drag == "stokes":
            tau = tau0
        else:
            tau = step_relaxation_time_s(d, v0, dt, wind, params.drag, g_m_s2=params.g_m_s2,
                                         rho_kg_m3=params.rho_kg_m3, mu_pa_s=params.mu_pa_s)  # fmt: skip
        p1, v1 = step(p0, v0, dt, tau, wind, params.g_m_s2, params.position_rule)
        down = p1[:, 2] <= params.ground_z_m
        if down.any():
            s, pg, vg = _ground_crossing(
                p0[down], v0[down], dt[down], tau[down], p0[down, 2], p1[down, 2], params, wind
            )
            dt[down], p1[down], v1[down] = s, pg, vg
        t1 = t0 + dt
        hit = segment_hits(index, p0, p1, params.criterion) if index is not None else None
        on_plant = hit >= 0 if hit is not None else np.zeros(len(ids), dtype=bool)
        on_ground = down & ~on_plant
        airborne = ~(on_plant | on_ground)
        resting = airborne & (np.einsum("ij,ij->i", v1, v1) <= params.rest_speed_m_s**2)
        timeout = airborne & ~resting & (t1 >= params.max_time_s * (1.0 - 1e-12))
        done = on_plant | on_ground | resting | timeout
        if done.any():
            fin = ids[done]
            fate[ids[on_plant]] = PLANT
            fate[ids[on_ground]] = GROUND
            fate[ids[resting]] = REST
            final[fin] = p1[done]
            t_end[fin] = t1[done]
            if on_plant.any():
                point[ids[on_plant]] = hit[on_plant]
                final[ids[on_plant]] = index.points_m[hit[on_plant]]
            keep = ~done
            ids, p0, v0, d, t0, tau0 = ids[keep], p1[keep], v1[keep], d[keep], t1[keep], tau0[keep]
        else:
            p0, v0, t0 = p1, v1, t1
    return Landing(fate, final, point, t_end, droplet_mass_kg(diam, params.rho_kg_m3))
