"""Boom pressure controllers: Nasir et al. 2023 cascaded PID (Eq 8-10) and the
disturbance-attenuation feed-forward (Eq 11), with PWM saturation, anti-windup, a fixed
sample rate, and Ziegler-Nichols tuning.

Eq 8  outer loop   u_o = C_p (P_ref - P)              (set point of the pressure *rate*, Pa/s)
Eq 9  inner loop   u_i = C_v (u_o - dP/dt)
Eq 10 total        u   = C_v (C_p (P_ref - P) - dP/dt) + C_i int (P_ref - P) dt
Eq 11 with FF      u   = f(P_ref, N_n) + Eq 10

The extracted Eq 9 reads ``C_v (u_o - P)``; the inner loop's feedback is the rate of change of
the pressure (the paper's text and Eq 10), so ``dP/dt`` is used. Eq 10 is a PID on the error with
the derivative taken on the measurement: K_p = C_v C_p, K_d = C_v, K_i = C_i
(``cascade_gains_from_pid``), which is how Ziegler-Nichols PID gains map onto the cascade.

Units: pressure Pa, PWM counts (0..255), time s. ``C_p`` in 1/s, ``C_v`` in PWM per (Pa/s),
``C_i`` in PWM per (Pa s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from ..errors import FieldevalError

ANTI_WINDUP = ("clamp", "freeze", "back_calculation", "none")


@dataclass(frozen=True)
class CascadeGains:
    """Gains of Eq 10: outer C_p (1/s), inner C_v (PWM s/Pa), integral C_i (PWM/(Pa s))."""

    c_p_per_s: float
    c_v_pwm_s_per_pa: float
    c_i_pwm_per_pa_s: float


@dataclass(frozen=True)
class ControllerConfig:
    """A discrete cascaded controller (Eq 10) or, with ``feedforward_pwm``, Eq 11.

    ``feedforward_pwm[n]`` is f(P_ref, N_n = n): the PWM for n commanded-open valves (Table 4).
    The controller samples the low-pass-filtered pressure at ``rate_hz`` and holds its output.
    The filter (first order, ``filter_cutoff_hz``) runs at the sensor sample rate.
    ``integral_error_limit_pa``: the integrator integrates the error clipped to this magnitude
    (None: the plain error), a windup guard for large transients.
    """

    gains: CascadeGains
    p_ref_pa: float
    rate_hz: float = 100.0
    pwm_min: float = 0.0
    pwm_max: float = 255.0
    feedforward_pwm: tuple[float, ...] | None = None
    anti_windup: str = "clamp"
    tracking_time_s: float = 0.1
    filter_cutoff_hz: float = 20.0
    integral_error_limit_pa: float | None = None

    def with_(self, **changes) -> ControllerConfig:
        return replace(self, **changes)


class CascadedController:
    """Discrete-time Eq 10/11. ``step(p_filt_pa, n_open)`` once per sample period -> PWM.

    Derivative: backward difference of the filtered pressure over one sample period.
    Integral: forward Euler. Anti-windup: ``clamp`` (conditional integration: the integrator
    stops while the output is saturated and the error would drive it further), ``freeze``
    (no integration at all while saturated), ``back_calculation`` (the integrator is pulled
    back by (u_sat - u) / T_t), or ``none``. ``simulate`` calls :meth:`step` once per sample
    period; the products it needs every step (K_i T_s, 1 / T_s, T_s / T_t) are formed once.
    """

    __slots__ = ("cfg", "ts_s", "kp", "kd", "ki", "integral", "p_prev", "ff", "u", "e_lim",
                 "_inv_ts", "_ki_ts", "_bc", "_lo", "_hi", "_pref", "_aw", "_e_lim")

    def __init__(self, cfg: ControllerConfig):
        if cfg.anti_windup not in ANTI_WINDUP:
            raise FieldevalError(f"controller: anti_windup must be one of {ANTI_WINDUP}, got {cfg.anti_windup!r}")
        if not cfg.rate_hz > 0:
            raise FieldevalError(f"controller: rate_hz must be positive, got {cfg.rate_hz}")
        if not cfg.pwm_max > cfg.pwm_min:
            raise FieldevalError(f"controller: pwm_max ({cfg.pwm_max}) must exceed pwm_min ({cfg.pwm_min})")
        self.cfg = cfg
        self.ts_s = 1.0 / cfg.rate_hz
        g = cfg.gains
        self.kp = g.c_v_pwm_s_per_pa * g.c_p_per_s
        self.kd = g.c_v_pwm_s_per_pa
        self.ki = g.c_i_pwm_per_pa_s
        self.ff = tuple(float(v) for v in cfg.feedforward_pwm) if cfg.feedforward_pwm is not None else None
        self.e_lim = cfg.integral_error_limit_pa
        self.integral = 0.0
        self.p_prev: float | None = None
        self.u = cfg.pwm_min
        self._inv_ts = 1.0 / self.ts_s
        self._ki_ts = self.ki * self.ts_s
        self._bc = self.ts_s / cfg.tracking_time_s
        self._lo, self._hi = float(cfg.pwm_min), float(cfg.pwm_max)
        self._pref = float(cfg.p_ref_pa)
        self._aw = ANTI_WINDUP.index(cfg.anti_windup)
        self._e_lim = -1.0 if cfg.integral_error_limit_pa is None else float(cfg.integral_error_limit_pa)

    def feedforward(self, n_open: int) -> float:
        """f(P_ref, N_n) of Eq 11 (0 without feed-forward)."""
        if self.ff is None:
            return 0.0
        n = min(max(int(n_open), 0), len(self.ff) - 1)
        return self.ff[n]

    def reset(self, p_filt_pa: float, u_pwm: float, n_open: int) -> None:
        """Bumpless start at a steady state: output ``u_pwm`` at zero error and zero rate."""
        self.p_prev = float(p_filt_pa)
        e = self.cfg.p_ref_pa - p_filt_pa
        self.integral = float(u_pwm) - self.feedforward(n_open) - self.kp * e
        self.u = float(min(max(u_pwm, self.cfg.pwm_min), self.cfg.pwm_max))

    def step(self, p_filt_pa: float, n_open: int) -> float:
        """One sample period: the PWM for the filtered pressure ``p_filt_pa`` with ``n_open``
        valves commanded open (Eq 10, plus f(P_ref, N_n) of Eq 11)."""
        e = self._pref - p_filt_pa
        dp = 0.0 if self.p_prev is None else p_filt_pa - self.p_prev
        self.p_prev = p_filt_pa
        v = self.feedforward(n_open) + self.kp * e - self.kd * dp * self._inv_ts + self.integral
        lo, hi = self._lo, self._hi
        u = hi if v > hi else (lo if v < lo else v)
        lim = self._e_lim                              # < 0: no limit
        di = self._ki_ts * (e if lim < 0.0 else (lim if e > lim else (-lim if e < -lim else e)))
        aw = self._aw
        if aw == 0:                                    # clamp: conditional integration
            if not ((v > hi and di > 0.0) or (v < lo and di < 0.0)):
                self.integral += di
        elif aw == 1:                                  # freeze while saturated
            if v == u:
                self.integral += di
        elif aw == 2:                                  # back-calculation
            self.integral += di + (u - v) * self._bc
        else:
            self.integral += di
        self.u = u
        return u


# --------------------------------------------------------------------------- feed-forward

def feedforward_from_table(rows, n_max: int | None = None) -> tuple[float, ...]:
    """f(N_n) of Eq 11 from Table-4-style rows (``open_valves``, ``pwm``): index n -> PWM.

    f(0) = 0 (no valve open: pump off); counts missing from the table are interpolated
    linearly (and held beyond the largest one). Duplicate counts are averaged.
    """
    pts: dict[int, list[float]] = {}
    for r in rows:
        try:
            n, pwm = int(r["open_valves"]), float(r["pwm"])
        except (KeyError, TypeError, ValueError):
            raise FieldevalError(f"feed-forward table: each row needs open_valves and pwm, got {r!r}") from None
        pts.setdefault(n, []).append(pwm)
    if not pts:
        raise FieldevalError("feed-forward table: no rows")
    n_max = max(pts) if n_max is None else int(n_max)
    xs = np.array(sorted(pts), float)
    ys = np.array([np.mean(pts[int(n)]) for n in xs])
    if 0 not in pts:
        xs, ys = np.concatenate([[0.0], xs]), np.concatenate([[0.0], ys])
    return tuple(float(v) for v in np.interp(np.arange(n_max + 1, dtype=float), xs, ys))


def feedforward_from_plant(params, p_ref_pa: float) -> tuple[float, ...]:
    """f(P_ref, N_n) from the plant model: the steady-state PWM holding ``p_ref_pa`` with n
    nozzles of the boom's mean orifice coefficient open (a model-made Table 4 at any P_ref)."""
    from .boom import pwm_for_flow

    k_mean = float(np.mean(params.nozzle_k_lpm_per_sqrt_pa))
    out = [0.0]
    for n in range(1, params.n_nozzles + 1):
        q = n * k_mean * math.sqrt(p_ref_pa)
        try:
            out.append(pwm_for_flow(q, p_ref_pa, params))
        except FieldevalError:
            out.append(float(params.pwm_max))
    return tuple(out)


