"""actuate: valve response and nozzle flow for the replayed and the recorded commands.

Valve model (Zhou et al. 2021, Fig 2): a command issued at t reaches the valve after the
command latency t_e; the valve is taken as fully open from t + t_e + Y1 (opening time) and
closed from t' + t_e + Y2 after the close command at t'. Nozzle flow follows the orifice law
Q = Q_n sqrt(P / P_n) at the boom pressure P, taken from the log's pressure topic (the
nominal pressure when the log has none). The boom hydraulics under the pressure controller
(the pressure a *different* valve sequence would have caused) belong to the hydraulics
model; this stage uses the recorded pressure for both sequences.

Events are kept inside the span in which the boom pose is known (``localize``'s ``span``):
flow is cut where its droplets would land after the span ends, so no band and no volume
rests on a pose the log does not have; what was cut is counted in ``summary``.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..hydraulics.replay import grid_points
from ..sections import Actuate, Pipeline
from ..units import NS
from .graph import Output, Record, Table, stage


def valve_events(intervals: pd.DataFrame, p: Actuate) -> pd.DataFrame:
    """Full-flow intervals at the nozzle: ``nozzle, t_on_ns, t_off_ns`` (dropped if empty)."""
    t_on = intervals["t_open_ns"].to_numpy("int64") + round((p.command_latency_s + p.valve_open_s) * NS)
    t_off = intervals["t_close_ns"].to_numpy("int64") + round((p.command_latency_s + p.valve_close_s) * NS)
    ev = pd.DataFrame({"nozzle": intervals["nozzle"].to_numpy("int64"), "t_on_ns": t_on, "t_off_ns": t_off})
    return ev[ev["t_off_ns"] > ev["t_on_ns"]].reset_index(drop=True)


def clip_events_to_span(events: pd.DataFrame, span: dict, flight_s: float) -> tuple[pd.DataFrame, dict]:
    """Flow intervals cut to ``[span start, span end - flight_s]`` (droplets must land while
    the pose is known); events left empty are dropped. Returns the events and the counts."""
    last_off = span["end_ns"] - round(flight_s * NS)
    on = np.maximum(events["t_on_ns"].to_numpy("int64"), span["start_ns"])
    off = np.minimum(events["t_off_ns"].to_numpy("int64"), last_off)
    cut = (on != events["t_on_ns"].to_numpy("int64")) | (off != events["t_off_ns"].to_numpy("int64"))
    keep = off > on
    out = events.assign(t_on_ns=on, t_off_ns=off)[keep].reset_index(drop=True)
    return out, {"n_events_clipped_to_span": int((cut & keep).sum()), "n_events_outside_span": int((~keep).sum())}


def orifice_flow_lpm(pressure_pa: np.ndarray, q_nominal_lpm: float, p_nominal_pa: float) -> np.ndarray:
    """Orifice law Q = Q_n sqrt(P / P_n) (l/min); no flow at or below zero pressure."""
    return q_nominal_lpm * np.sqrt(np.clip(np.asarray(pressure_pa, float), 0.0, None) / p_nominal_pa)


def flow_series(events: pd.DataFrame, n_nozzles: int, pressure: pd.DataFrame | None, p: Actuate,
                t_start_ns: int, t_end_ns: int) -> pd.DataFrame:
    """Flow on a regular grid: targeted (open nozzles) and broadcast (all nozzles) in l/min.

    Broadcast spraying = every nozzle open over the same stretch, at the same pressure.
    """
    step = int(round(NS / p.flow_grid_hz))
    grid_points(t_start_ns, t_end_ns + step, step, "actuate flow series")
    t = np.arange(t_start_ns, t_end_ns + step, step, dtype=np.int64)
    if pressure is not None and len(pressure):
        pres = np.interp(t.astype(float), pressure["t_ns"].to_numpy(float), pressure["pressure_pa"].to_numpy(float))
    else:
        pres = np.full(len(t), p.nominal_pressure_pa)
    q = orifice_flow_lpm(pres, p.nozzle_flow_lpm, p.nominal_pressure_pa)
    # open events at each t: those begun (on <= t) less those ended (off <= t), by binary
    # search over the sorted edges instead of one pass over the grid per event (an event with
    # off <= on is never open)
    on, off = events["t_on_ns"].to_numpy(np.int64), events["t_off_ns"].to_numpy(np.int64)
    on, off = np.sort(on[on < off]), np.sort(off[on < off])
    n_open = (np.searchsorted(on, t, "right") - np.searchsorted(off, t, "right")).astype(float)
    return pd.DataFrame({"t_ns": t, "pressure_pa": pres, "n_open": n_open.astype(np.int64),
                         "target_lpm": n_open * q, "broadcast_lpm": n_nozzles * q})


def event_volume_l(events: pd.DataFrame, pressure: pd.DataFrame | None, p: Actuate) -> np.ndarray:
    """Volume of each event (l): the orifice flow integrated over its open interval (1 ms steps),
    by the trapezoid rule. All events' grids are made at once, with ``np.linspace``'s operations
    (``i * step + start``, the last point set to the stop), interpolated and converted to flow
    in one call each; each event's sum is one ``np.add.reduce`` of its slice, as
    ``np.trapezoid`` sums it, so every volume is the per-event loop's to the bit."""
    on, off = events["t_on_ns"].to_numpy(np.int64), events["t_off_ns"].to_numpy(np.int64)
    for a, b in zip(on.tolist(), off.tolist()):
        grid_points(a, b, 1_000_000, "actuate event volume")
    if not len(on):
        return np.zeros(0)
    n = np.maximum(2, ((off - on) / 1e6).astype(np.int64) + 1)      # points of each event's grid
    starts = np.cumsum(n) - n
    i = (np.arange(int(n.sum())) - np.repeat(starts, n)).astype(float)
    start_f, stop_f = on.astype(float), off.astype(float)
    # a step of 0 (linspace's other branch, i / div * delta) is a span of 0: the same zeros
    t = i * np.repeat((stop_f - start_f) / (n - 1), n)
    t += np.repeat(start_f, n)
    t[starts + n - 1] = stop_f
    if pressure is not None and len(pressure) > 0:
        pres = np.interp(t, pressure["t_ns"].to_numpy(float), pressure["pressure_pa"].to_numpy(float))
    else:
        pres = np.full(len(t), p.nominal_pressure_pa)
    q_l_per_s = orifice_flow_lpm(pres, p.nozzle_flow_lpm, p.nominal_pressure_pa) / 60.0
    area = np.diff(t / NS) * (q_l_per_s[1:] + q_l_per_s[:-1]) / 2.0  # across two events: unused
    return np.array([np.add.reduce(area[a:a + k - 1]) for a, k in zip(starts.tolist(), n.tolist())])


