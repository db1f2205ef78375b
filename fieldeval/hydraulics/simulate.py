"""Time-stepping simulation of the boom plant (``plant.py``), open loop or under a controller.

One tight Python loop over scalar floats (the feedback makes the steps sequential); everything
that does not depend on the state is prepared with numpy beforehand: the valve openings and
their orifice sum, the commanded open count for the feed-forward, the sensor noise. Per step:

    pump    q += a_p (max(0, S(u) - beta P) - q)        exact first-order hold, a_p = 1 - e^(-dt/tau_p)
    boom    C (P' - P)/dt = q - K(t) sqrt(P')            backward Euler in sqrt(P'): a quadratic
    sensor  y += a_s (P - y);  m = y + noise + ripple    ripple phase advances with the pump flow
    filter  f += a_f (m - f)                             the controller's low-pass, at the sensor rate
    control every round(1 / (rate dt)) steps: u = controller.step(f, N_n)

``benchmarks/bench_hydraulics.py`` measures the speed (>= 1000x real time at dt = 1 ms).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import FieldevalError
from .control import CascadedController, ControllerConfig
from .plant import LPM_PER_M3_S, NS, PUMP_TABLE_STEP_PWM, BoomParams, pump_table, pwm_for_flow


def simulate(open_frac: np.ndarray, params: BoomParams, dt_s: float = 0.001, *,
             pwm: np.ndarray | None = None, controller: ControllerConfig | None = None,
             n_open: np.ndarray | None = None, initial: str = "rest", t0_ns: int = 0,
             seed: int = 0, noise: bool = True, reference_controller: bool = False) -> dict:
    """Simulate ``len(open_frac)`` steps of ``dt_s``.

    open_frac: (n, N) valve openings in [0, 1] (``plant.valve_opening``).
    pwm: (n,) pump duty for an open-loop run; or controller (+ ``n_open``, the commanded open
    count per step, for the feed-forward) for a closed-loop run.
    initial: ``"rest"`` (no pressure, pump stopped) or ``"steady"`` (the controller's reference
    pressure, or for open loop the steady state at ``pwm[0]``, with the valves as at step 0).
    reference_controller: call ``CascadedController.step`` instead of the inlined copy of the
    same law (slower; the tests check both give the same result).
    Returns arrays: t_ns, pressure_pa (true boom pressure), pressure_meas_pa (sensor), pwm,
    flow_lpm (n, N) per nozzle.
    """
    a_open = np.asarray(open_frac, float)
    if a_open.ndim != 2 or a_open.shape[1] != params.n_nozzles:
        raise FieldevalError(f"simulate: valve openings must be (steps, {params.n_nozzles}), got {a_open.shape}")
    n = a_open.shape[0]
    if (pwm is None) == (controller is None):
        raise FieldevalError("simulate: give either a pwm sequence (open loop) or a controller (closed loop)")
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise FieldevalError(f"simulate: dt_s must be a positive number of seconds, got {dt_s}")
    if controller is not None and not (math.isfinite(controller.rate_hz) and controller.rate_hz > 0):
        raise FieldevalError(f"simulate: controller rate must be a positive number of Hz, got {controller.rate_hz}")
    k = np.asarray(params.nozzle_k_lpm_per_sqrt_pa, float)
    k_eff = (a_open @ k).tolist()                     # orifice sum of the open nozzles, per step
    rng = np.random.default_rng(seed)
    sig = params.sensor_noise_pa if noise else 0.0
    noise_l = (rng.normal(0.0, 1.0, n) * sig).tolist() if sig > 0 else [0.0] * n
    ripple_a = params.ripple_pa if noise else 0.0
    phase = float(rng.uniform(0.0, 2 * math.pi))
    table = pump_table(params).tolist()
    inv_step = 1.0 / PUMP_TABLE_STEP_PWM
    last = len(table) - 1
    beta = params.pump_droop_lpm_per_pa
    a_p = 1.0 - math.exp(-dt_s / params.pump_tau_s) if params.pump_tau_s > 0 else 1.0
    a_s = 1.0 - math.exp(-dt_s / params.sensor_tau_s) if params.sensor_tau_s > 0 else 1.0
    c_l = params.compliance_m3_per_pa * LPM_PER_M3_S
    h = dt_s / c_l                                     # Pa per (l/min) per step
    w_r = 2 * math.pi * params.ripple_hz_per_lpm * dt_s
    p_crack = params.relief_crack_pa
    g_rel = h * params.relief_lpm_per_pa
    u_max = params.pwm_max

    # initial state
    p = q = 0.0
    u = 0.0
    if initial not in ("rest", "steady"):
        raise FieldevalError(f"simulate: initial must be 'rest' or 'steady', got {initial!r}")
    mode = 0
    if controller is not None:
        ctrl = CascadedController(controller)          # validates the config
        # steps per control period; more than n is one control step, like exactly n
        m_ctrl = min(max(1, n), max(1, int(round(1.0 / (controller.rate_hz * dt_s)))))
        nn = np.zeros(n, np.int64) if n_open is None else np.asarray(n_open, np.int64)
        if nn.shape != (n,):
            raise FieldevalError(f"simulate: n_open must have {n} entries, got {nn.shape}")
        nn_l = nn.tolist()
        a_f = 1.0 - math.exp(-2 * math.pi * controller.filter_cutoff_hz * dt_s)
        if initial == "steady":
            p = float(controller.p_ref_pa)
            q = k_eff[0] * math.sqrt(p)
            u = pwm_for_flow(q, p, params)
            ctrl.reset(p, u, nn_l[0])
        else:
            ctrl.reset(0.0, 0.0, nn_l[0])
            ctrl.integral = 0.0
            ctrl.u = u = controller.pwm_min
        mode = 2 if reference_controller else 1
        if ctrl.ff is not None:                        # f(N_n) per step, as CascadedController.feedforward
            ff_tab = np.asarray(ctrl.ff, float)
            ff_l = ff_tab[np.clip(nn, 0, ff_tab.size - 1)].tolist()
        else:
            ff_l = [0.0] * n
        pref = float(controller.p_ref_pa)
        kp, kd, ki_ts = ctrl.kp, ctrl.kd, ctrl.ki * ctrl.ts_s
        inv_ts = 1.0 / ctrl.ts_s
        lo, hi = float(controller.pwm_min), float(controller.pwm_max)
        e_lim = -1.0 if controller.integral_error_limit_pa is None else float(controller.integral_error_limit_pa)
        aw = ("clamp", "freeze", "back_calculation", "none").index(controller.anti_windup)
        bc = ctrl.ts_s / controller.tracking_time_s
        integ = ctrl.integral
        step = ctrl.step
        pwm_l = None
    else:
        pwm_arr = np.clip(np.asarray(pwm, float), 0.0, u_max)
        if pwm_arr.shape != (n,):
            raise FieldevalError(f"simulate: pwm must have {n} entries, got {pwm_arr.shape}")
        pwm_l = pwm_arr.tolist()
        if initial == "steady":
            u = pwm_l[0]
            p = _open_loop_steady_pressure(u, k_eff[0], params)
            q = k_eff[0] * math.sqrt(p)
    y = f = f_prev = p
    out_p = [0.0] * n
    out_m = [0.0] * n
    u_hold: list[float] = []                        # PWM per control period (closed loop)
    sqrt, sin = math.sqrt, math.sin
    s_u = 0.0
    u_prev = -1.0
    if mode == 0:
        # open loop: the PWM changes at most once per step
        for i, (kk, nz, u) in enumerate(zip(k_eff, noise_l, pwm_l)):
            if u != u_prev:
                x = u * inv_step
                j = int(x)
                s_u = table[j] + (x - j) * (table[j + 1] - table[j]) if j < last else table[last]
                u_prev = u
            qs = s_u - beta * p
            q += a_p * ((qs if qs > 0.0 else 0.0) - q)
            b = h * kk
            c = p + h * q
            if c > 0.0:
                r = 0.5 * (sqrt(b * b + 4.0 * c) - b)
                p = r * r
            else:
                p = 0.0
            if p > p_crack:                            # relief valve above its crack pressure (implicit)
                p = (p + g_rel * p_crack) / (1.0 + g_rel)
            y += a_s * (p - y)
            phase += w_r * q
            out_p[i] = p
            out_m[i] = y + nz + ripple_a * sin(phase)
        pwm_out = np.asarray(pwm_l)
    else:
        cnt = 0
        for i, (kk, nz, ffv) in enumerate(zip(k_eff, noise_l, ff_l)):
            if cnt == 0:
                cnt = m_ctrl
                if mode == 1:                          # Eq 10/11, the law of CascadedController.step
                    e = pref - f
                    v = ffv + kp * e - kd * (f - f_prev) * inv_ts + integ
                    f_prev = f
                    u = hi if v > hi else (lo if v < lo else v)
                    di = ki_ts * (e if e_lim < 0.0 else (e_lim if e > e_lim else (-e_lim if e < -e_lim else e)))
                    if aw == 0:
                        if not ((v > hi and di > 0.0) or (v < lo and di < 0.0)):
                            integ += di
                    elif aw == 1:
                        if v == u:
                            integ += di
                    elif aw == 2:
                        integ += di + (u - v) * bc
                    else:
                        integ += di
                else:
                    u = step(f, nn_l[i])
                u_hold.append(u)
                x = (u if u < u_max else u_max) * inv_step   # free-delivery flow S(u) from the table
                if x < 0.0:
                    x = 0.0
                j = int(x)
                s_u = table[j] + (x - j) * (table[j + 1] - table[j]) if j < last else table[last]
            cnt -= 1
            # pump lag (exact for a held input), boom by backward Euler in sqrt(P):
            # p' = p + h (q - K sqrt(p')) -> sqrt(p') is the root of r^2 + h K r - (p + h q)
            qs = s_u - beta * p
            q += a_p * ((qs if qs > 0.0 else 0.0) - q)
            b = h * kk
            c = p + h * q
            if c > 0.0:
                r = 0.5 * (sqrt(b * b + 4.0 * c) - b)
                p = r * r
            else:
                p = 0.0
            if p > p_crack:                            # relief valve above its crack pressure (implicit)
                p = (p + g_rel * p_crack) / (1.0 + g_rel)
            y += a_s * (p - y)                         # sensor lag, noise, pump pulsation
            phase += w_r * q
            meas = y + nz + ripple_a * sin(phase)
            f += a_f * (meas - f)                      # the controller's low-pass filter
            out_p[i] = p
            out_m[i] = meas
        pwm_out = np.repeat(np.asarray(u_hold), m_ctrl)[:n]
    p_arr = np.asarray(out_p)
    dt_ns = int(round(dt_s * NS))
    return {
        "t_ns": int(t0_ns) + np.arange(n, dtype=np.int64) * dt_ns,
        "pressure_pa": p_arr,
        "pressure_meas_pa": np.asarray(out_m),
        "pwm": pwm_out,
        "flow_lpm": a_open * k[None, :] * np.sqrt(p_arr)[:, None],
    }


def _open_loop_steady_pressure(u: float, k_open: float, params: BoomParams) -> float:
    """P where the static pump flow S(u) - beta P equals the nozzle flow k sqrt(P)."""
    from .plant import pump_free_flow_lpm

    s = float(pump_free_flow_lpm(u, params))
    beta = params.pump_droop_lpm_per_pa
    if s <= 0:
        return 0.0
    if k_open <= 0:
        return s / beta
    # beta r^2 + k r - s = 0, r = sqrt(P)
    r = (-k_open + math.sqrt(k_open * k_open + 4 * beta * s)) / (2 * beta)
    return r * r