# --------------------------------------------------------------------------- Ziegler-Nichols

#: Ziegler-Nichols ultimate-cycle rules: name -> (Kp/Ku, Ti/Tu, Td/Tu); Ti = inf: no integral.
ZN_RULES = {
    "p": (0.5, math.inf, 0.0),
    "pi": (0.45, 1 / 1.2, 0.0),
    "pid": (0.6, 0.5, 0.125),               # classic
    "pessen": (0.7, 0.4, 0.15),             # Pessen integral rule
    "some_overshoot": (1 / 3, 0.5, 1 / 3),
    "no_overshoot": (0.2, 0.5, 1 / 3),
}


def ziegler_nichols(ku: float, tu_s: float, rule: str = "pid") -> dict:
    """PID gains from the ultimate gain ``ku`` and period ``tu_s`` (closed-loop ZN method).

    Returns kp, ti_s, td_s, ki = kp / ti, kd = kp td (ki = 0 without integral action).
    """
    if rule not in ZN_RULES:
        raise FieldevalError(f"Ziegler-Nichols: unknown rule {rule!r}; one of {sorted(ZN_RULES)}")
    if not (ku > 0 and tu_s > 0):
        raise FieldevalError(f"Ziegler-Nichols: need ku > 0 and tu > 0, got ku={ku}, tu={tu_s}")
    a, b, c = ZN_RULES[rule]
    kp = a * ku
    ti = b * tu_s
    td = c * tu_s
    return {"kp": kp, "ti_s": ti, "td_s": td, "ki": 0.0 if math.isinf(ti) else kp / ti, "kd": kp * td}