#: What the stage returns (checked by the runner: fieldeval.stages.graph.Table).
OUTPUTS: dict[str, Output] = {
    "events": Table({"nozzle": "int64", "t_on_ns": "int64", "t_off_ns": "int64", "volume_l": "float64"}),
    "flow": Table({"t_ns": "int64", "pressure_pa": "float64", "n_open": "int64", "target_lpm": "float64",
                   "broadcast_lpm": "float64"}, optional=True),
    "recorded_events": Table({"nozzle": "int64", "t_on_ns": "int64", "t_off_ns": "int64",
                              "volume_l": "float64"}, optional=True),
    "summary": Record(),
}


@stage(version=2, sections=("rig", "actuate"), outputs=OUTPUTS)
def actuate(schedule: dict, read: dict, localize: dict, cfg: Pipeline) -> dict:
    """Valve events and volumes for the replay (``events``) and the recorded commands
    (``recorded_events``), both inside the pose span, the flow series of the replay over
    the spraying stretch, and what the span cut (``summary``)."""
    p = cfg.actuate
    pressure = read.get("pressure")
    flight_s = cfg.rig.nozzle_height_m / p.droplet_speed_m_s
    events, summary = clip_events_to_span(valve_events(schedule["intervals"], p), localize["span"], flight_s)
    events["volume_l"] = event_volume_l(events, pressure, p)
    out = {"events": events}
    if "recorded_intervals" in read:
        rec, rec_summary = clip_events_to_span(valve_events(read["recorded_intervals"], p), localize["span"], flight_s)
        rec["volume_l"] = event_volume_l(rec, pressure, p)
        out["recorded_events"] = rec
        summary["recorded"] = rec_summary
    if len(events):
        out["flow"] = flow_series(events, cfg.rig.n_nozzles, pressure, p,
                                  int(events["t_on_ns"].min()), int(events["t_off_ns"].max()))
    out["summary"] = summary
    return out
