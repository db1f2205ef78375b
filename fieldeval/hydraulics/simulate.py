"""Time-stepping simulation of the boom (``boom.py``), open loop or under a controller.

One tight Python loop over scalar floats (the feedback makes the steps sequential); everything
that does not depend on the state is prepared with numpy beforehand: the valve openings and
their orifice sum, the commanded open count for the feed-forward, the sensor noise. Per step:

    pump    q += a_p (max(0, S(u) - beta P) - q)        exact first-order hold, a_p = 1 - e^(-dt/tau_p)
    boom    C (P' - P)/dt = q - K(t) sqrt(P')            backward Euler in sqrt(P'): a quadratic
    sensor  y += a_s (P - y);  m = y + noise + ripple    ripple phase advances with the pump flow
    filter  f += a_f (m - f)                             the controller's low-pass, at the sensor rate
    control every round(1 / (rate dt)) steps: u = CascadedController.step(f, N_n) (Nasir Eq 10/11)

An open-loop run is the same loop with the given PWM as the "controller" output at every step.
``benchmarks/bench_hydraulics.py`` measures the speed (>= 1000x real time at dt = 1 ms).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..errors import FieldevalError
from ..units import LPM_PER_M3_S, NS
from .boom import PUMP_TABLE_STEP_PWM, BoomParams, pump_free_flow_lpm, pump_table, pwm_for_flow
from .control import CascadedController, ControllerConfig


class _Loop(NamedTuple):
    """Per-run constants of the step loop (plant, sensor, filter, control period)."""

    table: list[float]          # S(u) every PUMP_TABLE_STEP_PWM
    beta: float                 # pump droop, l/min per Pa
    a_p: float                  # pump lag per step
    a_s: float                  # sensor lag per step
    a_f: float                  # controller low-pass per step (0 in open loop: unused)
    h: float                    # Pa per (l/min) per step: dt / C
    w_r: float                  # ripple phase per (l/min) per step
    p_crack: float
    g_rel: float                # relief conductance per step
    u_max: float
    ripple_pa: float
    m_ctrl: int                 # steps per control period (1 in open loop)


def simulate(open_frac: np.ndarray, params: BoomParams, dt_s: float = 0.001, *,
             pwm: np.ndarray | None = None, controller: ControllerConfig | None = None,
             n_open: np.ndarray | None = None, initial: str = "rest", t0_ns: int = 0,
             seed: int = 0, noise: bool = True) -> dict:
    """Simulate ``len(open_frac)`` steps of ``dt_s``.

    open_frac: (n, N) valve openings in [0, 1] (``boom.valve_opening``).
    pwm: (n,) pump duty for an open-loop run; or controller (+ ``n_open``, the commanded open
    count per step, for the feed-forward) for a closed-loop run.
    initial: ``"rest"`` (no pressure, pump stopped) or ``"steady"`` (the controller's reference
    pressure, or for open loop the steady state at ``pwm[0]``, with the valves as at step 0).
    Returns arrays: t_ns, pressure_pa (true boom pressure), pressure_meas_pa (sensor), pwm,
    flow_lpm (n, N) per nozzle.
    """
    a_open = _checked_openings(open_frac, params, dt_s, pwm, controller, initial)
    n = a_open.shape[0]
    k = np.asarray(params.nozzle_k_lpm_per_sqrt_pa, float)
    k_eff = (a_open @ k).tolist()                     # orifice sum of the open nozzles, per step
    rng = np.random.default_rng(seed)
    sig = params.sensor_noise_pa if noise else 0.0
    noise_l = (rng.normal(0.0, 1.0, n) * sig).tolist() if sig > 0 else [0.0] * n
    phase = float(rng.uniform(0.0, 2 * math.pi))
    if controller is not None:
        p, q, step, nn_l, pwm_l, m_ctrl = _closed_loop_start(controller, params, n_open, n, k_eff, dt_s, initial)
        a_f = 1.0 - math.exp(-2 * math.pi * controller.filter_cutoff_hz * dt_s)
    else:
        p, q, pwm_l = _open_loop_start(pwm, params, n, k_eff, initial)
        step, nn_l, m_ctrl, a_f = None, None, 1, 0.0
    loop = _loop_constants(params, dt_s, a_f, m_ctrl, noise)
    out_p, out_m, u_hold = _run(loop, k_eff, noise_l, p, q, phase, step, nn_l, pwm_l)
    p_arr = np.asarray(out_p)
    dt_ns = int(round(dt_s * NS))
    return {
        "t_ns": int(t0_ns) + np.arange(n, dtype=np.int64) * dt_ns,
        "pressure_pa": p_arr,
        "pressure_meas_pa": np.asarray(out_m),
        "pwm": np.repeat(np.asarray(u_hold), m_ctrl)[:n],
        "flow_lpm": a_open * k[None, :] * np.sqrt(p_arr)[:, None],
    }


def _checked_openings(open_frac, params: BoomParams, dt_s: float, pwm, controller, initial: str) -> np.ndarray:
    """The valve openings as an (n, N) float array; FieldevalError for unusable arguments."""
    a_open = np.asarray(open_frac, float)
    if a_open.ndim != 2 or a_open.shape[1] != params.n_nozzles:
        raise FieldevalError(f"simulate: valve openings must be (steps, {params.n_nozzles}), got {a_open.shape}")
    if (pwm is None) == (controller is None):
        raise FieldevalError("simulate: give either a pwm sequence (open loop) or a controller (closed loop)")
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise FieldevalError(f"simulate: dt_s must be a positive number of seconds, got {dt_s}")
    if controller is not None and not (math.isfinite(controller.rate_hz) and controller.rate_hz > 0):
        raise FieldevalError(f"simulate: controller rate must be a positive number of Hz, got {controller.rate_hz}")
    if initial not in ("rest", "steady"):
        raise FieldevalError(f"simulate: initial must be 'rest' or 'steady', got {initial!r}")
    return a_open


def _closed_loop_start(controller: ControllerConfig, params: BoomParams, n_open, n: int, k_eff: list[float],
                       dt_s: float, initial: str):
    """(p, q, controller step, open counts, None, steps per control period) at step 0."""
    ctrl = CascadedController(controller)              # validates the config
    # steps per control period; more than n is one control step, like exactly n
    m_ctrl = min(max(1, n), max(1, int(round(1.0 / (controller.rate_hz * dt_s)))))
    nn = np.zeros(n, np.int64) if n_open is None else np.asarray(n_open, np.int64)
    if nn.shape != (n,):
        raise FieldevalError(f"simulate: n_open must have {n} entries, got {nn.shape}")
    nn_l = nn.tolist()
    p = q = 0.0
    if initial == "steady":
        p = float(controller.p_ref_pa)
        q = k_eff[0] * math.sqrt(p)
        ctrl.reset(p, pwm_for_flow(q, p, params), nn_l[0])
    else:
        ctrl.reset(0.0, 0.0, nn_l[0])
        ctrl.integral = 0.0
        ctrl.u = controller.pwm_min
    return p, q, ctrl.step, nn_l, None, m_ctrl


def _open_loop_start(pwm, params: BoomParams, n: int, k_eff: list[float], initial: str):
    """(p, q, PWM per step) at step 0 of an open-loop run (the PWM clipped to [0, pwm_max])."""
    pwm_arr = np.clip(np.asarray(pwm, float), 0.0, params.pwm_max)
    if pwm_arr.shape != (n,):
        raise FieldevalError(f"simulate: pwm must have {n} entries, got {pwm_arr.shape}")
    pwm_l = pwm_arr.tolist()
    p = q = 0.0
    if initial == "steady":
        p = _open_loop_steady_pressure(pwm_l[0], k_eff[0], params)
        q = k_eff[0] * math.sqrt(p)
    return p, q, pwm_l


def _loop_constants(params: BoomParams, dt_s: float, a_f: float, m_ctrl: int, noise: bool) -> _Loop:
    h = dt_s / (params.compliance_m3_per_pa * LPM_PER_M3_S)
    return _Loop(
        table=pump_table(params).tolist(),
        beta=params.pump_droop_lpm_per_pa,
        a_p=1.0 - math.exp(-dt_s / params.pump_tau_s) if params.pump_tau_s > 0 else 1.0,
        a_s=1.0 - math.exp(-dt_s / params.sensor_tau_s) if params.sensor_tau_s > 0 else 1.0,
        a_f=a_f,
        h=h,
        w_r=2 * math.pi * params.ripple_hz_per_lpm * dt_s,
        p_crack=params.relief_crack_pa,
        g_rel=h * params.relief_lpm_per_pa,
        u_max=params.pwm_max,
        ripple_pa=params.ripple_pa if noise else 0.0,
        m_ctrl=m_ctrl,
    )


def _run(c: _Loop, k_eff: list[float], noise_l: list[float], p: float, q: float, phase: float,
         step, nn_l: list[int] | None, pwm_l: list[float] | None) -> tuple[list[float], list[float], list[float]]:
    """The step loop (module doc). Every ``m_ctrl`` steps the pump duty is taken from the
    controller (``step(f, N_n)``) or, in open loop (``step`` None), from ``pwm_l``.
    Returns the true and the measured pressure per step and the duty per control period."""
    table, beta, a_p, a_s, a_f, h, w_r, p_crack, g_rel, u_max, ripple_a, m_ctrl = c
    inv_step = 1.0 / PUMP_TABLE_STEP_PWM
    last = len(table) - 1
    n = len(k_eff)
    out_p = [0.0] * n
    out_m = [0.0] * n
    u_hold: list[float] = []
    sqrt, sin = math.sqrt, math.sin
    y = f = p
    s_u = 0.0
    u_prev = math.nan
    cnt = 0
    for i, (kk, nz) in enumerate(zip(k_eff, noise_l)):
        if cnt == 0:
            cnt = m_ctrl
            u = pwm_l[i] if step is None else step(f, nn_l[i])
            u_hold.append(u)
            if u != u_prev:                            # free-delivery flow S(u) from the table
                x = (u if u < u_max else u_max) * inv_step
                if x < 0.0:
                    x = 0.0
                j = int(x)
                s_u = table[j] + (x - j) * (table[j + 1] - table[j]) if j < last else table[last]
                u_prev = u
        cnt -= 1
        # pump lag (exact for a held input), boom by backward Euler in sqrt(P):
        # p' = p + h (q - K sqrt(p')) -> sqrt(p') is the root of r^2 + h K r - (p + h q)
        qs = s_u - beta * p
        q += a_p * ((qs if qs > 0.0 else 0.0) - q)
        b = h * kk
        cc = p + h * q
        if cc > 0.0:
            r = 0.5 * (sqrt(b * b + 4.0 * cc) - b)
            p = r * r
        else:
            p = 0.0
        if p > p_crack:                                # relief valve above its crack pressure (implicit)
            p = (p + g_rel * p_crack) / (1.0 + g_rel)
        y += a_s * (p - y)                             # sensor lag, noise, pump pulsation
        phase += w_r * q
        meas = y + nz + ripple_a * sin(phase)
        f += a_f * (meas - f)                          # the controller's low-pass filter
        out_p[i] = p
        out_m[i] = meas
    return out_p, out_m, u_hold


def _open_loop_steady_pressure(u: float, k_open: float, params: BoomParams) -> float:
    """P where the static pump flow S(u) - beta P equals the nozzle flow k sqrt(P)."""
    s = float(pump_free_flow_lpm(u, params))
    beta = params.pump_droop_lpm_per_pa
    if s <= 0:
        return 0.0
    if k_open <= 0:
        return s / beta
    # beta r^2 + k r - s = 0, r = sqrt(P)
    r = (-k_open + math.sqrt(k_open * k_open + 4 * beta * s)) / (2 * beta)
    return r * r
