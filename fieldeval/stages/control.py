"""control: boom pressure control and the chemical volume through the hydraulics.

(a) The recorded pressure trace is evaluated around every valve switch (ISE, IAE, ITSE,
ITAE, rise/settling/overshoot, filtered-pressure SNR; Nasir et al. 2023 Tables 6-7), and the
boom is re-simulated under the recorded valve sequence with each controller (the cascade of
Eq 8-10 and the feed-forward of Eq 11), so a user can see what another controller would
have done. (b) The replayed valve sequence is run through the same hydraulics, so that the
pressure dips and surges of valve switching show up in the chemical volume.

The boom model is fieldeval.hydraulics (calibrated to Nasir's Table 4), scaled to the rig's
nozzle count and nominal flow, with the valve timing of ``[actuate]``.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..hydraulics import boom, replay
from ..sections import Pipeline
from ..units import NS
from .graph import Output, Record, Table, stage


def intervals_to_states(intervals: pd.DataFrame, n_nozzles: int) -> pd.DataFrame:
    """Valve-state table (``t_ns, open_0 .. open_{N-1}``, one row per change) from open intervals."""
    edges = sorted({int(t) for t in intervals["t_open_ns"]} | {int(t) for t in intervals["t_close_ns"]})
    t = np.array(edges, dtype=np.int64)
    table = {"t_ns": t}
    for i in range(n_nozzles):
        g = intervals[intervals["nozzle"] == i]
        state = np.zeros(len(t), bool)
        for o, c in zip(g["t_open_ns"], g["t_close_ns"]):
            state |= (t >= o) & (t < c)
        table[f"open_{i}"] = state
    return pd.DataFrame(table)


def boom_params(cfg: Pipeline) -> boom.BoomParams:
    act, c = cfg.actuate, cfg.control
    params = boom.params_for_rig(cfg.rig.n_nozzles, act.nozzle_flow_lpm, act.nominal_pressure_pa).with_(
        valve_latency_s=act.command_latency_s, valve_open_s=act.valve_open_s, valve_close_s=act.valve_close_s)
    if c.relief_crack_frac is not None:
        params = boom.with_relief(params, act.nominal_pressure_pa, c.relief_crack_frac, c.relief_nozzles)
    return params


#: What the stage returns (checked by the runner: fieldeval.stages.graph.Table).
OUTPUTS: dict[str, Output] = {
    "flow": Table({"t_ns": "int64", "pressure_pa": "float64", "target_lpm": "float64",
                   "broadcast_lpm": "float64"}, optional=True),
    "metrics": Record(),
}


@stage(version=1, sections=("pipeline", "rig", "actuate", "control"), outputs=OUTPUTS)
def control(read: dict, schedule: dict, cfg: Pipeline) -> dict:
    """``metrics``: the control section of metrics.json with the replay's hydraulic volume;
    ``flow``: the targeted and broadcast flow through the hydraulics over time (Fig 16)."""
    c = cfg.control
    if not c.enabled:
        return {"metrics": {"available": False, "reason": "[control].enabled = false"}}
    params = boom_params(cfg)
    p_ref = float(c.p_ref_pa or cfg.actuate.nominal_pressure_pa)
    seed = int(cfg.info.seed)
    metrics = replay.control_metrics(read.get("pressure"), read.get("valves"), p_ref, params,
                                     controllers=tuple(c.controllers), seed=seed)
    intervals = schedule["intervals"]
    out: dict = {"metrics": metrics}
    if len(intervals):
        # broadcast over the same stretch as the orifice model: from the first command until
        # the last valve has closed (last close + t_e + Y2), not a second beyond it
        act = cfg.actuate
        t_end_ns = int(intervals["t_close_ns"].max()) + round((act.command_latency_s + act.valve_close_s) * NS)
        volume = replay.sprayed_volume_l(intervals_to_states(intervals, cfg.rig.n_nozzles), p_ref, params,
                                         controller=c.volume_controller, t_end_ns=t_end_ns, seed=seed)
        out["flow"] = volume.pop("flow")
        metrics["replayed_volume"] = {**volume, "controller": c.volume_controller}
    return out
