"""Droplet motion under gravity, air drag and wind (Zhou et al. 2021, Eq 11-14).

Eq 11-12: ``m dv/dt = F_g + F_f + F_w`` with Stokes drag ``F_f + F_w = 3 pi mu D (v_w - v)``
(the paper's friction ``3 pi mu D v_p`` against the motion plus the wind force
``3 pi mu D v_w``), ``mu = 1.822e-5 Pa s`` (air at 15 degC) and gravity ``m g`` along -z.
Buoyancy is neglected as in the paper (rho_air / rho_water = 0.12 %).

Dividing by ``m`` gives ``dv/dt = (v_w - v) / tau + g`` with the momentum relaxation time
``tau = m / (3 pi mu D f) = rho D^2 / (18 mu f)``; ``f = 1`` for Stokes drag.

Drag laws (``drag=``):

- ``"stokes"`` (default): the paper's Eq 11-12. It is the default because it is the model
  the paper's Fig 11 was computed with, and the exponential update below is then *exact*
  over any step. For 200-400 um droplets the particle Reynolds number is far above 1, so
  Stokes drag underestimates the real drag (Stokes terminal speed of a 300 um water droplet
  2.7 m/s; measured 1.17 m/s, Gunn & Kinzer 1949).
- ``"schiller_naumann"``: the Reynolds-number correction ``f = 1 + 0.15 Re^0.687``
  (Re <= 1000; above it ``C_D = 0.44``, i.e. ``f = 0.44 Re / 24``), ``Re = rho_air |v - v_w| D / mu``.
  ``tau`` is frozen over each step (the paper's "simple local approximation") at its value for
  the velocity half a step ahead (predicted with the start value), which makes the update
  second order in the step. Use it for physically realistic flight.
- ``"none"``: no air at all (``tau = inf``): the path is a parabola.

Eq 13-14 as extracted disagree with the physics in two places; this module follows the physics:

- Eq 13 lost the minus sign: the decay factor is ``exp(-dt/tau)``, not ``exp(+dt/tau)``.
  With constant forcing ``F = 3 pi mu D v_w + m g`` over a step, Eq 13 is the exact solution
  ``v1 = v0 e + (F tau / m)(1 - e)``, ``e = exp(-dt/tau)``, ``F tau / m = v_w + g tau``.
- Eq 14 as printed advances the position by ``(v0 + v1) tau / 2``; a trapezoid rule needs
  ``dt / 2`` (the printed form is not even dimensionally a distance per step for tau != dt).
  The default ``position_rule="exact"`` integrates the exact velocity of Eq 13 in closed
  form; ``"trapezoid"`` is Eq 14 with ``dt / 2`` (second-order; exact for no drag).

Both are written with the phi-functions ``phi1(x) = (1 - e^-x)/x`` and
``phi2(x) = (x - 1 + e^-x)/x^2`` (``x = dt/tau``) so that the no-drag limit ``x -> 0`` is
exact and free of cancellation:
``v1 = w + (v0 - w) e^-x + g dt phi1``, ``p1 = p0 + w dt + (v0 - w) dt phi1 + g dt^2 phi2``.
"""

from __future__ import annotations

import numpy as np

from ..errors import FieldevalError

#: Dynamic viscosity of air at 15 degC (the paper's mu), Pa s.
MU_AIR_PA_S = 1.822e-5
#: Density of air at 15 degC and 101.325 kPa (ISA), kg/m^3; used only for Reynolds numbers.
RHO_AIR_KG_M3 = 1.225
#: Density of the spray liquid (water), kg/m^3.
RHO_WATER_KG_M3 = 1000.0
#: Standard gravity, m/s^2; gravity acts along -z.
G_M_S2 = 9.80665

DRAG_LAWS = ("stokes", "schiller_naumann", "none")
POSITION_RULES = ("exact", "trapezoid")


def droplet_mass_kg(diameter_m: np.ndarray, rho_kg_m3: float = RHO_WATER_KG_M3) -> np.ndarray:
    """m = (4/3) pi (D/2)^3 rho (Zhou, text under Eq 12)."""
    d = np.asarray(diameter_m, dtype=float)
    return (np.pi / 6.0) * d**3 * rho_kg_m3


def stokes_relaxation_time_s(
    diameter_m: np.ndarray, rho_kg_m3: float = RHO_WATER_KG_M3, mu_pa_s: float = MU_AIR_PA_S
) -> np.ndarray:
    """tau = m / (3 pi mu D) = rho D^2 / (18 mu): momentum relaxation time of Eq 13."""
    d = np.asarray(diameter_m, dtype=float)
    return rho_kg_m3 * d**2 / (18.0 * mu_pa_s)


