"""Solenoid valve response time (Zhou et al. 2021, "Solenoid valve response time analysis",
Eq 4-5, Fig 2): per-pulse opening/closing times from a pulse-experiment log, the Box-Behnken
design, the second-order response-surface fit and its minimum over the tested box (which may
lie on the box's faces: factors at a bound of their tested range).

Fig 2: t1 control signal starts, t2 the pressure near the nozzle reaches P_a (valve about
fully open), t3 control signal ends, t4 the pressure falls to P_b (valve about closed);
Y1 = t2 - t1, Y2 = t4 - t3, Y = Y1 + Y2. By default P_a and P_b are 90 % and 10 % of the way
from the pressure before the pulse to the plateau while open (absolute values may be given).

Eq 4: Y = b0 + sum_i b_i X_i + sum_i b_ii X_i^2 + sum_{i<j} b_ij X_i X_j over X1 = drive
voltage (V), X2 = initial pulse width (ms), X3 = holding duty cycle (%), in raw units as Eq 5
prints them. Coefficient keys: b0, b1, b2, b3, b11, b22, b33, b12, b13, b23.

Zhou reports a minimum of 69.9 ms at 12 V, 15 ms, 5 %; the printed (rounded) coefficients of
Eq 5 give 71.8 ms there, which is what a fit to data generated from Eq 5 returns.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import FieldevalError

FACTORS = ("voltage_v", "initial_pulse_ms", "hold_duty_pct")
CSV_COLUMNS = (*FACTORS, "y1_ms", "y2_ms")
TERMS = ("b0", "b1", "b2", "b3", "b11", "b22", "b33", "b12", "b13", "b23")
#: Zhou et al. 2021 Eq 5 (total response time Y in ms).
ZHOU_EQ5 = {"b0": 93.068, "b1": -6.573, "b2": 0.090, "b3": 4.287, "b11": 0.287, "b12": 0.007,
            "b13": -0.086, "b22": -0.002, "b23": -0.003, "b33": -0.077}
#: The tested ranges: 10-14 V, 15-60 ms, 5-25 %.
ZHOU_BOX = {"voltage_v": (10.0, 14.0), "initial_pulse_ms": (15.0, 60.0), "hold_duty_pct": (5.0, 25.0)}

TOPIC_VALVES = "/valves/command"
TOPIC_PRESSURE = "/boom/pressure"
TOPIC_TRIAL = "/valve_bench/trial"
MIN_PRESSURE_RATE_HZ = 1000.0


# --------------------------------------------------------------------------- the model

def design_matrix(x) -> np.ndarray:
    """Columns of Eq 4 in TERMS order for factor rows x (n, 3)."""
    x = np.atleast_2d(np.asarray(x, float))
    if x.shape[1] != 3:
        raise FieldevalError(f"response surface: need 3 factors per row, got {x.shape[1]}")
    x1, x2, x3 = x.T
    return np.column_stack([np.ones(len(x)), x1, x2, x3, x1 * x1, x2 * x2, x3 * x3, x1 * x2, x1 * x3, x2 * x3])


def predict(coefficients: dict, x) -> np.ndarray:
    """Eq 4 evaluated at factor rows x (n, 3) -> (n,)."""
    b = np.array([coefficients[k] for k in TERMS], float)
    return design_matrix(x) @ b


def _quadratic_form(coefficients: dict) -> tuple[float, np.ndarray, np.ndarray]:
    """Y = c + g.x + x^T H x / 2."""
    c = coefficients
    g = np.array([c["b1"], c["b2"], c["b3"]], float)
    h = np.array([[2 * c["b11"], c["b12"], c["b13"]],
                  [c["b12"], 2 * c["b22"], c["b23"]],
                  [c["b13"], c["b23"], 2 * c["b33"]]], float)
    return float(c["b0"]), g, h


def minimize_in_box(coefficients: dict, lo, hi) -> tuple[np.ndarray, float]:
    """Global minimum of the quadratic Eq 4 over the box [lo, hi] (exact).

    Every minimum is a KKT point: some factors at a bound, the others where the gradient in
    their directions vanishes. All 3^3 choices (lower, upper, free per factor) are solved
    and the feasible point with the smallest Y is returned.
    """
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    if np.any(hi < lo):
        raise FieldevalError(f"response surface: empty box lo={lo.tolist()} hi={hi.tolist()}")
    _, g, h = _quadratic_form(coefficients)
    best_x, best_y = None, math.inf
    tol = 1e-9 * np.maximum(1.0, hi - lo)
    for choice in itertools.product((0, 1, 2), repeat=3):   # 0 lower, 1 upper, 2 free
        x = np.where(np.array(choice) == 0, lo, hi).astype(float)
        free = np.array([c == 2 for c in choice])
        if free.any():
            fixed = ~free
            rhs = -(g[free] + h[np.ix_(free, fixed)] @ x[fixed])
            sol, *_ = np.linalg.lstsq(h[np.ix_(free, free)], rhs, rcond=None)
            if not np.allclose(h[np.ix_(free, free)] @ sol, rhs, atol=1e-9 * max(1.0, np.abs(rhs).max())):
                continue                                    # no stationary point on this face
            x[free] = sol
            if np.any(x < lo - tol) or np.any(x > hi + tol):
                continue
            x = np.clip(x, lo, hi)
        y = float(predict(coefficients, x[None, :])[0])
        if y < best_y - 1e-12:
            best_x, best_y = x, y
    return best_x, best_y


def box_behnken(bounds: dict | None = None, center_points: int = 3, replicates: int = 1) -> pd.DataFrame:
    """Three-factor Box-Behnken design in raw units: the 12 edge midpoints (two factors at
    +-1, the third at 0) per replicate, plus ``center_points`` centre runs (Zhou: 3)."""
    bounds = bounds or ZHOU_BOX
    lo = np.array([bounds[f][0] for f in FACTORS], float)
    hi = np.array([bounds[f][1] for f in FACTORS], float)
    coded = []
    for _ in range(max(1, int(replicates))):
        for i, j in ((0, 1), (0, 2), (1, 2)):
            for a, b in itertools.product((-1, 1), repeat=2):
                row = [0, 0, 0]
                row[i], row[j] = a, b
                coded.append(row)
    coded += [[0, 0, 0]] * int(center_points)
    x = (lo + hi) / 2 + np.asarray(coded, float) * (hi - lo) / 2
    return pd.DataFrame(x, columns=list(FACTORS))


# --------------------------------------------------------------------------- the fit

def _check_trials(df: pd.DataFrame, source: str) -> pd.DataFrame:
    missing = [c for c in CSV_COLUMNS if c not in df.columns]
    if missing:
        raise FieldevalError(f"{source}: missing columns {missing}; expected {', '.join(CSV_COLUMNS)} "
                             "(one row per trial)")
    out = df[list(CSV_COLUMNS)].apply(pd.to_numeric, errors="coerce")
    bad = out.isna().any(axis=1)
    if bad.any():
        j = int(np.flatnonzero(bad.to_numpy())[0])
        cols = [c for c in CSV_COLUMNS if pd.isna(out.iloc[j][c])]
        raise FieldevalError(f"{source}: row {j + 1} has missing or non-numeric {', '.join(cols)}")
    return out


def fit_rsm(df: pd.DataFrame, source: str = "valve trials") -> dict:
    """Least-squares fit of Eq 4 to the total response Y = y1_ms + y2_ms of each trial, plus
    separate fits of Y1 and Y2, and the minimum of Y inside the tested box.

    Returns coefficients (of Y), r2, r2_adj, rmse_ms, n_trials, levels, bounds,
    optimum {voltage_v, initial_pulse_ms, hold_duty_pct, y_ms, y1_ms, y2_ms} and
    models {y_ms, y1_ms, y2_ms: {coefficients, r2}}.
    FieldevalError: missing columns, a factor with fewer than 3 distinct levels, a design
    that does not determine all 10 terms, fewer than 11 trials.
    """
    d = _check_trials(df, source)
    x = d[list(FACTORS)].to_numpy(float)
    levels = {}
    for j, f in enumerate(FACTORS):
        lv = np.unique(np.round(x[:, j], 9))
        levels[f] = lv.tolist()
        if lv.size < 3:
            raise FieldevalError(f"{source}: {f} has {lv.size} distinct level(s) {lv.tolist()}; the second-order "
                                 "model (Zhou Eq 4) needs at least 3 levels per factor (e.g. a Box-Behnken design)")
    n = len(d)
    a = design_matrix(x)
    scale = np.abs(a).max(axis=0)
    rank = int(np.linalg.matrix_rank(a / scale))
    if rank < len(TERMS):
        raise FieldevalError(f"{source}: the {n} trials determine only {rank} of the {len(TERMS)} terms of Eq 4; "
                             "use a design such as Box-Behnken (every pair of factors varied together)")
    if n <= len(TERMS):
        raise FieldevalError(f"{source}: {n} trials for {len(TERMS)} coefficients leave no residual degree "
                             "of freedom; need at least 11 (Box-Behnken: 15)")
    models = {}
    for name, y in (("y_ms", d["y1_ms"].to_numpy() + d["y2_ms"].to_numpy()),
                    ("y1_ms", d["y1_ms"].to_numpy(float)), ("y2_ms", d["y2_ms"].to_numpy(float))):
        sol, *_ = np.linalg.lstsq(a / scale, y, rcond=None)
        b = sol / scale
        yhat = a @ b
        ss_res = float(np.sum((y - yhat) ** 2))
        ss_tot = float(np.sum((y - y.mean()) ** 2))
        r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0
        models[name] = {"coefficients": {k: float(v) for k, v in zip(TERMS, b)}, "r2": r2,
                        "rmse_ms": math.sqrt(ss_res / n),
                        "r2_adj": 1.0 - (1.0 - r2) * (n - 1) / (n - len(TERMS))}
    lo = x.min(axis=0)
    hi = x.max(axis=0)
    xo, yo = minimize_in_box(models["y_ms"]["coefficients"], lo, hi)
    opt = {f: float(v) for f, v in zip(FACTORS, xo)}
    opt["y_ms"] = yo
    opt["y1_ms"] = float(predict(models["y1_ms"]["coefficients"], xo[None, :])[0])
    opt["y2_ms"] = float(predict(models["y2_ms"]["coefficients"], xo[None, :])[0])
    m = models["y_ms"]
    return {"coefficients": m["coefficients"], "r2": m["r2"], "r2_adj": m["r2_adj"], "rmse_ms": m["rmse_ms"],
            "n_trials": n, "levels": levels,
            "bounds": {f: [float(a), float(b)] for f, a, b in zip(FACTORS, lo, hi)},
            "optimum": opt, "models": models}


#: A fitted opening or closing time outside [0, this] (s) is no solenoid valve's.
MAX_RESPONSE_S = 1.0


def _finite_number(value, what: str, source: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise FieldevalError(f"{source}: {what} = {value!r}, expected a finite number")
    return float(value)


def timing_from_fit(fit: dict, voltage_v: float | None = None, initial_pulse_ms: float | None = None,
                    hold_duty_pct: float | None = None, *, source: str = "valve fit") -> dict:
    """Y1 and Y2 (s) for the timing stage (``valve_open_s``, ``valve_close_s``) from the Y1/Y2
    surfaces of ``fit_rsm`` (Eq 4): at the given drive settings, by default at the fitted
    optimum. A non-finite coefficient or factor, or a Y1 / Y2 outside [0, MAX_RESPONSE_S],
    is a FieldevalError naming ``source`` and the value."""
    given = {"voltage_v": voltage_v, "initial_pulse_ms": initial_pulse_ms, "hold_duty_pct": hold_duty_pct}
    x = np.array([[_finite_number(fit["optimum"][f], f"optimum.{f}", source) if given[f] is None
                   else _finite_number(float(given[f]), f, source) for f in FACTORS]])
    out = {}
    for model, key in (("y1_ms", "valve_open_s"), ("y2_ms", "valve_close_s")):
        coef = fit["models"][model]["coefficients"]
        for term in TERMS:
            _finite_number(coef[term], f"models.{model}.coefficients.{term}", source)
        y_s = float(predict(coef, x)[0]) / 1000.0
        if not (math.isfinite(y_s) and 0.0 <= y_s <= MAX_RESPONSE_S):
            raise FieldevalError(f"{source}: the fit gives {model[:2].upper()} = {y_s:.6g} s at "
                                 f"{dict(zip(FACTORS, x[0].tolist()))}; expected a response time in "
                                 f"[0, {MAX_RESPONSE_S:g}] s")
        out[key] = y_s
    return {**out, **{f: float(v) for f, v in zip(FACTORS, x[0])}}


# --------------------------------------------------------------------------- pulses

def _crossing(t: np.ndarray, p: np.ndarray, level: float, rising: bool) -> float:
    """Interpolated time of the first sample at/over (rising) or at/under the level; NaN if none."""
    hit = np.flatnonzero(p >= level) if rising else np.flatnonzero(p <= level)
    if hit.size == 0:
        return math.nan
    j = int(hit[0])
    if j == 0:
        return float(t[0])
    p0, p1 = p[j - 1], p[j]
    return float(t[j - 1] + (level - p0) / (p1 - p0) * (t[j] - t[j - 1])) if p1 != p0 else float(t[j])


def extract_pulses(command: pd.DataFrame, pressure: pd.DataFrame, *, p_a_pa: float | None = None,
                   p_b_pa: float | None = None, open_fraction: float = 0.9, close_fraction: float = 0.1,
                   baseline_s: float = 0.05) -> pd.DataFrame:
    """Per pulse of the control signal, Zhou Fig 2's t1..t4 and Y1 = t2 - t1, Y2 = t4 - t3 (ms).

    command: [t_ns, open] (the valve's commanded state at each command); pressure: [t_ns,
    pressure_pa] near the nozzle. Baseline = median pressure over ``baseline_s`` before t1
    (within the preceding off time), plateau = median over the second half of the pulse;
    P_a / P_b default to ``open_fraction`` / ``close_fraction`` of the way from baseline to
    plateau. A pulse without a crossing gets NaN times (``valid`` False).
    """
    for name, df, cols in (("command", command, ("t_ns", "open")), ("pressure", pressure, ("t_ns", "pressure_pa"))):
        missing = [c for c in cols if c not in df.columns]
        if missing:
            raise FieldevalError(f"extract pulses: the {name} table lacks {missing}")
    if len(pressure) == 0:
        raise FieldevalError("extract pulses: no pressure samples")
    if not (0 < close_fraction < open_fraction < 1):
        raise FieldevalError(f"extract pulses: need 0 < close_fraction < open_fraction < 1, got "
                             f"{close_fraction}, {open_fraction}")
    c = command.sort_values("t_ns", kind="stable")
    tc = c["t_ns"].to_numpy(np.int64)
    sc = c["open"].to_numpy(bool)
    prev = np.concatenate([[False], sc[:-1]])
    rises = tc[sc & ~prev]
    falls = tc[~sc & prev]
    ps = pressure.sort_values("t_ns", kind="stable")
    tp = ps["t_ns"].to_numpy(np.int64)
    pp = ps["pressure_pa"].to_numpy(float)
    rows = []
    last_t4_window = int(tp[0])
    for t1 in rises:
        later = falls[falls > t1]
        if later.size == 0:
            break                                   # pulse still open at the end of the log
        t3 = int(later[0])
        nxt = rises[rises > t3]
        t_next = int(nxt[0]) if nxt.size else int(tp[-1]) + 1
        b0 = max(int(t1) - int(baseline_s * 1e9), last_t4_window)
        base = pp[(tp >= b0) & (tp < t1)]
        plat = pp[(tp >= t1 + (t3 - t1) // 2) & (tp < t3)]
        row = {"t1_ns": int(t1), "t3_ns": t3}
        if base.size == 0 or plat.size == 0:
            row.update({"valid": False, "reason": "no pressure samples before or during the pulse"})
            rows.append(row)
            last_t4_window = (t3 + t_next) // 2
            continue
        p_closed, p_open = float(np.median(base)), float(np.median(plat))
        pa = p_closed + open_fraction * (p_open - p_closed) if p_a_pa is None else float(p_a_pa)
        pb = p_closed + close_fraction * (p_open - p_closed) if p_b_pa is None else float(p_b_pa)
        on = (tp >= t1) & (tp <= t3)
        off = (tp >= t3) & (tp < t_next)
        t2 = _crossing(tp[on].astype(float), pp[on], pa, True) if on.any() else math.nan
        t4 = _crossing(tp[off].astype(float), pp[off], pb, False) if off.any() else math.nan
        ok = math.isfinite(t2) and math.isfinite(t4) and p_open > p_closed
        row.update({"t2_ns": t2, "t4_ns": t4, "y1_ms": (t2 - t1) / 1e6, "y2_ms": (t4 - t3) / 1e6,
                    "p_closed_pa": p_closed, "p_open_pa": p_open, "p_a_pa": pa, "p_b_pa": pb,
                    "valid": bool(ok), "reason": "" if ok else "pressure did not cross P_a or P_b"})
        rows.append(row)
        # the next pulse's baseline starts once this one has closed
        last_t4_window = int(t4) if math.isfinite(t4) else (t3 + t_next) // 2
    cols = ["t1_ns", "t2_ns", "t3_ns", "t4_ns", "y1_ms", "y2_ms", "p_closed_pa", "p_open_pa", "p_a_pa",
            "p_b_pa", "valid", "reason"]
    return pd.DataFrame(rows, columns=cols)


# --------------------------------------------------------------------------- logs and CSVs

def _stamp_ns(msg, log_time_ns: int) -> int:
    h = getattr(msg, "header", None)
    if h is not None:
        return int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec)
    return int(log_time_ns)


def read_bench_log(path: str | Path, *, pressure_topic: str = TOPIC_PRESSURE, valve_topic: str = TOPIC_VALVES,
                   trial_topic: str = TOPIC_TRIAL,
                   valve_index: int = 0) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """(command [t_ns, open], pressure [t_ns, pressure_pa], trials [t_ns, trial, factors...]) of a
    valve pulse-experiment MCAP log (``fieldeval valve simulate-bench`` writes one)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = Path(path)
    if not path.is_file():
        raise FieldevalError(f"{path}: no such file")
    cmd, prs, trials = [], [], []
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _schema, channel, message, msg in reader.iter_decoded_messages(
                    topics=[pressure_topic, valve_topic, trial_topic], log_time_order=True):
                if channel.topic == pressure_topic:
                    prs.append((_stamp_ns(msg, message.log_time), float(msg.fluid_pressure)))
                elif channel.topic == valve_topic:
                    states = list(msg.open)
                    if valve_index >= len(states):
                        raise FieldevalError(f"{path}: {valve_topic} at log time {message.log_time} has "
                                             f"{len(states)} valve(s); valve index {valve_index} requested")
                    cmd.append((_stamp_ns(msg, message.log_time), bool(states[valve_index])))
                else:
                    try:
                        d = json.loads(msg.data)
                        trials.append((int(message.log_time), int(d.get("trial", len(trials))),
                                       *(float(d[k]) for k in FACTORS)))
                    except (ValueError, KeyError, TypeError) as exc:
                        raise FieldevalError(f"{path}: {trial_topic} at log time {message.log_time}: expected JSON "
                                             f"with {', '.join(FACTORS)} ({exc})") from None
    except FieldevalError:
        raise
    except Exception as exc:                  # McapError, struct.error, zstd errors, decode errors ...
        raise FieldevalError(f"{path}: cannot read as MCAP ({type(exc).__name__}: {exc})") from None
    if not prs:
        raise FieldevalError(f"{path}: no messages on the pressure topic {pressure_topic} "
                             "(sensor_msgs/msg/FluidPressure near the nozzle, >= 1 kHz)")
    if not cmd:
        raise FieldevalError(f"{path}: no messages on the valve topic {valve_topic} (fieldeval_msgs/msg/ValveCommand)")
    if not trials:
        raise FieldevalError(f"{path}: no messages on the trial topic {trial_topic} (std_msgs/msg/String, JSON "
                             f"with {', '.join(FACTORS)})")
    pressure = pd.DataFrame(prs, columns=["t_ns", "pressure_pa"]).sort_values("t_ns", kind="stable")
    dt = np.diff(pressure["t_ns"].to_numpy(np.int64))
    dt = dt[dt > 0]
    rate = 1e9 / float(np.median(dt)) if dt.size else 0.0
    if rate < 0.99 * MIN_PRESSURE_RATE_HZ:
        raise FieldevalError(f"{path}: {pressure_topic} is sampled at {rate:.0f} Hz; the valve response times need "
                             f">= {MIN_PRESSURE_RATE_HZ:.0f} Hz (Zhou Fig 2)")
    return (pd.DataFrame(cmd, columns=["t_ns", "open"]), pressure.reset_index(drop=True),
            pd.DataFrame(trials, columns=["t_ns", "trial", *FACTORS]))