def ziegler_nichols_step(gain: float, dead_time_s: float, time_constant_s: float, rule: str = "pid") -> dict:
    """PID gains from a reaction curve (first order plus dead time K, L, T; open-loop ZN).

    P: Kp = T/(K L); PI: 0.9 T/(K L), Ti = L/0.3; PID: 1.2 T/(K L), Ti = 2 L, Td = L/2.
    """
    if not (gain > 0 and dead_time_s > 0 and time_constant_s > 0):
        raise FieldevalError("Ziegler-Nichols step rule: need K, L, T > 0, got "
                             f"K={gain}, L={dead_time_s}, T={time_constant_s}")
    base = time_constant_s / (gain * dead_time_s)
    table = {"p": (1.0, math.inf, 0.0), "pi": (0.9, dead_time_s / 0.3, 0.0),
             "pid": (1.2, 2.0 * dead_time_s, 0.5 * dead_time_s)}
    if rule not in table:
        raise FieldevalError(f"Ziegler-Nichols step rule: unknown rule {rule!r}; one of {sorted(table)}")
    a, ti, td = table[rule]
    kp = a * base
    return {"kp": kp, "ti_s": ti, "td_s": td, "ki": 0.0 if math.isinf(ti) else kp / ti, "kd": kp * td}


def cascade_gains_from_pid(kp: float, ki: float, kd: float) -> CascadeGains:
    """Eq 10 as a PID with derivative on the measurement: C_v = K_d, C_p = K_p / K_d, C_i = K_i."""
    if not kd > 0:
        raise FieldevalError(f"cascade gains: the inner (rate) loop needs K_d > 0, got {kd}")
    return CascadeGains(c_p_per_s=kp / kd, c_v_pwm_s_per_pa=kd, c_i_pwm_per_pa_s=ki)


