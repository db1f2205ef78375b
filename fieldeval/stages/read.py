"""read: the small, typed signal tables of a log (everything but the camera frames)."""

from __future__ import annotations

import pandas as pd

from ..logs import roles
from ..pipeline import stage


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


@stage(version=1, sections=("topics", "rig"))
def read(log, cfg) -> dict:
    """Read wheels, pressure, pump, recorded valve commands, camera info and ground truth.

    Required roles: wheels. Optional roles come back as empty tables; ``roles_found``
    says which were present.
    """
    topics = cfg["topics"]
    present = roles.resolve_roles(log, topics)
    out: dict = {"roles_found": {r: t is not None for r, t in sorted(present.items())}}
    roles.require(log, topics, "wheels")
    out["wheels"] = roles.read_wheels(log, topics["wheels"], cfg["rig"]["wheel_joints"])
    readers = {
        "pressure": roles.read_pressure, "pump": roles.read_pump, "valves": roles.read_valves,
        "gt_plants": roles.read_gt_plants, "gt_boxes": roles.read_gt_boxes,
        "gt_pose": roles.read_gt_pose, "gt_stains": roles.read_gt_stains,
    }
    for role, reader in readers.items():
        if present.get(role):
            out[role] = reader(log, topics[role])
    if present.get("camera_info"):
        out["camera_info"] = roles.read_camera_info(log, topics["camera_info"])
    if "valves" in out:
        out["recorded_intervals"] = valve_intervals(out["valves"], cfg["_n_nozzles"], int(log.end_ns or 0))
    out["topic_stats"] = roles.topic_stats(log, sorted(t for t in present.values() if t))
    return out
