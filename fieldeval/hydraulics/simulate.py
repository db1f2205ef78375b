"""Time-stepping simulation of the boom (``boom.py``), open loop or under a controller.

One tight loop over scalar floats (the feedback makes the steps sequential), compiled with numba
where it is installed, the same source run by Python otherwise, with bit-identical results
(``kernels.py``); everything that does not depend on the state is prepared with numpy beforehand: the valve openings and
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

from .. import helper_process
from ..errors import FieldevalError
from ..units import LPM_PER_M3_S, NS
from . import kernels
from .boom import PUMP_TABLE_STEP_PWM, BoomParams, pump_free_flow_lpm, pump_table, pwm_for_flow
from .control import CascadedController, ControllerConfig

#: Steps of the shortest loop that ``fieldeval run -j N`` hands to its helper process
#: (:mod:`fieldeval.helper_process`): 20 s of boom at 1 kHz, about 25 ms of Python; below that
#: the round trip (about 5 ms with its arrays) gains too little.
HELPER_MIN_STEPS = 20_000


class _Loop(NamedTuple):
    """Per-run constants of the step loop (plant, sensor, filter, control period)."""

    table: np.ndarray           # S(u) every PUMP_TABLE_STEP_PWM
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
    k_eff = a_open @ k                                 # orifice sum of the open nozzles, per step
    rng = np.random.default_rng(seed)
    sig = params.sensor_noise_pa if noise else 0.0
    noise_a = rng.normal(0.0, 1.0, n) * sig if sig > 0 else np.zeros(n)
    phase = float(rng.uniform(0.0, 2 * math.pi))
    if controller is not None:
        p, q, ctrl, nn, m_ctrl = _closed_loop_start(controller, params, n_open, n, k_eff, dt_s, initial)
        a_f = 1.0 - math.exp(-2 * math.pi * controller.filter_cutoff_hz * dt_s)
        pwm_a = np.zeros(0)
    else:
        p, q, pwm_a = _open_loop_start(pwm, params, n, k_eff, initial)
        ctrl, nn, m_ctrl, a_f = None, np.zeros(0, np.int64), 1, 0.0
    loop = _loop_constants(params, dt_s, a_f, m_ctrl, noise)
    p_arr, out_m, u_hold = _run(loop, k_eff, noise_a, p, q, phase, ctrl, nn, pwm_a)
    dt_ns = int(round(dt_s * NS))
    return {
        "t_ns": int(t0_ns) + np.arange(n, dtype=np.int64) * dt_ns,
        "pressure_pa": p_arr,
        "pressure_meas_pa": out_m,
        "pwm": np.repeat(u_hold, m_ctrl)[:n],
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


def _closed_loop_start(controller: ControllerConfig, params: BoomParams, n_open, n: int, k_eff: np.ndarray,
                       dt_s: float, initial: str):
    """(p, q, the controller reset for step 0, open counts, steps per control period) at step 0."""
    ctrl = CascadedController(controller)              # validates the config
    # steps per control period; more than n is one control step, like exactly n
    m_ctrl = min(max(1, n), max(1, int(round(1.0 / (controller.rate_hz * dt_s)))))
    nn = np.zeros(n, np.int64) if n_open is None else np.asarray(n_open, np.int64)
    if nn.shape != (n,):
        raise FieldevalError(f"simulate: n_open must have {n} entries, got {nn.shape}")
    p = q = 0.0
    if initial == "steady":
        p = float(controller.p_ref_pa)
        q = float(k_eff[0]) * math.sqrt(p) if n else 0.0
        ctrl.reset(p, pwm_for_flow(q, p, params), int(nn[0]) if n else 0)
    else:
        ctrl.reset(0.0, 0.0, int(nn[0]) if n else 0)
        ctrl.integral = 0.0
        ctrl.u = controller.pwm_min
    return p, q, ctrl, np.ascontiguousarray(nn), m_ctrl


def _open_loop_start(pwm, params: BoomParams, n: int, k_eff: np.ndarray, initial: str):
    """(p, q, PWM per step) at step 0 of an open-loop run (the PWM clipped to [0, pwm_max])."""
    pwm_arr = np.clip(np.asarray(pwm, float), 0.0, params.pwm_max)
    if pwm_arr.shape != (n,):
        raise FieldevalError(f"simulate: pwm must have {n} entries, got {pwm_arr.shape}")
    p = q = 0.0
    if initial == "steady" and n:
        k0 = float(k_eff[0])
        p = _open_loop_steady_pressure(float(pwm_arr[0]), k0, params)
        q = k0 * math.sqrt(p)
    return p, q, np.ascontiguousarray(pwm_arr)


def _loop_constants(params: BoomParams, dt_s: float, a_f: float, m_ctrl: int, noise: bool) -> _Loop:
    h = dt_s / (params.compliance_m3_per_pa * LPM_PER_M3_S)
    return _Loop(
        table=pump_table(params),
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


def _run(c: _Loop, k_eff: np.ndarray, noise: np.ndarray, p: float, q: float, phase: float,
         ctrl: CascadedController | None, nn: np.ndarray, pwm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The step loop (module doc; ``kernels.boom_loop``, compiled where numba is installed).
    Every ``m_ctrl`` steps the pump duty is taken from the controller ``ctrl`` (Eq 10/11) or,
    in open loop (``ctrl`` None), from ``pwm``. Returns the true and the measured pressure per
    step and the duty per control period."""
    n = len(k_eff)
    closed = ctrl is not None
    if closed:
        ff = np.asarray(ctrl.ff if ctrl.ff is not None else (), float)
        gains = (ctrl.kp, ctrl.kd, ctrl._inv_ts, ctrl._ki_ts, ctrl._bc, ctrl._lo, ctrl._hi, ctrl._pref,
                 ctrl._aw, ctrl._e_lim, float(ctrl.integral),
                 0.0 if ctrl.p_prev is None else float(ctrl.p_prev), ctrl.p_prev is not None)
    else:
        ff = np.zeros(0)
        gains = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, -1.0, 0.0, 0.0, False)
    n_hold = -(-n // c.m_ctrl)
    consts = (c.beta, c.a_p, c.a_s, c.a_f, c.h, c.w_r, c.p_crack, c.g_rel, c.u_max, c.ripple_pa, c.m_ctrl,
              1.0 / PUMP_TABLE_STEP_PWM)
    jit = kernels.jit_for(kernels.boom_loop, n)
    if jit is not None:
        out_p, out_m, u_hold = np.empty(n), np.empty(n), np.empty(n_hold)
        jit(np.asarray(c.table, float), *consts, k_eff, noise, p, q, phase, closed, pwm, nn, ff, *gains,
            out_p, out_m, u_hold)
        return out_p, out_m, u_hold
    args = (np.asarray(c.table, float), consts, k_eff, noise, p, q, phase, closed, pwm, nn, ff, gains, n_hold)
    if n >= HELPER_MIN_STEPS:   # in the helper process of -j N: it holds no GIL that the stages beside need
        lists = helper_process.call(kernels.boom_loop_python, *args)
    else:
        lists = kernels.boom_loop_python(*args)
    return tuple(np.asarray(v, float) for v in lists)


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