def linearized_loop(params, p_ref_pa: float, n_open: int | None = None, rate_hz: float = 100.0,
                    filter_cutoff_hz: float = 20.0):
    """Frequency response G(jw) from PWM to the filtered pressure measurement (Pa per PWM) of
    the plant linearized at ``p_ref_pa`` with ``n_open`` nozzles open (default all), including
    pump lag, boom, sensor lag, the controller's filter and its sample-and-hold delay (Ts/2).

    Returns ``(G, parts)``: a function of w (rad/s) and the linear model's coefficients.
    """
    from ..units import LPM_PER_M3_S
    from .boom import PUMP_TABLE_STEP_PWM, pump_free_flow_lpm, pwm_for_flow

    n = params.n_nozzles if n_open is None else int(n_open)
    k = np.asarray(params.nozzle_k_lpm_per_sqrt_pa, float)
    k_open = float(np.sort(k)[::-1][:n].sum()) if n < len(k) else float(k.sum())
    q0 = k_open * math.sqrt(p_ref_pa)
    u0 = pwm_for_flow(q0, p_ref_pa, params)
    h = 2 * PUMP_TABLE_STEP_PWM
    lo, hi = max(u0 - h, 0.0), min(u0 + h, params.pwm_max)
    ds_du = float((pump_free_flow_lpm(hi, params) - pump_free_flow_lpm(lo, params)) / (hi - lo))
    c_l = params.compliance_m3_per_pa * LPM_PER_M3_S       # (l/min) s per Pa
    g_n = k_open / (2.0 * math.sqrt(p_ref_pa))               # d(nozzle flow)/dP, l/min per Pa
    beta = params.pump_droop_lpm_per_pa
    tau_p, tau_s = params.pump_tau_s, params.sensor_tau_s
    tau_f = 1.0 / (2 * math.pi * filter_cutoff_hz)
    delay = 0.5 / rate_hz

    def G(w):
        s = 1j * np.asarray(w, float)
        plant = ds_du / ((c_l * s + g_n) * (tau_p * s + 1) + beta)
        return plant / (tau_s * s + 1) / (tau_f * s + 1) * np.exp(-s * delay)

    parts = {"ds_du_lpm_per_pwm": ds_du, "c_lpm_s_per_pa": c_l, "g_nozzle_lpm_per_pa": g_n,
             "beta_lpm_per_pa": beta, "pump_tau_s": tau_p, "sensor_tau_s": tau_s,
             "filter_tau_s": tau_f, "delay_s": delay, "u0_pwm": u0}
    return G, parts


def ultimate_gain(params, p_ref_pa: float, n_open: int | None = None, rate_hz: float = 100.0,
                  filter_cutoff_hz: float = 20.0) -> tuple[float, float]:
    """Ziegler-Nichols ultimate point of a P controller on the boom pressure:
    K_u (PWM per Pa) = 1/|G(j w180)| and T_u = 2 pi / w180 at the phase crossover."""
    G, _ = linearized_loop(params, p_ref_pa, n_open, rate_hz, filter_cutoff_hz)
    w = np.logspace(-1, np.log10(math.pi * rate_hz), 4000)
    ph = np.unwrap(np.angle(G(w)))
    idx = np.flatnonzero((ph[:-1] > -math.pi) & (ph[1:] <= -math.pi))
    if idx.size == 0:
        raise FieldevalError("ultimate gain: the loop's phase never reaches -180 deg below the Nyquist rate")
    i = int(idx[0])

    def f(x):
        ww = np.array([w[i], x, w[i + 1]])
        return float(np.unwrap(np.angle(G(ww)))[1] + math.pi)

    w180 = brentq(f, w[i], w[i + 1], xtol=1e-10)
    return float(1.0 / abs(G(w180))), float(2 * math.pi / w180)


#: scipy.optimize.brentq's default relative tolerance, 4 machine epsilons.
BRENTQ_RTOL = 4 * 2.220446049250313e-16


