"""control: boom pressure control (the read-only part of the hydraulics replay).

The recorded pressure trace is evaluated around every valve switch (ISE, IAE, ITSE, ITAE,
rise/settling/overshoot, filtered-pressure SNR; Nasir et al. 2023 Tables 6-7), and the boom
is re-simulated under the recorded valve sequence with each controller (the cascade of Eq
8-10 and the feed-forward of Eq 11), so a user can see what another controller would have
done. It needs only the read stage, so with several jobs it runs beside detection
(fieldeval.pipeline.run_stages); the replayed valve sequence's volume through the same
hydraulics is the stage :mod:`.volume`.

The boom model is fieldeval.hydraulics (calibrated to Nasir's Table 4), scaled to the rig's
nozzle count and nominal flow, with the valve timing of ``[actuate]``.
"""

from __future__ import annotations

import pandas as pd

from ..hydraulics import boom, replay
from ..sections import Pipeline
from .graph import Output, Record, Table, stage


def boom_params(cfg: Pipeline) -> boom.BoomParams:
    act, c = cfg.actuate, cfg.control
    params = boom.params_for_rig(cfg.rig.n_nozzles, act.nozzle_flow_lpm, act.nominal_pressure_pa).with_(
        valve_latency_s=act.command_latency_s, valve_open_s=act.valve_open_s, valve_close_s=act.valve_close_s)
    if c.relief_crack_frac is not None:
        params = boom.with_relief(params, act.nominal_pressure_pa, c.relief_crack_frac, c.relief_nozzles)
    return params


#: Columns of the per-switch table ``control.events`` (docs/metrics.md "Pressure control"):
#: ``trace`` = whose pressure (``recorded`` or a re-simulated controller), the rest as
#: fieldeval.hydraulics.replay.evaluate_pressure gives each event (``opened`` / ``closed``:
#: the nozzle indices, comma-separated).
EVENT_COLUMNS: dict[str, str] = {
    "trace": "str", "t_ns": "int64", "n_open_before": "int64", "n_open_after": "int64", "opened": "str",
    "closed": "str", "duration_s": "float64", "ISE": "float64", "IAE": "float64", "ITSE": "float64",
    "ITAE": "float64", "peak_deviation_psi": "float64", "peak_deviation_pct": "float64", "peak_time_s": "float64",
    "recovery_time_s": "float64",
}

#: What the stage returns (checked by the runner: fieldeval.stages.graph.Table).
OUTPUTS: dict[str, Output] = {
    "events": Table(EVENT_COLUMNS, optional=True),
    "metrics": Record(),
}


def _traces(metrics: dict) -> list[tuple[str, dict]]:
    """(trace name, its evaluation) for the recorded pressure and each re-simulated controller
    that has per-switch events."""
    res = metrics.get("resimulated", {})
    named = [("recorded", metrics.get("recorded", {}))] + [(k, v) for k, v in res.items() if isinstance(v, dict)]
    return [(name, part) for name, part in named if "events" in part]


def events_table(metrics: dict) -> pd.DataFrame:
    """Move every trace's per-switch ``events`` list out of the control ``metrics`` (in place;
    ``n_events`` stays there) into one table, traces in metrics order, events in time order
    (issue 22: metrics.json stays a summary, not a record per valve switch)."""
    cols: dict[str, list] = {c: [] for c in EVENT_COLUMNS}
    for name, part in _traces(metrics):
        events = part.pop("events")
        part["n_events"] = len(events)
        for ev in events:
            cols["trace"].append(name)
            for c in EVENT_COLUMNS:
                if c in ("opened", "closed"):
                    cols[c].append(",".join(str(int(i)) for i in ev[c]))
                elif c != "trace":
                    cols[c].append(ev[c])
    return pd.DataFrame({c: pd.Series(v, dtype=EVENT_COLUMNS[c]) for c, v in cols.items()})


def p_ref_pa(cfg: Pipeline) -> float:
    """The reference pressure of the evaluation and the controllers: ``[control].p_ref_pa``,
    else the nominal pressure of ``[actuate]``."""
    return float(cfg.control.p_ref_pa or cfg.actuate.nominal_pressure_pa)


@stage(version=3, sections=("pipeline", "rig", "actuate", "control"), outputs=OUTPUTS)
def control(read: dict, cfg: Pipeline) -> dict:
    """``metrics``: the control section of metrics.json (less the replayed volume, which
    evaluate adds from :mod:`.volume`); ``events``: the per-switch indices of every pressure
    trace (:func:`events_table`)."""
    c = cfg.control
    if not c.enabled:
        return {"metrics": {"available": False, "reason": "[control].enabled = false"}}
    metrics = replay.control_metrics(read.get("pressure"), read.get("valves"), p_ref_pa(cfg), boom_params(cfg),
                                     controllers=tuple(c.controllers), seed=int(cfg.info.seed))
    return {"metrics": metrics, "events": events_table(metrics)}
