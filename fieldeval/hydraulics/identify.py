"""Identify the boom plant from logs: Table-4 steady states and step responses (least squares).

- ``steady_states``: constant-valve segments of a log -> (valve states, PWM, pressure, flow).
- ``nozzle_coefficients``: orifice law flow = sqrt(P) * sum_open k_i, linear least squares
  (non-negative) over the steady states; with Nasir Table 4's five valve combinations the
  five k_i are determined exactly.
- ``fit_pump_curve``: free-delivery curve S(u) = Q + beta P at the steady states, beta from the
  pump's shutoff pressure (Nasir: 120 psi), dead band where the least-squares line through
  the knots reaches zero flow; leave-one-out PWM error as fit quality.
- ``identify_steady_state``: both, into ``BoomParams``.
- ``fit_step_response``: pump lag, boom compliance, sensor lag (and optionally more fields)
  by nonlinear least squares of the simulated against the measured pressure; R^2, RMSE and
  standard errors from the Jacobian.
- ``fit_fopdt``: first order plus dead time (K, L, T) of a reaction curve, for the
  Ziegler-Nichols step rule.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from ..units import NS, PA_PER_PSI
from .boom import BoomParams, valve_columns, valve_opening

#: Nasir et al. 2023 Table 4: valve states n1..n5, PWM, flow (l/min), pressure (psi).
NASIR_TABLE4 = (
    {"states": (0, 0, 1, 0, 0), "pwm": 113, "flow_lpm": 0.856, "pressure_psi": 20.22},
    {"states": (1, 0, 0, 0, 1), "pwm": 164, "flow_lpm": 1.548, "pressure_psi": 20.93},
    {"states": (1, 0, 1, 1, 0), "pwm": 194, "flow_lpm": 2.489, "pressure_psi": 20.43},
    {"states": (0, 1, 1, 1, 1), "pwm": 224, "flow_lpm": 3.501, "pressure_psi": 20.79},
    {"states": (1, 1, 1, 1, 1), "pwm": 250, "flow_lpm": 4.161, "pressure_psi": 19.89},
)
#: Nasir's pump: 12 V diaphragm pump, 1.6 GPM, 120 psi pressure capacity.
NASIR_PUMP_SHUTOFF_PA = 120.0 * PA_PER_PSI


def _r2(y, yhat) -> float:
    y, yhat = np.asarray(y, float), np.asarray(yhat, float)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    ss_res = float(np.sum((y - yhat) ** 2))
    return 1.0 - ss_res / ss_tot if ss_tot > 0 else (1.0 if ss_res == 0 else float("nan"))


def _rows_pressure_pa(rows) -> np.ndarray:
    out = []
    for r in rows:
        if "pressure_pa" in r:
            out.append(float(r["pressure_pa"]))
        elif "pressure_psi" in r:
            out.append(float(r["pressure_psi"]) * PA_PER_PSI)
        else:
            raise FieldevalError(f"steady-state row without pressure_pa or pressure_psi: {r!r}")
    return np.asarray(out)


def nozzle_coefficients(states, flow_lpm, pressure_pa) -> dict:
    """Orifice coefficients k_i (l/min per sqrt(Pa)) from steady states.

    states (m, N) 0/1, flow (m,) total l/min, pressure (m,) Pa. Non-negative least squares of
    flow_j = sqrt(P_j) sum_i states_ji k_i. FieldevalError when the states do not separate
    every nozzle (rank < N).
    """
    from scipy.optimize import nnls

    s = np.asarray(states, float)
    q = np.asarray(flow_lpm, float)
    p = np.asarray(pressure_pa, float)
    if s.ndim != 2 or s.shape[0] != q.size or q.size != p.size:
        raise FieldevalError(f"nozzle coefficients: states {s.shape}, flows {q.shape}, pressures {p.shape} "
                             "do not match")
    if np.any(p <= 0):
        raise FieldevalError("nozzle coefficients: every steady state needs a positive pressure")
    a = s * np.sqrt(p)[:, None]
    rank = int(np.linalg.matrix_rank(s))
    if rank < s.shape[1]:
        raise FieldevalError(f"nozzle coefficients: the {s.shape[0]} valve combinations determine only {rank} "
                             f"of {s.shape[1]} nozzles; record combinations that separate every nozzle "
                             "(as Nasir Table 4 does) or use common_nozzle_coefficient()")
    k, _ = nnls(a, q)
    pred = a @ k
    return {"k_lpm_per_sqrt_pa": k, "flow_pred_lpm": pred, "flow_rel_err": (pred - q) / q,
            "r2": _r2(q, pred), "rank": rank}


def common_nozzle_coefficient(n_open, flow_lpm, pressure_pa) -> dict:
    """One k for identical nozzles: flow_j = n_j k sqrt(P_j), least squares through the origin."""
    n = np.asarray(n_open, float)
    q = np.asarray(flow_lpm, float)
    x = n * np.sqrt(np.asarray(pressure_pa, float))
    if not np.any(x > 0):
        raise FieldevalError("nozzle coefficient: no steady state with open valves and pressure")
    k = float(x @ q / (x @ x))
    return {"k_lpm_per_sqrt_pa": k, "flow_pred_lpm": k * x, "flow_rel_err": (k * x - q) / q, "r2": _r2(q, k * x)}


def _isotonic(y: np.ndarray) -> np.ndarray:
    """Pool-adjacent-violators: the closest non-decreasing sequence (least squares)."""
    vals, wts = [], []
    for v in y.astype(float):
        vals.append(v)
        wts.append(1.0)
        while len(vals) > 1 and vals[-2] > vals[-1]:
            w = wts[-2] + wts[-1]
            vals[-2] = (vals[-2] * wts[-2] + vals[-1] * wts[-1]) / w
            wts[-2] = w
            vals.pop()
            wts.pop()
    return np.repeat(vals, np.asarray(wts, int))


def _curve_from_knots(u, s, pwm_max, dead_band_pwm):
    if dead_band_pwm is None:
        if len(u) >= 2:
            slope, icpt = np.polyfit(u, s, 1)
            dead_band_pwm = -icpt / slope if slope > 0 else 0.0
        else:
            dead_band_pwm = 0.0
        dead_band_pwm = float(min(max(dead_band_pwm, 0.0), 0.9 * u[0]))
    if not dead_band_pwm < u[0]:
        raise FieldevalError(f"pump curve: dead band {dead_band_pwm:g} PWM must lie below the lowest "
                             f"steady-state PWM {u[0]:g}")
    xs = [float(dead_band_pwm), *map(float, u)]
    ys = [0.0, *map(float, s)]
    if xs[-1] < pwm_max:
        slope = (ys[-1] - ys[-2]) / (xs[-1] - xs[-2])
        xs.append(float(pwm_max))
        ys.append(ys[-1] + slope * (pwm_max - xs[-2]))
    return xs, ys


def _pump_knots(u, q, p, shutoff_pa, pwm_max, dead_band_pwm):
    """Knots (sorted by PWM) and beta of the pump curve; see fit_pump_curve."""
    order = np.argsort(u, kind="stable")
    u, q, p = u[order], q[order], p[order]
    ux, inv = np.unique(u, return_inverse=True)

    def knots(beta):
        s = np.bincount(inv, weights=q + beta * p) / np.bincount(inv)
        return _curve_from_knots(ux, _isotonic(s), pwm_max, dead_band_pwm)

    beta = 0.0
    for _ in range(200):                      # contraction: beta P / P_shutoff << 1
        xs, ys = knots(beta)
        new = ys[-1] / shutoff_pa
        done = abs(new - beta) <= 1e-12 * new
        beta = new
        if done:
            break
    xs, ys = knots(beta)
    return xs, ys, beta


def fit_pump_curve(pwm, flow_lpm, pressure_pa, shutoff_pa: float = NASIR_PUMP_SHUTOFF_PA,
                   pwm_max: float = 255.0, dead_band_pwm: float | None = None) -> dict:
    """Pump free-delivery curve from steady states (PWM u_j, flow Q_j, pressure P_j).

    S(u_j) = Q_j + beta P_j with beta = S(pwm_max) / shutoff_pa (solved by fixed point);
    duplicate PWMs are averaged and the knots made non-decreasing (isotonic regression).
    Dead band: where the least-squares line through the knots reaches zero flow (unless given).
    Fit quality: flow residuals at the steady states and the leave-one-out relative PWM error
    (the PWM predicted for each interior steady state by a curve built without it).
    """
    from .boom import pump_flow_lpm, pwm_for_flow

    u = np.asarray(pwm, float)
    q = np.asarray(flow_lpm, float)
    p = np.asarray(pressure_pa, float)
    if not (u.size == q.size == p.size) or u.size < 2:
        raise FieldevalError(f"pump curve: need at least 2 steady states with pwm, flow and pressure, got {u.size}")
    if np.any(u <= 0) or np.any(u > pwm_max) or np.any(q < 0):
        raise FieldevalError(f"pump curve: PWM must be in (0, {pwm_max:g}] and flows >= 0")
    if not shutoff_pa > 0:
        raise FieldevalError(f"pump curve: shutoff pressure must be positive, got {shutoff_pa}")
    xs, ys, beta = _pump_knots(u, q, p, shutoff_pa, pwm_max, dead_band_pwm)
    params = BoomParams(pump_curve_pwm=tuple(xs), pump_curve_lpm=tuple(ys), pump_droop_lpm_per_pa=beta,
                        pwm_max=pwm_max)
    q_pred = pump_flow_lpm(u, p, params)
    ux = np.unique(u)
    loo = []
    for j in range(1, len(ux) - 1):                       # interior steady states only
        keep = u != ux[j]
        sx, sy, sb = _pump_knots(u[keep], q[keep], p[keep], shutoff_pa, pwm_max, xs[0])
        sp = BoomParams(pump_curve_pwm=tuple(sx), pump_curve_lpm=tuple(sy), pump_droop_lpm_per_pa=sb,
                        pwm_max=pwm_max)
        for jj in np.flatnonzero(~keep):
            try:
                loo.append((pwm_for_flow(q[jj], p[jj], sp) - u[jj]) / u[jj])
            except FieldevalError:
                loo.append(float("nan"))
    return {"curve_pwm": tuple(xs), "curve_lpm": tuple(ys), "droop_lpm_per_pa": beta,
            "dead_band_pwm": xs[0], "flow_pred_lpm": q_pred,
            "flow_rel_err": (q_pred - q) / np.where(q > 0, q, 1), "loo_pwm_rel_err": np.asarray(loo)}


def identify_steady_state(rows, shutoff_pa: float = NASIR_PUMP_SHUTOFF_PA, base: BoomParams | None = None,
                          dead_band_pwm: float | None = None) -> tuple[BoomParams, dict]:
    """BoomParams (nozzles and pump curve) from Table-4-style rows; the dynamic fields from ``base``.

    Each row: ``states`` (0/1 per nozzle) or ``open_valves`` (count; identical nozzles assumed),
    ``pwm``, ``flow_lpm``, ``pressure_pa`` or ``pressure_psi``. Returns (params, report).
    """
    rows = list(rows)
    if not rows:
        raise FieldevalError("identify: no steady states: it needs rows of valve states, PWM, flow and pressure, "
                             "one per valve combination held at a steady pressure (steady_states() of a Table 4 "
                             "experiment log with a flow meter)")
    for r in rows:
        for key in ("pwm", "flow_lpm"):
            if key not in r:
                raise FieldevalError(f"identify: steady-state row lacks {key!r}: {r!r}")
    p = _rows_pressure_pa(rows)
    q = np.array([float(r["flow_lpm"]) for r in rows])
    u = np.array([float(r["pwm"]) for r in rows])
    base = base or BoomParams()
    if all("states" in r for r in rows):
        nz = nozzle_coefficients([r["states"] for r in rows], q, p)
        k = tuple(float(v) for v in nz["k_lpm_per_sqrt_pa"])
    else:
        counts = [int(r.get("open_valves", sum(r.get("states", ())))) for r in rows]
        nz = common_nozzle_coefficient(counts, q, p)
        k = tuple([float(nz["k_lpm_per_sqrt_pa"])] * max(max(counts), base.n_nozzles))
    pc = fit_pump_curve(u, q, p, shutoff_pa, base.pwm_max, dead_band_pwm)
    params = replace(base, nozzle_k_lpm_per_sqrt_pa=k, pump_curve_pwm=pc["curve_pwm"],
                     pump_curve_lpm=pc["curve_lpm"], pump_droop_lpm_per_pa=pc["droop_lpm_per_pa"])
    report = {
        "nozzle_k_lpm_per_sqrt_pa": list(k),
        "nozzle_flow_r2": nz["r2"],
        "nozzle_flow_max_rel_err": float(np.max(np.abs(nz["flow_rel_err"]))),
        "pump_dead_band_pwm": pc["dead_band_pwm"],
        "pump_droop_lpm_per_pa": pc["droop_lpm_per_pa"],
        "pump_free_flow_at_max_lpm": pc["curve_lpm"][-1],
        "pump_loo_pwm_max_rel_err": (float(np.max(np.abs(pc["loo_pwm_rel_err"])))
                                     if len(pc["loo_pwm_rel_err"]) else None),
        "n_steady_states": len(rows),
    }
    return params, report


def steady_states(pressure: pd.DataFrame, pump: pd.DataFrame, valves: pd.DataFrame,
                  flow: pd.DataFrame | None = None, min_hold_s: float = 1.0, tail_s: float = 0.5) -> pd.DataFrame:
    """Steady states of a Table 4 experiment log: one row per valve state held >= ``min_hold_s``.

    pressure [t_ns, pressure_pa], pump [t_ns, pwm], valves [t_ns, open_0..], optional flow
    [t_ns, flow_lpm] (a flow meter). Averages over the last ``tail_s`` of each segment.
    Columns: t_start_ns, t_end_ns, open_0.., open_valves, pwm, pressure_pa, pressure_sd_pa, flow_lpm.
    """
    for name, df, cols in (("pressure", pressure, ("t_ns", "pressure_pa")), ("pump", pump, ("t_ns", "pwm")),
                           ("flow", flow, ("t_ns", "flow_lpm"))):
        if df is None:
            continue
        missing = [c for c in cols if c not in df.columns]
        if missing:
            raise FieldevalError(f"steady states: the {name} table lacks columns {missing}")
        if len(df) == 0:
            raise FieldevalError(f"steady states: the {name} table is empty")
    cols = valve_columns(valves)
    v = valves.sort_values("t_ns", kind="stable").reset_index(drop=True)
    t_end_log = int(pressure["t_ns"].max())
    state = v[cols].to_numpy(bool)
    change = np.concatenate([[True], np.any(state[1:] != state[:-1], axis=1)])
    starts = np.flatnonzero(change)
    tp = pressure["t_ns"].to_numpy(np.int64)
    pp = pressure["pressure_pa"].to_numpy(float)
    tu = pump["t_ns"].to_numpy(np.int64)
    uu = pump["pwm"].to_numpy(float)
    rows = []
    for j, s in enumerate(starts):
        t0 = int(v["t_ns"].iloc[s])
        t1 = int(v["t_ns"].iloc[starts[j + 1]]) if j + 1 < len(starts) else t_end_log
        if (t1 - t0) < min_hold_s * NS or not state[s].any():
            continue
        a = t1 - int(tail_s * NS)
        mp = (tp >= a) & (tp < t1)
        mu = (tu >= a) & (tu < t1)
        if not mp.any() or not mu.any():
            continue
        row = {"t_start_ns": t0, "t_end_ns": t1}
        row.update({c: bool(x) for c, x in zip(cols, state[s])})
        row.update({"open_valves": int(state[s].sum()), "pwm": float(uu[mu].mean()),
                    "pressure_pa": float(pp[mp].mean()), "pressure_sd_pa": float(pp[mp].std())})
        if flow is not None:
            tf = flow["t_ns"].to_numpy(np.int64)
            mf = (tf >= a) & (tf < t1)
            row["flow_lpm"] = float(flow["flow_lpm"].to_numpy(float)[mf].mean()) if mf.any() else float("nan")
        else:
            row["flow_lpm"] = float("nan")
        rows.append(row)
    return pd.DataFrame(rows)


STEP_FIELDS = ("pump_tau_s", "compliance_m3_per_pa", "sensor_tau_s")


def fit_step_response(t_ns, pwm, pressure_meas_pa, valves: pd.DataFrame, params0: BoomParams,
                      fields: tuple[str, ...] = STEP_FIELDS, dt_s: float = 0.001,
                      initial: str = "steady") -> tuple[BoomParams, dict]:
    """Dynamic parameters from open-loop step responses by nonlinear least squares.

    The log's PWM (zero-order hold) and valve commands drive the noise-free plant on a
    ``dt_s`` grid from ``initial`` (``steady``: the open-loop steady state at the first PWM,
    as a step test starts; or ``rest``); ``fields`` (positive BoomParams fields) are fitted in
    log space so that the simulated sensor output matches ``pressure_meas_pa``. Report: fitted values, standard
    errors (from the Jacobian at the optimum), R^2, RMSE (Pa), cost evaluations.
    """
    from scipy.optimize import least_squares

    from .simulate import simulate

    t = np.asarray(t_ns, np.int64)
    y = np.asarray(pressure_meas_pa, float)
    u = np.asarray(pwm, float)
    if not (t.size == y.size == u.size) or t.size < 10:
        raise FieldevalError(f"step response: need >= 10 samples of t, pwm and pressure of equal length, got "
                             f"{t.size}, {u.size}, {y.size}")
    for fld in fields:
        if not hasattr(params0, fld) or not getattr(params0, fld) > 0:
            raise FieldevalError(f"step response: {fld!r} is not a positive BoomParams field")
    dt_ns = int(round(dt_s * NS))
    grid = np.arange(t[0], t[-1] + 1, dt_ns, dtype=np.int64)
    idx = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, t.size - 1)
    u_grid = u[idx]
    a_open = valve_opening(grid, valves, params0)
    # compare at the measurement instants (nearest grid step at or before each sample)
    at = np.clip(np.searchsorted(grid, t, side="right") - 1, 0, grid.size - 1)
    x0 = np.log([getattr(params0, f) for f in fields])

    def model(x):
        prm = replace(params0, **{f: float(math.exp(v)) for f, v in zip(fields, x)})
        sim = simulate(a_open, prm, dt_s, pwm=u_grid, noise=False, initial=initial)
        return sim["pressure_meas_pa"][at]

    scale = max(float(np.std(y)), 1.0)
    res = least_squares(lambda x: (model(x) - y) / scale, x0, method="lm", xtol=1e-10, ftol=1e-10)
    fitted = {f: float(math.exp(v)) for f, v in zip(fields, res.x)}
    yhat = model(res.x)
    dof = max(y.size - len(fields), 1)
    s2 = float(np.sum(res.fun ** 2)) / dof
    try:
        cov = np.linalg.inv(res.jac.T @ res.jac) * s2
        se_log = np.sqrt(np.diag(cov))
        se = {f: fitted[f] * float(s) for f, s in zip(fields, se_log)}   # delta method
    except np.linalg.LinAlgError:
        se = {f: float("nan") for f in fields}
    report = {"fitted": fitted, "stderr": se, "r2": _r2(y, yhat),
              "rmse_pa": float(np.sqrt(np.mean((yhat - y) ** 2))), "nfev": int(res.nfev)}
    return replace(params0, **fitted), report


def fit_fopdt(t_s, y, du: float) -> dict:
    """First order plus dead time: y = y0 + K du (1 - exp(-(t - L)/T)) for t >= L (t from the step).

    Returns gain (y units per input unit), dead_time_s, time_constant_s, y0, r2.
    """
    from scipy.optimize import least_squares

    t = np.asarray(t_s, float)
    y = np.asarray(y, float)
    if t.size < 5 or t.size != y.size or du == 0:
        raise FieldevalError("FOPDT fit: need >= 5 samples of t and y of equal length and a non-zero step")
    y0 = float(y[: max(1, t.size // 50)].mean())
    yf = float(y[-max(1, t.size // 20):].mean())
    k0 = (yf - y0) / du
    # initial guesses: L at 5 % of the rise, T from 63 %
    frac = (y - y0) / (yf - y0) if yf != y0 else np.zeros_like(y)
    l0 = float(t[np.argmax(frac > 0.05)]) if np.any(frac > 0.05) else t[1]
    t63 = float(t[np.argmax(frac > 0.632)]) if np.any(frac > 0.632) else t[-1]
    T0 = max(t63 - l0, (t[1] - t[0]))

    def f(x):
        k, dead_s, tc, b = x
        z = np.clip(t - dead_s, 0.0, None)
        return b + k * du * (1 - np.exp(-z / tc)) - y

    res = least_squares(f, [k0, max(l0, 1e-6), T0, y0],
                        bounds=([-np.inf, 0.0, 1e-9, -np.inf], [np.inf, t[-1], np.inf, np.inf]))
    k, dead_s, tc, b = res.x
    return {"gain": float(k), "dead_time_s": float(dead_s), "time_constant_s": float(tc), "y0": float(b),
            "r2": _r2(y, res.fun + y)}