def stokes_terminal_speed_m_s(
    diameter_m: np.ndarray,
    rho_kg_m3: float = RHO_WATER_KG_M3,
    mu_pa_s: float = MU_AIR_PA_S,
    g_m_s2: float = G_M_S2,
) -> np.ndarray:
    """Analytic Stokes settling speed g tau = rho g D^2 / (18 mu) (fixed point of Eq 13)."""
    return g_m_s2 * stokes_relaxation_time_s(diameter_m, rho_kg_m3, mu_pa_s)


def reynolds_number(
    diameter_m: np.ndarray,
    relative_speed_m_s: np.ndarray,
    rho_air_kg_m3: float = RHO_AIR_KG_M3,
    mu_pa_s: float = MU_AIR_PA_S,
) -> np.ndarray:
    """Particle Reynolds number Re = rho_air |v - v_w| D / mu."""
    return rho_air_kg_m3 * np.asarray(relative_speed_m_s) * np.asarray(diameter_m) / mu_pa_s


def drag_factor(reynolds: np.ndarray, drag: str = "stokes") -> np.ndarray:
    """Ratio f of the drag force to Stokes drag at the same relative velocity.

    ``stokes``: 1. ``schiller_naumann``: 1 + 0.15 Re^0.687 up to Re = 1000, Newton regime
    (C_D = 0.44) above. ``none``: 0 (no air).
    """
    re = np.asarray(reynolds, dtype=float)
    if drag == "stokes":
        return np.ones_like(re)
    if drag == "schiller_naumann":
        return np.where(re <= 1000.0, 1.0 + 0.15 * re**0.687, 0.44 * re / 24.0)
    if drag == "none":
        return np.zeros_like(re)
    raise FieldevalError(f"unknown drag law {drag!r}; expected one of {', '.join(DRAG_LAWS)}")


def relaxation_time_s(
    diameter_m: np.ndarray,
    vel_m_s: np.ndarray,
    wind_m_s: np.ndarray,
    drag: str = "stokes",
    *,
    rho_kg_m3: float = RHO_WATER_KG_M3,
    rho_air_kg_m3: float = RHO_AIR_KG_M3,
    mu_pa_s: float = MU_AIR_PA_S,
) -> np.ndarray:
    """Local relaxation time tau / f(Re) for each droplet (inf without air)."""
    tau0 = stokes_relaxation_time_s(diameter_m, rho_kg_m3, mu_pa_s)
    if drag == "stokes":
        return tau0
    if drag == "none":
        return np.full(np.shape(tau0), np.inf)
    rel = np.linalg.norm(np.asarray(vel_m_s) - np.asarray(wind_m_s), axis=-1)
    f = drag_factor(reynolds_number(diameter_m, rel, rho_air_kg_m3, mu_pa_s), drag)
    with np.errstate(divide="ignore"):
        return np.where(f > 0.0, tau0 / np.where(f > 0.0, f, 1.0), np.inf)


def step_relaxation_time_s(
    diameter_m: np.ndarray,
    vel_m_s: np.ndarray,
    dt_s: np.ndarray | float,
    wind_m_s: np.ndarray,
    drag: str = "stokes",
    *,
    g_m_s2: float = G_M_S2,
    rho_kg_m3: float = RHO_WATER_KG_M3,
    rho_air_kg_m3: float = RHO_AIR_KG_M3,
    mu_pa_s: float = MU_AIR_PA_S,
) -> np.ndarray:
    """tau to freeze over a step of ``dt_s``: exact for Stokes; for a Reynolds-dependent law its
    value at the midpoint velocity predicted with the start value (second-order accurate)."""
    kw = dict(rho_kg_m3=rho_kg_m3, rho_air_kg_m3=rho_air_kg_m3, mu_pa_s=mu_pa_s)
    tau = relaxation_time_s(diameter_m, vel_m_s, wind_m_s, drag, **kw)
    if drag in ("stokes", "none"):
        return tau
    vel = np.asarray(vel_m_s, dtype=float)
    _, v_half = step(np.zeros_like(vel), vel, 0.5 * np.asarray(dt_s, dtype=float), tau, wind_m_s, g_m_s2)
    return relaxation_time_s(diameter_m, v_half, wind_m_s, drag, **kw)