def brentq(f, xa: float, xb: float, xtol: float = 2e-12, rtol: float = BRENTQ_RTOL, maxiter: int = 100) -> float:
    """A root of ``f`` in [xa, xb] (f(xa), f(xb) of opposite signs) by Brent's method (Brent 1973,
    ch. 4): scipy.optimize.brentq's C implementation, its operations in its order, so the root is
    bit for bit scipy's (tests/test_hydraulics_kernels.py), without importing scipy.optimize."""
    xpre, xcur = float(xa), float(xb)
    xblk = fblk = spre = scur = 0.0
    fpre, fcur = float(f(xpre)), float(f(xcur))
    if math.isnan(fpre) or math.isnan(fcur):
        raise FieldevalError(f"brentq: the function is NaN at a bracket end ({xpre}, {xcur})")
    if fpre == 0:
        return xpre
    if fcur == 0:
        return xcur
    if math.copysign(1.0, fpre) == math.copysign(1.0, fcur):
        raise FieldevalError(f"brentq: f({xpre}) and f({xcur}) must have different signs")
    for _ in range(maxiter):
        if fpre != 0 and fcur != 0 and math.copysign(1.0, fpre) != math.copysign(1.0, fcur):
            xblk, fblk = xpre, fpre
            spre = scur = xcur - xpre
        if abs(fblk) < abs(fcur):
            xpre, xcur, xblk = xcur, xblk, xcur
            fpre, fcur, fblk = fcur, fblk, fcur
        delta = (xtol + rtol * abs(xcur)) / 2
        sbis = (xblk - xcur) / 2
        if fcur == 0 or abs(sbis) < delta:
            return xcur
        if abs(spre) > delta and abs(fcur) < abs(fpre):
            if xpre == xblk:                       # interpolate
                stry = -fcur * (xcur - xpre) / (fcur - fpre)
            else:                                  # extrapolate
                dpre = (fpre - fcur) / (xpre - xcur)
                dblk = (fblk - fcur) / (xblk - xcur)
                stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre))
            if 2 * abs(stry) < min(abs(spre), 3 * abs(sbis) - delta):
                spre, scur = scur, stry            # good short step
            else:
                spre = scur = sbis                 # bisect
        else:
            spre = scur = sbis
        xpre, fpre = xcur, fcur
        xcur += scur if abs(scur) > delta else (delta if sbis > 0 else -delta)
        fcur = float(f(xcur))
        if math.isnan(fcur):
            raise FieldevalError(f"brentq: the function is NaN at {xcur}")
    raise FieldevalError(f"brentq: no convergence in {maxiter} iterations")


@lru_cache(maxsize=64)
def tune_cascade(params, p_ref_pa: float, rule: str = "no_overshoot", n_open: int | None = None,
                 rate_hz: float = 100.0, filter_cutoff_hz: float = 20.0) -> CascadeGains:
    """Ziegler-Nichols tuning of Eq 10 as Nasir et al. did: ultimate point of the linearized
    loop, a ZN rule (default: the 'no overshoot' variant, the paper's goal), mapped to C_p, C_v, C_i.
    (Cached: BoomParams is immutable.)"""
    ku, tu = ultimate_gain(params, p_ref_pa, n_open, rate_hz, filter_cutoff_hz)
    z = ziegler_nichols(ku, tu, rule)
    return cascade_gains_from_pid(z["kp"], z["ki"], z["kd"])


# --------------------------------------------------------------------------- the two controllers

CONTROLLERS = ("cascaded", "df_cascaded")
#: Default controller sample rate (Hz) and the integrator input limit of the feed-forward
#: controller (fraction of P_ref): with f(P_ref, N_n) doing the early action its integrator
#: only has to remove the remaining offset (Nasir: "This offset value is then eliminated by
#: ... the integrator action"), so it integrates the error clipped to +-2 % of P_ref and does
#: not wind up during the large transients that the feed-forward already handles.
DEFAULT_RATE_HZ = 100.0
DF_INTEGRAL_ERROR_LIMIT = 0.02


def make_controller(name: str, params, p_ref_pa: float, gains: CascadeGains | None = None,
                    rate_hz: float = DEFAULT_RATE_HZ, feedforward_pwm: tuple[float, ...] | None = None,
                    **overrides) -> ControllerConfig:
    """``cascaded`` (Eq 10) or ``df_cascaded`` (Eq 11) for the plant ``params`` at ``p_ref_pa``.

    gains: default Ziegler-Nichols ('no overshoot' rule) on the linearized plant at the
    sample rate; feedforward_pwm (df_cascaded): default ``feedforward_from_plant``.
    ``overrides``: other ControllerConfig fields (anti_windup, filter_cutoff_hz, ...).
    """
    if name not in CONTROLLERS:
        raise FieldevalError(f"unknown controller {name!r}; one of {', '.join(CONTROLLERS)}")
    if not p_ref_pa > 0:
        raise FieldevalError(f"controller: reference pressure must be positive, got {p_ref_pa} Pa")
    fc = overrides.get("filter_cutoff_hz", ControllerConfig.filter_cutoff_hz)
    g = gains or tune_cascade(params, p_ref_pa, rate_hz=rate_hz, filter_cutoff_hz=fc)
    kw = {"pwm_max": float(params.pwm_max)}
    if name == "df_cascaded":
        kw["feedforward_pwm"] = tuple(feedforward_pwm) if feedforward_pwm is not None \
            else feedforward_from_plant(params, p_ref_pa)
        kw["integral_error_limit_pa"] = DF_INTEGRAL_ERROR_LIMIT * p_ref_pa
    kw.update(overrides)
    return ControllerConfig(gains=g, p_ref_pa=float(p_ref_pa), rate_hz=float(rate_hz), **kw)
