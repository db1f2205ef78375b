"""Replay of the boom pressure from a log: (a) evaluate the recorded pressure trace, (b)
re-simulate the boom under the recorded valve sequence with either controller, and the
``control`` section of metrics.json; sprayed volume from the hydraulics.

Tables (pandas): pressure ``[t_ns, pressure_pa]`` (the sensor, >= 100 Hz), valves
``[t_ns, open_0 .. open_{N-1}]`` (one row per command, booleans, as on ``/valves/command``).

Evaluation (Nasir et al. 2023, Tables 6-7, Fig 12-13): the pressure is resampled to a uniform
grid at its median rate and low-pass filtered (zero-phase Butterworth) *separately between
valve events* so that the filter does not smear a switching transient into the time before
it; SNR = filtered against residual. Indices use the error e = P_ref - P_filtered in psi and
time in s (Table 6 prints much larger numbers with unstated units; see experiments.py).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from ..units import NS, PA_PER_PSI
from .boom import BoomParams, open_count, valve_columns, valve_opening
from .control import CONTROLLERS, make_controller
from .indices import error_indices, lowpass_segments, settle_time, snr_db, step_metrics
from .simulate import simulate

#: Evaluation filter: zero-phase first-order Butterworth (its step response does not ring,
#: so it adds no overshoot of its own) at 10 Hz.
EVAL_CUTOFF_HZ = 10.0
EVAL_ORDER = 1
SETTLING_BAND = 0.02
#: Settled = inside the band for at least this long (a later noise spike does not un-settle).
SETTLING_HOLD_S = 0.2
#: A trace that starts below this fraction of P_ref begins with a start-up step (Table 7).
STARTUP_FRACTION = 0.5
#: Most points of a uniform time grid (the resampled pressure, a re-simulation): 10 M, about
#: 2.8 h at 1 kHz. Spans come from the log's cleaned signals (fieldeval.logs.signals), so this
#: only stops a span that no log of a sprayer has (an unchecked stamp far in the future)
#: with one line instead of an allocation of gigabytes.
MAX_GRID_POINTS = 10_000_000


def grid_points(t0_ns: int, t1_ns: int, dt_ns: int, what: str) -> int:
    """Number of points of the grid ``t0, t0 + dt, ... < t1`` (dt > 0); FieldevalError
    (one line) beyond :data:`MAX_GRID_POINTS`."""
    n = max(0, -(-(int(t1_ns) - int(t0_ns)) // int(dt_ns)))
    if n > MAX_GRID_POINTS:
        raise FieldevalError(f"{what}: {(t1_ns - t0_ns) / NS:.6g} s at steps of {dt_ns / NS:.6g} s is {n} "
                             f"points, more than the {MAX_GRID_POINTS} a replay grid may have (a stamp far "
                             "outside the log, or a rate no sensor has)")
    return n


def _pressure_grid(pressure: pd.DataFrame, what: str = "pressure") -> tuple[np.ndarray, np.ndarray, float]:
    if pressure is None or len(pressure) == 0:
        raise FieldevalError(f"{what}: no pressure samples (the log has no pressure topic, e.g. /boom/pressure)")
    missing = [c for c in ("t_ns", "pressure_pa") if c not in pressure.columns]
    if missing:
        raise FieldevalError(f"{what}: the pressure table lacks columns {missing} (has {list(pressure.columns)})")
    df = pressure.sort_values("t_ns", kind="stable")
    t = df["t_ns"].to_numpy(np.int64)
    p = df["pressure_pa"].to_numpy(float)
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, p = t[keep], p[keep]
    if t.size < 10:
        raise FieldevalError(f"{what}: only {t.size} distinct pressure samples; need at least 10")
    if not np.all(np.isfinite(p)):
        raise FieldevalError(f"{what}: pressure has non-finite values (first at t_ns={int(t[~np.isfinite(p)][0])})")
    dt_ns = int(np.median(np.diff(t)))
    fs = NS / dt_ns
    grid_points(int(t[0]), int(t[-1]) + 1, dt_ns, what)
    grid = np.arange(t[0], t[-1] + 1, dt_ns, dtype=np.int64)
    return grid, np.interp(grid.astype(float), t.astype(float), p), fs


def valve_events(valves: pd.DataFrame | None) -> list[dict]:
    """Times at which the commanded valve state changes: t_ns, n_open_before, n_open_after, opened, closed."""
    if valves is None or len(valves) == 0:
        return []
    cols = valve_columns(valves)
    v = valves.sort_values("t_ns", kind="stable")
    st = v[cols].to_numpy(bool)
    t = v["t_ns"].to_numpy(np.int64)
    before, after = st[:-1], st[1:]
    rows = np.flatnonzero(np.any(before != after, axis=1))
    n_before, n_after = before.sum(axis=1)[rows].tolist(), after.sum(axis=1)[rows].tolist()
    opened, closed = (after & ~before)[rows].tolist(), (~after & before)[rows].tolist()
    return [{"t_ns": tj, "n_open_before": nb, "n_open_after": na,
             "opened": [i for i, o in enumerate(op) if o], "closed": [i for i, c in enumerate(cl) if c]}
            for tj, nb, na, op, cl in zip(t[1:][rows].tolist(), n_before, n_after, opened, closed)]


def _segment_filter(p: np.ndarray, bounds: list[int], fs: float, cutoff_hz: float, order: int) -> np.ndarray:
    # mirrored ends: a valve event's effect starts after the valve latency, so the pressure
    # is flat at the segment ends, and mirroring does not amplify the end samples' noise
    return lowpass_segments(p, bounds, fs, cutoff_hz, order=order, padtype="even")


def evaluate_pressure(pressure: pd.DataFrame, valves: pd.DataFrame | None, p_ref_pa: float, *,
                      cutoff_hz: float = EVAL_CUTOFF_HZ, order: int = EVAL_ORDER,
                      settling_band: float = SETTLING_BAND, settling_hold_s: float = SETTLING_HOLD_S) -> dict:
    """Indices of a pressure trace against the reference ``p_ref_pa``, overall and per valve event.

    overall: ISE, IAE, ITSE, ITAE (e in psi, t in s from the first sample) and, when the trace
    starts below half the reference (a start-up, as in Nasir Fig 12), rise time, settling time
    and % overshoot of that step up to the first valve event (Table 7).
    events: per valve-state change, the indices over the time to the next event (t from the
    event), the peak deviation (psi and % of P_ref) and the recovery time into the +-2 % band.
    Settling and recovery: the first entry into the band that holds for ``settling_hold_s``.
    Also the filtered-pressure SNR in dB (signal = variation of the filtered pressure; and
    with its mean, ``snr_db_with_mean``).
    """
    if not p_ref_pa > 0:
        raise FieldevalError(f"evaluate pressure: reference pressure must be positive, got {p_ref_pa} Pa")
    grid, p, fs = _pressure_grid(pressure, "evaluate pressure")
    if not (0 < cutoff_hz < fs / 2):
        raise FieldevalError(f"evaluate pressure: filter cutoff {cutoff_hz} Hz needs a pressure rate above "
                             f"{2 * cutoff_hz:g} Hz; the log's pressure is sampled at {fs:.1f} Hz")
    events = [e for e in valve_events(valves) if grid[0] < e["t_ns"] <= grid[-1]]
    bounds = [0] + [int(np.searchsorted(grid, e["t_ns"], side="left")) for e in events] + [grid.size]
    bounds = sorted(set(bounds))
    pf = _segment_filter(p, bounds, fs, cutoff_hz, order)
    t_s = (grid - grid[0]) / NS
    e_psi = (p_ref_pa - pf) / PA_PER_PSI
    overall = error_indices(t_s, e_psi)
    overall.update({"rise_time_s": math.nan, "settling_time_s": math.nan, "overshoot_pct": math.nan,
                    "startup": False})
    if pf[0] < STARTUP_FRACTION * p_ref_pa:
        end = bounds[1] if len(bounds) > 2 else grid.size
        sm = step_metrics(t_s[:end], pf[:end] / PA_PER_PSI, y_final=p_ref_pa / PA_PER_PSI,
                          y_initial=float(pf[0]) / PA_PER_PSI, settling_band=settling_band,
                          hold_s=settling_hold_s)
        overall.update({"rise_time_s": sm["rise_time_s"], "settling_time_s": sm["settling_time_s"],
                        "overshoot_pct": sm["overshoot_pct"], "startup": True})
    ev_out = _event_rows(events, grid, t_s, pf, e_psi, p_ref_pa, settling_band, settling_hold_s)
    return {
        "p_ref_pa": float(p_ref_pa), "p_ref_psi": float(p_ref_pa / PA_PER_PSI),
        "units": {"error": "psi", "time": "s"},
        "sample_rate_hz": float(fs), "duration_s": float(t_s[-1]),
        "filter": {"type": "butterworth", "order": int(order), "cutoff_hz": float(cutoff_hz), "zero_phase": True,
                   "segments": "between valve events", "padding": "even"},
        "snr_db": snr_db(p, pf), "snr_db_with_mean": snr_db(p, pf, include_mean=True),
        "mean_pressure_psi": float(np.mean(pf) / PA_PER_PSI),
        "overall": overall, "events": ev_out,
    }


def _event_rows(events: list[dict], grid: np.ndarray, t_s: np.ndarray, pf: np.ndarray, e_psi: np.ndarray,
                p_ref_pa: float, settling_band: float, settling_hold_s: float) -> list[dict]:
    """The per-event part of ``evaluate_pressure``: each event's stretch of the grid up to the
    next event (events whose stretch has under 2 samples are left out), its ``error_indices``
    (t from the event), peak deviation and recovery time. The trapezoid sums of all stretches
    at once (``np.add.reduceat``: summed left to right, where ``error_indices``' ``np.sum`` sums
    pairwise, so the indices agree with it to ~1e-15 relative, not bit for bit)."""
    if not events:
        return []
    a = np.searchsorted(grid, np.array([ev["t_ns"] for ev in events], np.int64), side="left")
    b = np.append(a[1:], grid.size)
    keep = np.flatnonzero(b - a >= 2)
    if keep.size == 0:
        return []
    a, b = a[keep], b[keep]
    n = b - a
    first = np.cumsum(n) - n                              # where each stretch starts in the concatenation
    seg = np.repeat(np.arange(keep.size), n)
    idx = np.arange(seg.size) - first[seg] + a[seg]       # grid index of each concatenated sample
    ts = t_s[idx] - t_s[a[seg]]
    e = e_psi[idx]
    dev = pf[idx] - p_ref_pa
    dt = np.diff(ts)
    pair = np.delete(np.arange(seg.size - 1), first[1:] - 1)   # (j, j + 1) inside one stretch
    starts = first - np.arange(keep.size)                 # each stretch's first pair among ``pair``
    sums = {}
    for name, y in (("ISE", e * e), ("IAE", np.abs(e)), ("ITSE", ts * (e * e)), ("ITAE", ts * np.abs(e))):
        sums[name] = np.add.reduceat((0.5 * (y[1:] + y[:-1]) * dt)[pair], starts).tolist()
    absdev = np.abs(dev)
    peak_abs = np.maximum.reduceat(absdev, first)
    j = np.minimum.reduceat(np.where(absdev == peak_abs[seg], np.arange(seg.size), seg.size), first)
    ends = first + n
    out = []
    for r, k in enumerate(keep.tolist()):
        lo, hi, jj = int(first[r]), int(ends[r]), int(j[r])
        row = dict(events[k])
        row.update({name: float(v[r]) for name, v in sums.items()})
        row.update({"duration_s": float(ts[hi - 1]), "peak_deviation_psi": float(dev[jj] / PA_PER_PSI),
                    "peak_deviation_pct": float(100 * dev[jj] / p_ref_pa), "peak_time_s": float(ts[jj]),
                    "recovery_time_s": settle_time(ts[lo:hi], dev[lo:hi], settling_band * p_ref_pa, settling_hold_s)})
        out.append(row)
    return out


def resimulate(valves: pd.DataFrame, controller: str, p_ref_pa: float, params: BoomParams | None = None,
               dt_s: float = 0.001, *, t_start_ns: int | None = None, t_end_ns: int | None = None,
               initial: str = "steady", seed: int = 0, noise: bool = True, **controller_kw) -> pd.DataFrame:
    """The boom re-simulated under the recorded valve sequence with ``controller``
    (``cascaded`` = Eq 10, ``df_cascaded`` = Eq 11).

    Time span: ``t_start_ns`` (default: the first valve command) to ``t_end_ns`` (default: 2 s
    after the last). ``initial``: ``steady`` (the boom at P_ref with the first valve state)
    or ``rest``. ``controller_kw``: ``make_controller`` options (gains, rate_hz, ...).
    Columns: t_ns, pressure_pa (the true boom pressure), pressure_meas_pa (the simulated
    sensor), pwm, flow_lpm_0 .. flow_lpm_{N-1}.
    """
    params = params or BoomParams()
    if valves is None or len(valves) == 0:
        raise FieldevalError("resimulate: the valve table is empty (no /valves/command messages)")
    cols = valve_columns(valves)
    if len(cols) != params.n_nozzles:
        raise FieldevalError(f"resimulate: the valve commands have {len(cols)} nozzles but the boom model has "
                             f"{params.n_nozzles}; pass params=boom.params_for_rig(...) for this boom")
    cfg = make_controller(controller, params, p_ref_pa, **controller_kw)
    t0 = int(valves["t_ns"].min()) if t_start_ns is None else int(t_start_ns)
    t1 = int(valves["t_ns"].max()) + 2 * NS if t_end_ns is None else int(t_end_ns)
    if t1 <= t0:
        raise FieldevalError(f"resimulate: end {t1} ns is not after start {t0} ns")
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise FieldevalError(f"resimulate: dt_s must be a positive number of seconds, got {dt_s}")
    dt_ns = max(1, int(round(dt_s * NS)))
    grid_points(t0, t1, dt_ns, "resimulate")
    grid = np.arange(t0, t1, dt_ns, dtype=np.int64)
    v = valves.sort_values("t_ns", kind="stable")
    if initial == "steady":
        # a steady start: the valves have been in their first commanded state for a long time
        first = v.iloc[:1].assign(t_ns=min(int(v["t_ns"].iloc[0]), t0) - 10 * NS)
        v = pd.concat([first, v], ignore_index=True)
    a = valve_opening(grid, v, params)
    sim = simulate(a, params, dt_s, controller=cfg, n_open=open_count(grid, v), initial=initial,
                   t0_ns=t0, seed=seed, noise=noise)
    out = {"t_ns": sim["t_ns"], "pressure_pa": sim["pressure_pa"], "pressure_meas_pa": sim["pressure_meas_pa"],
           "pwm": sim["pwm"]}
    for i in range(params.n_nozzles):
        out[f"flow_lpm_{i}"] = sim["flow_lpm"][:, i]
    return pd.DataFrame(out)


def _summary(ev: dict) -> dict:
    return {k: ev[k] for k in ("snr_db", "snr_db_with_mean", "mean_pressure_psi", "overall", "events")}


def control_metrics(pressure: pd.DataFrame | None, valves: pd.DataFrame | None, p_ref_pa: float,
                    params: BoomParams | None = None, controllers: tuple[str, ...] = CONTROLLERS,
                    seed: int = 0, **controller_kw) -> dict:
    """The ``control`` section of metrics.json.

    recorded: ``evaluate_pressure`` of the log's pressure; resimulated: for each controller,
    the same evaluation of the boom re-simulated (sensor output) under the log's valve
    commands. A part that lacks its inputs is ``{"available": false, "reason": ...}``.
    """
    out: dict = {"p_ref_pa": float(p_ref_pa), "p_ref_psi": float(p_ref_pa / PA_PER_PSI)}
    if pressure is None or len(pressure) == 0:
        out["recorded"] = {"available": False, "reason": "the log has no boom pressure messages"}
    else:
        try:
            out["recorded"] = {"available": True, **evaluate_pressure(pressure, valves, p_ref_pa)}
        except FieldevalError as exc:
            out["recorded"] = {"available": False, "reason": str(exc)}
    if valves is None or len(valves) == 0:
        out["resimulated"] = {"available": False, "reason": "the log has no valve commands"}
        return out
    res: dict = {"available": True}
    for name in controllers:
        try:
            sim = resimulate(valves, name, p_ref_pa, params, seed=seed, **controller_kw)
            ev = evaluate_pressure(sim[["t_ns"]].assign(pressure_pa=sim["pressure_meas_pa"]), valves, p_ref_pa)
            res[name] = {**_summary(ev), "volume_l": float(nozzle_volumes_l(sim).sum())}
        except FieldevalError as exc:
            res[name] = {"available": False, "reason": str(exc)}
    out["resimulated"] = res
    return out


def nozzle_volumes_l(sim: pd.DataFrame, t_start_ns: int | None = None, t_end_ns: int | None = None) -> np.ndarray:
    """Volume (l) through each nozzle of a ``resimulate`` table: its flow integrated over time."""
    cols = sorted((c for c in sim.columns if isinstance(c, str) and c.startswith("flow_lpm_")),
                  key=lambda c: int(c[9:]))
    if not cols:
        raise FieldevalError("nozzle volumes: the table has no flow_lpm_<i> columns")
    t = sim["t_ns"].to_numpy(np.int64)
    m = np.ones(t.size, bool)
    if t_start_ns is not None:
        m &= t >= t_start_ns
    if t_end_ns is not None:
        m &= t <= t_end_ns
    ts = t[m] / NS
    q = sim.loc[m, cols].to_numpy(float) / 60.0          # l/s
    if ts.size < 2:
        return np.zeros(len(cols))
    return np.sum(0.5 * (q[1:] + q[:-1]) * np.diff(ts)[:, None], axis=0)


def broadcast_valves(valves: pd.DataFrame, t_start_ns: int, t_end_ns: int) -> pd.DataFrame:
    """Broadcast (uniform) spraying over the same stretch: every nozzle open from start to end."""
    cols = valve_columns(valves)
    return pd.DataFrame({"t_ns": [int(t_start_ns), int(t_end_ns)], **{c: [True, False] for c in cols}})


def sprayed_volume_l(valves: pd.DataFrame, p_ref_pa: float, params: BoomParams | None = None,
                     controller: str = "df_cascaded", t_start_ns: int | None = None,
                     t_end_ns: int | None = None, seed: int = 0, series_step_s: float = 0.02,
                     **controller_kw) -> dict:
    """Chemical volume of the valve sequence from the hydraulics: each open nozzle's flow at the
    simulated boom pressure (so pressure dips and surges when valves switch count), against
    broadcast spraying (all nozzles open over the same stretch, same controller).

    Returns per_nozzle_l, target_l, broadcast_l, saving (1 - target / broadcast), and flow:
    the two runs' total flow every ``series_step_s`` (t_ns, pressure_pa, target_lpm, broadcast_lpm).
    """
    params = params or BoomParams()
    if valves is None or len(valves) == 0:
        raise FieldevalError("sprayed volume: the valve table is empty")
    t0 = int(valves["t_ns"].min()) if t_start_ns is None else int(t_start_ns)
    t1 = int(valves["t_ns"].max()) + NS if t_end_ns is None else int(t_end_ns)
    # the boom starts pressurised with all valves closed: the pump idles at P_ref
    kw = dict(t_start_ns=t0, t_end_ns=t1, seed=seed, **controller_kw)
    sim = resimulate(valves, controller, p_ref_pa, params, **kw)
    per = nozzle_volumes_l(sim)
    bsim = resimulate(broadcast_valves(valves, t0, t1), controller, p_ref_pa, params, **kw)
    broad = float(nozzle_volumes_l(bsim).sum())
    target = float(per.sum())
    return {"per_nozzle_l": per.tolist(), "target_l": target, "broadcast_l": broad,
            "saving": 1.0 - target / broad if broad > 0 else math.nan,
            "flow": _flow_series(sim, bsim, series_step_s)}


def _flow_series(sim: pd.DataFrame, bsim: pd.DataFrame, step_s: float) -> pd.DataFrame:
    """Total flow (l/min) of the targeted and the broadcast run every ``step_s`` (Zhou Fig 16)."""
    cols = [c for c in sim.columns if isinstance(c, str) and c.startswith("flow_lpm_")]
    k = max(1, int(round(step_s * NS / float(sim["t_ns"].iloc[1] - sim["t_ns"].iloc[0])))) if len(sim) > 1 else 1
    return pd.DataFrame({"t_ns": sim["t_ns"].to_numpy()[::k], "pressure_pa": sim["pressure_pa"].to_numpy()[::k],
                         "target_lpm": sim[cols].to_numpy(float).sum(axis=1)[::k],
                         "broadcast_lpm": bsim[cols].to_numpy(float).sum(axis=1)[::k]})