def _phi(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """e^-x, phi1 = (1 - e^-x)/x and phi2 = (x - 1 + e^-x)/x^2 (limits 1 and 1/2 at x = 0).

    One ``expm1`` serves all three; below x = 1e-4 a Taylor series avoids cancellation.
    """
    x = np.asarray(x, dtype=float)
    em1 = np.expm1(-x)
    small = x < 1e-4
    with np.errstate(divide="ignore", invalid="ignore"):
        phi1 = -em1 / x
        phi2 = (x + em1) / (x * x)
    if np.any(small):
        xs = x[small]
        phi1[small] = 1.0 - xs / 2.0 + xs * xs / 6.0 - xs**3 / 24.0
        phi2[small] = 0.5 - xs / 6.0 + xs * xs / 24.0 - xs**3 / 120.0
    return em1 + 1.0, phi1, phi2


def step(
    pos_m: np.ndarray,
    vel_m_s: np.ndarray,
    dt_s: np.ndarray | float,
    tau_s: np.ndarray,
    wind_m_s: np.ndarray = (0.0, 0.0, 0.0),
    g_m_s2: float = G_M_S2,
    position_rule: str = "exact",
) -> tuple[np.ndarray, np.ndarray]:
    """Advance droplets by ``dt_s`` with constant ``tau_s`` (Eq 13, sign fixed; Eq 14, see module doc).

    ``pos_m``, ``vel_m_s``: (N, 3); ``dt_s``, ``tau_s``: scalars or (N,) (``tau = inf``: no drag).
    Returns the new positions and velocities.
    """
    pos = np.asarray(pos_m, dtype=float)
    vel = np.asarray(vel_m_s, dtype=float)
    dt = np.broadcast_to(np.asarray(dt_s, dtype=float), pos.shape[:-1])[..., None]
    tau = np.broadcast_to(np.asarray(tau_s, dtype=float), pos.shape[:-1])[..., None]
    wind = np.asarray(wind_m_s, dtype=float)
    gvec = np.array([0.0, 0.0, -g_m_s2])
    e, p1, p2 = _phi(dt / tau)  # x = 0 for tau = inf
    rel = vel - wind
    vel1 = wind + rel * e + gvec * (dt * p1)
    if position_rule == "exact":
        pos1 = pos + wind * dt + rel * (dt * p1) + gvec * (dt * dt * p2)
    elif position_rule == "trapezoid":
        pos1 = pos + (vel + vel1) * (0.5 * dt)
    else:
        raise FieldevalError(
            f"unknown position rule {position_rule!r}; expected one of {', '.join(POSITION_RULES)}"
        )
    return pos1, vel1


def integrate(
    pos_m: np.ndarray,
    vel_m_s: np.ndarray,
    diameter_m: np.ndarray,
    duration_s: float,
    dt_s: float,
    *,
    drag: str = "stokes",
    wind_m_s: np.ndarray = (0.0, 0.0, 0.0),
    position_rule: str = "exact",
    rho_kg_m3: float = RHO_WATER_KG_M3,
    mu_pa_s: float = MU_AIR_PA_S,
    g_m_s2: float = G_M_S2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Free flight (no ground, no plant) sampled every ``dt_s`` for ``duration_s``.

    Returns ``times_s`` (K+1,), positions (K+1, N, 3) and velocities (K+1, N, 3).
    """
    if dt_s <= 0 or duration_s < 0:
        raise FieldevalError(f"integrate needs dt_s > 0 and duration_s >= 0, got {dt_s}, {duration_s}")
    n_steps = int(np.ceil(duration_s / dt_s - 1e-9))
    pos = np.atleast_2d(np.asarray(pos_m, dtype=float))
    vel = np.atleast_2d(np.asarray(vel_m_s, dtype=float))
    d = np.broadcast_to(np.asarray(diameter_m, dtype=float), pos.shape[:1])
    wind = np.asarray(wind_m_s, dtype=float)
    ps, vs, ts = [pos], [vel], [0.0]
    for _ in range(n_steps):
        h = min(dt_s, duration_s - ts[-1])
        tau = step_relaxation_time_s(
            d, vel, h, wind, drag, g_m_s2=g_m_s2, rho_kg_m3=rho_kg_m3, mu_pa_s=mu_pa_s
        )
        pos, vel = step(pos, vel, h, tau, wind, g_m_s2, position_rule)
        ps.append(pos)
        vs.append(vel)
        ts.append(ts[-1] + h)
    return np.array(ts), np.stack(ps), np.stack(vs)
