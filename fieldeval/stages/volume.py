"""volume: the chemical volume of the replayed valve sequence through the hydraulics.

The replay's valve intervals (``schedule.intervals``) are run through the boom model of
:mod:`.control` (fieldeval.hydraulics, with ``[control].volume_controller``), so that the
pressure dips and surges of valve switching show up in the volume, against broadcast
spraying over the same stretch (Zhou et al. 2021 Fig 16). Split from the control stage
(issue 22) so that the pressure evaluation, which needs only the read stage, can run beside
detection while this part waits for the schedule.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..hydraulics import replay
from ..sections import Pipeline
from ..units import NS
from .control import boom_params, p_ref_pa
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


#: What the stage returns (checked by the runner: fieldeval.stages.graph.Table). Both are
#: absent when ``[control]`` is off or the replay opens no valve.
OUTPUTS: dict[str, Output] = {
    "flow": Table({"t_ns": "int64", "pressure_pa": "float64", "target_lpm": "float64",
                   "broadcast_lpm": "float64"}, optional=True),
    "replayed_volume": Record(optional=True),
}


@stage(version=1, sections=("pipeline", "rig", "actuate", "control"), outputs=OUTPUTS)
def volume(schedule: dict, cfg: Pipeline) -> dict:
    """``replayed_volume``: per-nozzle, targeted and broadcast volume (l), saving and the
    controller (metrics.json ``control.replayed_volume``); ``flow``: the targeted and
    broadcast flow through the hydraulics over time (Fig 16)."""
    c, intervals = cfg.control, schedule["intervals"]
    if not c.enabled or not len(intervals):
        return {}
    # broadcast over the same stretch as the orifice model: from the first command until
    # the last valve has closed (last close + t_e + Y2), not a second beyond it
    act = cfg.actuate
    t_end_ns = int(intervals["t_close_ns"].max()) + round((act.command_latency_s + act.valve_close_s) * NS)
    out = replay.sprayed_volume_l(intervals_to_states(intervals, cfg.rig.n_nozzles), p_ref_pa(cfg), boom_params(cfg),
                                  controller=c.volume_controller, t_end_ns=t_end_ns, seed=int(cfg.info.seed))
    flow = out.pop("flow")
    return {"flow": flow, "replayed_volume": {**out, "controller": c.volume_controller}}
