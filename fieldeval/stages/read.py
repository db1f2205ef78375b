"""read: the small, typed signal tables of a log (everything but the camera frames and CameraInfo)."""

from __future__ import annotations

import warnings
from pathlib import Path

import pandas as pd

from ..errors import FieldevalError
from ..io import file_sha256
from ..logs import adapters, bindings, roles, signals
from ..logs.ground_truth import read_gt_boxes, read_gt_plants, read_gt_stains
from ..logs.survey import read_survey
from ..sections import Pipeline
from .graph import Output, Record, Table, stage


def valve_intervals(valves: pd.DataFrame, n_nozzles: int, end_ns: int) -> pd.DataFrame:
    """Commanded open intervals per nozzle from ValveCommand state messages.

    Columns ``nozzle, t_open_ns, t_close_ns``; an interval still open at the end of the log
    closes at ``end_ns``.
    """
    rows = []
    for i in range(n_nozzles):
        col = f"open_{i}"
        if col not in valves:
            continue
        state = valves[col].to_numpy(bool)
        t = valves["t_ns"].to_numpy("int64")
        opened = None
        for ti, s in zip(t, state):
            if s and opened is None:
                opened = ti
            elif not s and opened is not None:
                rows.append((i, opened, ti))
                opened = None
        if opened is not None:
            rows.append((i, opened, end_ns))
    return pd.DataFrame(rows, columns=["nozzle", "t_open_ns", "t_close_ns"]).astype("int64")


def survey_tables(cfg: Pipeline, in_log: dict[str, str]) -> dict[str, pd.DataFrame]:
    """gt_plants / gt_stains from the ``[survey]`` files (fieldeval/logs/survey.py), in the
    field frame; each file is checked against the sha256 the pipeline loader recorded (the
    cache key). ``in_log``: role -> topic of the ground truth the log holds too (the survey wins,
    with a one-line warning)."""
    out = {}
    sv = cfg.survey
    for role, name, sha in (("gt_plants", sv.plants, sv.plants_sha256), ("gt_stains", sv.stains, sv.stains_sha256)):
        if not name:
            continue
        if sha is not None and file_sha256(Path(name)) != sha:
            raise FieldevalError(f"[survey].{role.removeprefix('gt_')}: survey file {name} changed while the run "
                                 "was starting; run again")
        out[role] = read_survey(name, role, cfg.rig.nozzle_x_m, sv.boom_start_y_m, sv.boom_x_m)
        if role in in_log:
            warnings.warn(f"{role.removeprefix('gt_')}: the survey file {name} is used; the log's ground truth on "
                          f"{in_log[role]} is ignored", stacklevel=2)
    return out


#: What the stage returns (checked by the runner: fieldeval.stages.graph.Table).
OUTPUTS: dict[str, Output] = {
    "gt_boxes": Table({"frame_stamp_ns": "int64", "plant_id": "int64", "x_min_px": "float64",
                       "y_min_px": "float64", "x_max_px": "float64", "y_max_px": "float64",
                       "truncated": "bool"}, optional=True),
    "gt_plants": Table({"plant_id": "int64", "row": "int64", "x_min_m": "float64", "x_max_m": "float64",
                        "y_min_m": "float64", "y_max_m": "float64"}, optional=True),
    "gt_pose": Table({"t_ns": "int64", "x_m": "float64", "y_m": "float64", "z_m": "float64"}, optional=True),
    "gt_stains": Table({"nozzle": "int64", "y_start_m": "float64", "y_end_m": "float64"}, optional=True),
    "pressure": Table({"t_ns": "int64", "pressure_pa": "float64"}, optional=True),
    "pump": Table({"t_ns": "int64", "pwm": "float64"}, optional=True),
    "recorded_intervals": Table({"nozzle": "int64", "t_open_ns": "int64", "t_close_ns": "int64"}, optional=True),
    "topic_stats": Table({"topic": "str", "msgtype": "str", "count": "int64", "first_ns": "Int64",
                          "last_ns": "Int64", "rate_hz": "float64", "gaps": "int64",
                          "longest_gap_s": "float64"}),
    "valves": Table({"t_ns": "int64", "log_time_ns": "int64"}, optional=True, prefix="open_", prefix_dtype="bool"),
    "travel": Table({"t_ns": "int64", "s_m": "float64"}),
    "roles_found": Record(),
    "signal_checks": Record(),
    "damage": Record(),
}


@stage(version=4, sections=("topics", "rig", "survey"), outputs=OUTPUTS)
def read(log, cfg: Pipeline) -> dict:
    """Read the travel, pressure, pump, recorded valve commands and ground truth (the camera
    info is the stage :mod:`.camera`).

    Required roles: wheels, read as ``travel`` (t_ns, s_m: along-track distance since the
    first sample) by the adapter its binding names (fieldeval.logs.bindings, .adapters).
    Optional roles come back as empty tables; ``roles_found``
    says which were present: a topic the log declares but holds no message on counts as
    absent (an empty stains topic is no survey saying that nothing was sprayed). Samples the
    readers drop (non-finite or implausible values, stamps outside the log or not increasing;
    see fieldeval.logs.signals) are counted in
    ``signal_checks`` = ``{topic: {reason: count}}`` (the frames' stamps are checked by the
    detect stage, in its own ``signal_checks``); empty when nothing was dropped. The recorded
    valve commands must carry one state per nozzle of ``[rig].nozzle_x_m``.
    """
    topics = cfg.topics.to_dict()
    held = log.topics()
    present = {r: t if t and held[t].message_count > 0 else None for r, t in roles.resolve_roles(log, topics).items()}
    bound = bindings.check_bindings(log, topics, cfg.rig.n_nozzles)
    if "valves" in bound and any(held[t].message_count for t in bound["valves"].topics):
        present["valves"] = bound["valves"].topic      # one Bool topic per nozzle: any with messages
    checks: signals.SignalChecks = {}
    out: dict = {"roles_found": {r: t is not None for r, t in sorted(present.items())}}
    out["travel"] = adapters.read_travel(log, bound["wheels"], cfg.rig, checks=checks)
    if present.get("pressure"):
        out["pressure"] = adapters.read_bound_pressure(log, bound["pressure"], checks=checks)
    checked = {"pump": signals.read_pump, "gt_pose": signals.read_gt_pose}
    for role, reader in checked.items():
        if present.get(role):
            out[role] = reader(log, topics[role], checks=checks)
    if present.get("valves"):
        out["valves"] = adapters.read_bound_valves(log, bound["valves"], cfg.rig.n_nozzles, checks=checks)
    ground_truth = {"gt_plants": read_gt_plants, "gt_boxes": read_gt_boxes,
                    "gt_stains": read_gt_stains}
    for role, reader in ground_truth.items():
        if present.get(role):
            out[role] = reader(log, topics[role])
    out.update(survey_tables(cfg, {r: topics[r] for r in ("gt_plants", "gt_stains") if r in out}))
    if "valves" in out:
        out["recorded_intervals"] = valve_intervals(out["valves"], cfg.rig.n_nozzles, int(log.end_ns or 0))
    stats_topics = {t for t in present.values() if t} | ({*bound["valves"].topics} if present.get("valves") else set())
    out["topic_stats"] = roles.topic_stats(log, sorted(stats_topics))
    out["signal_checks"] = {t: dict(sorted(r.items())) for t, r in sorted(checks.items())}
    damage = log.damage_report()   # what a salvaged log lost; container details only when damaged, so that
    out["damage"] = damage if damage["damaged"] else {"damaged": False}   # MCAP and bags give equal results
    return out
