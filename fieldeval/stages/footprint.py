"""footprint: the band each spray event wetted on the ground, in the field frame.

Droplets leave the nozzle during [t_on, t_off] and land h / v_d later; while spraying a
nozzle at along-track position b wets [b - p/2, b + p/2] (p = pattern length). So an event
wets ``[b(t_on + h/v_d) - p/2, b(t_off + h/v_d) + p/2]`` (docs/conventions.md). The boom
position b(t) is the ground-truth boom pose when the log has one (the machine's real motion,
vibration included), else the encoder odometry, which then is also the frame of the plants.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..sections import Pipeline
from ..units import NS
from .graph import Output, Record, Table, stage


def bands(events: pd.DataFrame, pose_t_ns: np.ndarray, pose_y_m: np.ndarray, pose_z_m: np.ndarray,
          pattern_length_m: float, droplet_speed_m_s: float) -> pd.DataFrame:
    """Wetted band of each event: ``nozzle, t_on_ns, t_off_ns, y_start_m, y_end_m``."""
    t_pose = pose_t_ns.astype(np.float64)
    on = events["t_on_ns"].to_numpy(np.float64)
    off = events["t_off_ns"].to_numpy(np.float64)
    flight_on = np.interp(on, t_pose, pose_z_m) / droplet_speed_m_s * NS
    flight_off = np.interp(off, t_pose, pose_z_m) / droplet_speed_m_s * NS
    y_start = np.interp(on + flight_on, t_pose, pose_y_m) - pattern_length_m / 2
    y_end = np.interp(off + flight_off, t_pose, pose_y_m) + pattern_length_m / 2
    return pd.DataFrame({"nozzle": events["nozzle"].to_numpy("int64"),
                         "t_on_ns": events["t_on_ns"].to_numpy("int64"),
                         "t_off_ns": events["t_off_ns"].to_numpy("int64"),
                         "y_start_m": y_start, "y_end_m": y_end})


def boom_track(read: dict, localize: dict, nozzle_height_m: float) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    """(source, t_ns, y_m, z_m) of the boom: ground truth if logged, else encoder odometry."""
    pose = read.get("gt_pose")
    if pose is not None and len(pose) >= 2:
        return "ground_truth", pose["t_ns"].to_numpy(), pose["y_m"].to_numpy(float), pose["z_m"].to_numpy(float)
    odo = localize["odometry"]
    return "encoders", odo["t_ns"].to_numpy(), odo["s_m"].to_numpy(float), np.full(len(odo), nozzle_height_m)


#: What the stage returns (checked by the runner: fieldeval.stages.graph.Table).
OUTPUTS: dict[str, Output] = {
    "bands": Table({"nozzle": "int64", "t_on_ns": "int64", "t_off_ns": "int64", "y_start_m": "float64",
                    "y_end_m": "float64"}),
    "recorded_bands": Table({"nozzle": "int64", "t_on_ns": "int64", "t_off_ns": "int64",
                             "y_start_m": "float64", "y_end_m": "float64"}, optional=True),
    "pose_source": Record(),
}


@stage(version=1, sections=("rig", "actuate"), outputs=OUTPUTS)
def footprint(actuate: dict, read: dict, localize: dict, cfg: Pipeline) -> dict:
    """Bands of the replay (``bands``) and of the recorded commands (``recorded_bands``)."""
    rig = cfg.rig
    source, t, y, z = boom_track(read, localize, rig.nozzle_height_m)
    args = (t, y, z, rig.pattern_length_m, cfg.actuate.droplet_speed_m_s)
    out = {"bands": bands(actuate["events"], *args), "pose_source": {"source": source}}
    if "recorded_events" in actuate:
        out["recorded_bands"] = bands(actuate["recorded_events"], *args)
    return out