def trials_from_log(path: str | Path, **kw) -> pd.DataFrame:
    """One row per trial of a pulse-experiment log: the factors and the mean Y1, Y2 of its valid
    pulses (columns of the CSV format plus trial and n_pulses)."""
    pulse_kw = {k: kw.pop(k) for k in ("p_a_pa", "p_b_pa", "open_fraction", "close_fraction") if k in kw}
    cmd, pressure, trials = read_bench_log(path, **kw)
    pulses = extract_pulses(cmd, pressure, **pulse_kw)
    if pulses.empty:
        raise FieldevalError(f"{path}: no complete valve pulse (open then close command) in the log")
    tt = trials["t_ns"].to_numpy(np.int64)
    idx = np.searchsorted(tt, pulses["t1_ns"].to_numpy(np.int64), side="right") - 1
    pulses = pulses.assign(trial_row=idx)
    pulses = pulses[(pulses["trial_row"] >= 0) & pulses["valid"]]
    rows = []
    for j, tr in trials.iterrows():
        p = pulses[pulses["trial_row"] == j]
        if p.empty:
            raise FieldevalError(f"{path}: trial {int(tr['trial'])} (log time {int(tr['t_ns'])}) has no valid pulse")
        rows.append({"trial": int(tr["trial"]), **{f: float(tr[f]) for f in FACTORS},
                     "y1_ms": float(p["y1_ms"].mean()), "y2_ms": float(p["y2_ms"].mean()), "n_pulses": int(len(p))})
    return pd.DataFrame(rows)


def load_trials(path: str | Path) -> pd.DataFrame:
    """Trials from a ``.csv`` (columns voltage_v, initial_pulse_ms, hold_duty_pct, y1_ms, y2_ms) or
    an ``.mcap`` pulse-experiment log."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        if not path.is_file():
            raise FieldevalError(f"{path}: no such file")
        try:
            df = pd.read_csv(path)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
            raise FieldevalError(f"{path}: not a readable CSV ({exc})") from None
        return _check_trials(df, str(path))
    if suffix == ".mcap":
        return trials_from_log(path)
    raise FieldevalError(f"{path}: expected a .csv of trials or an .mcap pulse-experiment log")
