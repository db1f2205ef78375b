"""The boom hydraulics (the controlled plant): PWM pump, boom compliance, orifice nozzles, valves, pressure sensor.

The plant of Nasir et al. 2023 ("Spraying control system", Fig 5-6, Table 4):

- pump: static free-delivery curve ``S(u)`` over the PWM duty ``u`` (0..255) with a dead band
  (no flow below ``u_db``) and saturation (duty clipped to ``pwm_max``, flow flat beyond it),
  minus a linear pressure droop ``beta * P`` (a DC diaphragm pump slows down against pressure;
  ``beta = S(pwm_max) / shutoff pressure``); the delivered flow follows that static value with
  the first-order lag ``pump_tau_s`` of the motor and pump inertia;
- boom: one lumped compliance ``C`` (hoses, fittings): ``C dP/dt = q_pump - sum_i q_i``;
- nozzles: orifice law ``q_i = k_i a_i sqrt(P)``, ``a_i`` in [0, 1] the valve opening;
- valves: a command at ``t_c`` reaches the valve after ``t_e`` (command latency); the valve is
  fully open from ``t_c + t_e + Y1`` and shut from ``t_c' + t_e + Y2`` (docs/conventions.md,
  Zhou et al. 2021 Fig 2), moving linearly over ``valve_stroke_s`` before those instants;
- sensor: first-order lag ``sensor_tau_s``, white noise and the diaphragm pump's pulsation
  (a sinusoid whose frequency follows the pump flow, i.e. the pump speed).

Table 4's flow per open valve differs between rows (0.77-0.88 l/min at ~20 psi), so each
nozzle (with its valve and fittings) has its own k_i; the five valve combinations of Table 4
determine all five exactly. The pump curve is tabulated through the steady states (monotone
cubic) because the Table 4 points form an S-shaped PWM-flow curve that no simple 3-4
parameter pump law fits within the 5 % the calibration needs (it missed row 2 by 5-7 %).
With the 120 psi shutoff, the full-duty free delivery comes out at 5.1 l/min (the pump's
rating: 1.6 GPM = 6.1 l/min).

Units: pressure Pa, flow l/min, time s, PWM on Nasir's 0..255 scale. The defaults are the
parameters identified by ``fieldeval.hydraulics.identify.identify_steady_state`` from Nasir
Table 4 (tests re-identify them); the dynamic parameters are not printed in the paper and are
plausible values for a 12 V diaphragm pump and a short hose boom (see ``BoomParams``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from ..units import NS, PA_PER_PSI

# Nozzle coefficients k_i (l/min per sqrt(Pa)) identified from Nasir Table 4 (5 steady states,
# 5 nozzles, exact solution of the linear system); see identify.nozzle_coefficients.
_K_TABLE4 = (0.0019891393175921943, 0.0025185849973635454,
             0.0022925757674566193, 0.002350081882835966,
             0.0020858535292785055)
# Pump free-delivery curve (PWM knot -> l/min at zero pressure) and pressure droop identified
# from Table 4 with the pump's 120 psi shutoff pressure (Nasir: "1.6 GPM, 120 psi");
# see identify.fit_pump_curve.
_PUMP_PWM = (53.59144786959651, 113.0, 164.0, 194.0, 224.0, 250.0, 255.0)
_PUMP_LPM = (0.0, 1.720570646170799, 2.4429289626288244,
             3.3625498665316234, 4.389942815721608, 5.011460442746646, 5.130983063328384)
_PUMP_BETA = 6.20155146530949e-06


@dataclass(frozen=True)
class BoomParams:
    """Parameters of the boom plant (defaults: Nasir et al. 2023 sprayer, Table 4)."""

    #: Orifice coefficient of each nozzle incl. its valve and fittings, l/min per sqrt(Pa).
    nozzle_k_lpm_per_sqrt_pa: tuple[float, ...] = _K_TABLE4
    #: Pressure relief valve back to the tank: closed below ``relief_crack_pa``, above it a
    #: linear flow of ``relief_lpm_per_pa`` per Pa. None by default (Nasir's Table 4 and Fig 12
    #: experiments never close every valve); a boom that often has every valve shut needs one,
    #: or it keeps whatever pressure the last closure left.
    relief_crack_pa: float = math.inf
    relief_lpm_per_pa: float = 0.0
    #: Pump free-delivery curve knots: PWM duty -> flow at zero pressure (l/min). The first
    #: knot is the dead band (zero flow), monotone cubic (PCHIP) in between, linear to the
    #: last knot; the duty is clipped to [0, pwm_max] (saturation).
    pump_curve_pwm: tuple[float, ...] = _PUMP_PWM
    pump_curve_lpm: tuple[float, ...] = _PUMP_LPM
    #: Flow lost per Pa of boom pressure (l/min/Pa): S(pwm_max) / shutoff pressure.
    pump_droop_lpm_per_pa: float = _PUMP_BETA
    pwm_max: float = 255.0
    #: Motor + pump lag (s). Assumed: a 12 V, 8 A diaphragm pump spins up in ~0.2-0.3 s.
    pump_tau_s: float = 0.06
    #: Boom compliance (m^3/Pa). Assumed: gives a ~40 ms pressure time constant with 5 nozzles.
    compliance_m3_per_pa: float = 1.0e-11
    #: Valve timing (s): command latency t_e, opening time Y1, closing time Y2, stroke.
    #: Nasir's pipeline values (pipelines/nasir2023.toml [actuate]).
    valve_latency_s: float = 0.005
    valve_open_s: float = 0.030
    valve_close_s: float = 0.030
    valve_stroke_s: float = 0.010
    #: Pressure sensor: lag (s), white noise (Pa, 1 sigma per sample), pump pulsation
    #: amplitude (Pa) and its frequency per l/min of pump flow (Hz per l/min; a 1.6 GPM
    #: three-chamber pump at ~2500 rpm pulses at ~125 Hz). Assumed; with them the 10 Hz
    #: filtered pressure of the Fig 12 test has an SNR of 10-13 dB (Nasir: 11.4 dB).
    sensor_tau_s: float = 0.004
    sensor_noise_pa: float = 2500.0
    ripple_pa: float = 3000.0
    ripple_hz_per_lpm: float = 21.0
    #: Extra fields for callers (e.g. where the parameters came from); not used by the model.
    notes: tuple[str, ...] = field(default=(), compare=False)

    @property
    def n_nozzles(self) -> int:
        return len(self.nozzle_k_lpm_per_sqrt_pa)

    def with_(self, **changes) -> BoomParams:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return replace(self, **changes)


def nozzle_flow_lpm(pressure_pa, k):
    """Orifice law Q = k sqrt(P) in l/min (k in l/min per sqrt(Pa)); no flow at P <= 0."""
    return np.asarray(k, float) * np.sqrt(np.clip(np.asarray(pressure_pa, float), 0.0, None))


def _pchip_slopes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Derivatives at the knots of the monotone cubic (Fritsch-Carlson PCHIP with Moler's
    one-sided end rule): scipy's ``PchipInterpolator._find_derivatives``, its operations in its
    order (tests/test_hydraulics_kernels.py checks bit-identity with scipy)."""
    hk = x[1:] - x[:-1]
    mk = (y[1:] - y[:-1]) / hk
    if y.shape[0] == 2:
        return np.array([mk[0], mk[0]])
    smk = np.sign(mk)
    condition = (smk[1:] != smk[:-1]) | (mk[1:] == 0) | (mk[:-1] == 0)
    w1 = 2 * hk[1:] + hk[:-1]
    w2 = hk[1:] + 2 * hk[:-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        whmean = (w1 / mk[:-1] + w2 / mk[1:]) / (w1 + w2)
    dk = np.zeros_like(y)
    dk[1:-1][~condition] = 1.0 / whmean[~condition]

    def edge(h0, h1, m0, m1):
        d = ((2 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
        if np.sign(d) != np.sign(m0):
            return 0.0
        if np.sign(m0) != np.sign(m1) and abs(d) > 3.0 * abs(m0):
            return 3.0 * m0
        return d

    dk[0] = edge(hk[0], hk[1], mk[0], mk[1])
    dk[-1] = edge(hk[-1], hk[-2], mk[-1], mk[-2])
    return dk


def pchip(x: np.ndarray, y: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The monotone cubic through (x, y) at ``u`` in [x[0], x[-1]]: what
    ``scipy.interpolate.PchipInterpolator(x, y)(u)`` gives, bit for bit (the cubic Hermite
    coefficients and the power-sum evaluation of scipy's ``PPoly``), without importing scipy."""
    d = _pchip_slopes(x, y)
    dx = np.diff(x)
    slope = np.diff(y) / dx
    t = (d[:-1] + d[1:] - 2 * slope) / dx
    c = (t / dx, (slope - d[:-1]) / dx - t, d[:-1], y[:-1])
    i = np.clip(np.searchsorted(x, u, side="right") - 1, 0, len(x) - 2)   # [x_i, x_i+1), last closed
    s = u - x[i]
    res = 0.0 + c[3][i] * 1.0 * 1.0
    res = res + c[2][i] * s * 1.0
    res = res + c[1][i] * (s * s) * 1.0
    return res + c[0][i] * (s * s * s) * 1.0


@lru_cache(maxsize=32)
def _pump_table(curve_pwm: tuple[float, ...], curve_lpm: tuple[float, ...], pwm_max: float,
                step: float) -> np.ndarray:
    x = np.asarray(curve_pwm, float)
    y = np.asarray(curve_lpm, float)
    if len(x) < 2 or not np.all(np.isfinite(x) & np.isfinite(y)) or np.any(np.diff(x) <= 0) or np.any(np.diff(y) < 0):
        raise FieldevalError("pump curve: PWM knots must increase and flows must not decrease "
                             f"(got pwm={list(curve_pwm)}, lpm={list(curve_lpm)})")
    u = np.arange(0.0, pwm_max + step / 2, step)
    s = pchip(x, y, np.clip(u, x[0], x[-1]))
    s[u <= x[0]] = y[0]
    if u[-1] > x[-1] and len(x) >= 2:          # beyond the last knot: its last segment's slope
        slope = (y[-1] - y[-2]) / (x[-1] - x[-2])
        s[u > x[-1]] = y[-1] + slope * (u[u > x[-1]] - x[-1])
    return np.ascontiguousarray(s)


PUMP_TABLE_STEP_PWM = 0.05


def pump_table(params: BoomParams) -> np.ndarray:
    """Free-delivery flow S(u) (l/min) tabulated every ``PUMP_TABLE_STEP_PWM`` on [0, pwm_max]."""
    return _pump_table(tuple(params.pump_curve_pwm), tuple(params.pump_curve_lpm),
                       float(params.pwm_max), PUMP_TABLE_STEP_PWM)


def pump_free_flow_lpm(pwm, params: BoomParams):
    """S(u): pump flow at zero pressure for PWM duty u (clipped to [0, pwm_max])."""
    table = pump_table(params)
    u = np.clip(np.asarray(pwm, float), 0.0, params.pwm_max)
    return np.interp(u, np.arange(len(table)) * PUMP_TABLE_STEP_PWM, table)


def pump_flow_lpm(pwm, pressure_pa, params: BoomParams):
    """Static pump flow max(0, S(u) - beta P) in l/min."""
    s = pump_free_flow_lpm(pwm, params)
    return np.clip(s - params.pump_droop_lpm_per_pa * np.asarray(pressure_pa, float), 0.0, None)


def pwm_for_flow(flow_lpm: float, pressure_pa: float, params: BoomParams) -> float:
    """The PWM duty at which the pump delivers ``flow_lpm`` against ``pressure_pa`` (steady state).

    Raises FieldevalError when even full duty cannot deliver it.
    """
    need = float(flow_lpm) + params.pump_droop_lpm_per_pa * float(pressure_pa)
    table = pump_table(params)
    if need <= 0:
        return 0.0
    if need > table[-1] + 1e-12:
        raise FieldevalError(
            f"pump: {flow_lpm:.3f} l/min at {pressure_pa / PA_PER_PSI:.2f} psi needs free delivery "
            f"{need:.3f} l/min, more than the {table[-1]:.3f} l/min at PWM {params.pwm_max:g}")
    u = np.arange(len(table)) * PUMP_TABLE_STEP_PWM
    # first index where the table reaches `need` (the table is non-decreasing)
    j = int(np.searchsorted(table, need, side="left"))
    if j == 0:
        return 0.0
    s0, s1 = table[j - 1], table[j]
    return float(u[j - 1] + (need - s0) / (s1 - s0) * (u[j] - u[j - 1])) if s1 > s0 else float(u[j])


def valve_columns(valves: pd.DataFrame) -> list[str]:
    """The ``open_<i>`` columns of a valve table, in nozzle order; FieldevalError if none."""
    cols = [c for c in valves.columns if isinstance(c, str) and c.startswith("open_")]
    try:
        cols.sort(key=lambda c: int(c[5:]))
    except ValueError:
        raise FieldevalError(f"valve table: columns must be open_0..open_N-1, got {list(valves.columns)}") from None
    if not cols or "t_ns" not in valves.columns:
        raise FieldevalError(f"valve table needs t_ns and open_0..open_N-1 columns, got {list(valves.columns)}")
    if [int(c[5:]) for c in cols] != list(range(len(cols))):
        raise FieldevalError(f"valve table: columns must be open_0..open_{len(cols) - 1} without gaps, got {cols}")
    return cols


def open_intervals(valves: pd.DataFrame) -> list[list[tuple[int, int | None]]]:
    """Per nozzle, the commanded open intervals [(t_open_ns, t_close_ns or None)]."""
    cols = valve_columns(valves)
    v = valves.sort_values("t_ns", kind="stable")
    t = v["t_ns"].to_numpy(np.int64)
    out = []
    for c in cols:
        s = v[c].to_numpy(bool)
        edges = np.flatnonzero(np.diff(np.concatenate([[False], s]).astype(np.int8)))
        iv: list[tuple[int, int | None]] = []
        for j in range(0, len(edges), 2):
            on = int(t[edges[j]])
            off = int(t[edges[j + 1]]) if j + 1 < len(edges) else None
            iv.append((on, off))
        out.append(iv)
    return out


def valve_opening(t_ns: np.ndarray, valves: pd.DataFrame, params: BoomParams) -> np.ndarray:
    """Opening a_i(t) in [0, 1] of each valve on the grid ``t_ns`` (shape (len(t), N)).

    Open command at t_c: a rises linearly over the stroke and is 1 from t_c + t_e + Y1; close
    command at t_c': a falls over the stroke and is 0 from t_c' + t_e + Y2 (Zhou Fig 2).
    """
    t = np.asarray(t_ns, np.int64)
    iv_all = open_intervals(valves)
    a = np.zeros((len(t), len(iv_all)))
    s_ns = max(1, round(params.valve_stroke_s * NS))
    on_full = round((params.valve_latency_s + params.valve_open_s) * NS)
    off_full = round((params.valve_latency_s + params.valve_close_s) * NS)
    tf = t.astype(float)
    for i, ivs in enumerate(iv_all):
        col = a[:, i]
        for on, off in ivs:
            t_full = on + on_full
            t_shut = (off + off_full) if off is not None else None
            j0 = int(np.searchsorted(t, t_full - s_ns, side="right"))
            j1 = len(t) if t_shut is None else int(np.searchsorted(t, t_shut, side="left"))
            if j1 <= j0:
                continue
            seg = tf[j0:j1]
            rise = (seg - (t_full - s_ns)) / s_ns
            val = rise if t_shut is None else np.minimum(rise, (t_shut - seg) / s_ns)
            np.maximum(col[j0:j1], np.clip(val, 0.0, 1.0), out=col[j0:j1])
    return a


def open_count(t_ns: np.ndarray, valves: pd.DataFrame) -> np.ndarray:
    """Number of valves *commanded* open at each grid time (the feed-forward's N_n)."""
    cols = valve_columns(valves)
    v = valves.sort_values("t_ns", kind="stable")
    n = v[cols].to_numpy(bool).sum(axis=1)
    idx = np.searchsorted(v["t_ns"].to_numpy(np.int64), np.asarray(t_ns, np.int64), side="right") - 1
    out = np.where(idx >= 0, n[np.clip(idx, 0, None)], 0)
    return out.astype(np.int64)


def params_for_rig(n_nozzles: int, nozzle_flow_lpm: float, nominal_pressure_pa: float,
                   base: BoomParams | None = None) -> BoomParams:
    """A plant for another boom: ``n_nozzles`` identical nozzles of ``nozzle_flow_lpm`` at
    ``nominal_pressure_pa``; pump flow and compliance scaled from ``base`` (default: Nasir's
    sprayer) by the ratio of full-boom flows, so that the pump holds the nominal pressure with
    all nozzles open at the same relative duty and the time constants stay the same."""
    base = base or BoomParams()
    if n_nozzles < 1 or nozzle_flow_lpm <= 0 or nominal_pressure_pa <= 0:
        raise FieldevalError(f"params_for_rig: need n_nozzles >= 1 and positive flow/pressure, got "
                             f"{n_nozzles}, {nozzle_flow_lpm} l/min, {nominal_pressure_pa} Pa")
    k = nozzle_flow_lpm / np.sqrt(nominal_pressure_pa)
    # base boom: its full-boom flow at the nominal pressure of its own Table 4 (20 psi)
    p_base = 20.0 * PA_PER_PSI
    q_base = float(np.sum(base.nozzle_k_lpm_per_sqrt_pa) * np.sqrt(p_base))
    q_new = n_nozzles * nozzle_flow_lpm
    r_flow = q_new / q_base
    r_p = nominal_pressure_pa / p_base
    return replace(
        base,
        nozzle_k_lpm_per_sqrt_pa=tuple([float(k)] * n_nozzles),
        # the pump must deliver r_flow times the flow against r_p times the pressure
        pump_curve_lpm=tuple(float(v) * r_flow for v in base.pump_curve_lpm),
        pump_droop_lpm_per_pa=base.pump_droop_lpm_per_pa * r_flow / r_p,
        # same boom time constant tau = 2 C P / Q
        compliance_m3_per_pa=base.compliance_m3_per_pa * r_flow / r_p,
        sensor_noise_pa=base.sensor_noise_pa * r_p,
        ripple_pa=base.ripple_pa * r_p,
        ripple_hz_per_lpm=base.ripple_hz_per_lpm / r_flow,
        notes=(f"scaled from Nasir 2023 plant for {n_nozzles} x {nozzle_flow_lpm} l/min at "
               f"{nominal_pressure_pa:.0f} Pa",),
    )


def with_relief(params: BoomParams, p_ref_pa: float, crack_frac: float, nozzles: float) -> BoomParams:
    """A relief valve opening at ``crack_frac * p_ref_pa`` that passes ``nozzles`` nozzles' flow
    0.25 * p_ref_pa above its crack pressure."""
    q_nozzle = float(np.mean(params.nozzle_k_lpm_per_sqrt_pa)) * math.sqrt(p_ref_pa)
    return params.with_(relief_crack_pa=crack_frac * p_ref_pa, relief_lpm_per_pa=nozzles * q_nozzle / (0.25 * p_ref_pa))
