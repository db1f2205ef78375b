"""The simulated machine's rig and nominal timing, read from its pipeline file.

The pipeline file (``pipelines/<name>.toml``) is the single source of truth for the rig
geometry (camera pose, nozzle line, pattern length, wheels) and for the *nominal* timing the
on-board scheduler believes in (``[schedule]``). The true latencies of the simulated machine
are scenario parameters (scenarios.py), close to but not equal to these.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass

from ..errors import FieldevalError
from ..logs.roles import DEFAULT_TOPICS
from ..resources import pipelines_dir


@dataclass(frozen=True)
class Rig:
    """Rig geometry ([rig]) and the nominal scheduler parameters ([schedule]) of a pipeline."""

    pipeline_file: str
    camera_height_m: float
    camera_tilt_rad: float
    camera_x_m: float
    camera_y_m: float
    nozzle_x_m: tuple[float, ...]
    nozzle_height_m: float
    pattern_length_m: float
    wheel_radius_m: float
    encoder_ticks_per_rev: int
    wheel_joints: tuple[str, str]
    topics: dict
    schedule_model: str
    margin_m: float
    trigger_line_frac: float
    processing_time_s: float
    command_latency_s: float
    valve_open_s: float
    valve_close_s: float
    droplet_speed_m_s: float
    speed_window_s: float
    nozzle_flow_lpm: float
    nominal_pressure_pa: float

    @property
    def n_nozzles(self) -> int:
        return len(self.nozzle_x_m)

    @property
    def tick_rad(self) -> float:
        return 2.0 * math.pi / self.encoder_ticks_per_rev


def load_rig(pipeline_file: str) -> Rig:
    """Read ``pipelines/<pipeline_file>``; a missing file or key is a FieldevalError."""
    path = pipelines_dir() / pipeline_file
    if not path.is_file():
        raise FieldevalError(f"pipeline file {path} not found (the simulator reads its rig from it)")
    with open(path, "rb") as f:
        cfg = tomllib.load(f)

    def get(section: str, key: str):
        try:
            return cfg[section][key]
        except KeyError:
            raise FieldevalError(f"{path}: missing [{section}] {key}, which the simulator needs") from None

    joints = tuple(cfg.get("rig", {}).get("wheel_joints", ["wheel_left_joint", "wheel_right_joint"]))
    if len(joints) != 2:
        raise FieldevalError(f"{path}: [rig] wheel_joints must name two joints, got {list(joints)}")
    return Rig(
        pipeline_file=pipeline_file,
        camera_height_m=float(get("rig", "camera_height_m")),
        camera_tilt_rad=math.radians(float(get("rig", "camera_tilt_deg"))),
        camera_x_m=float(cfg["rig"].get("camera_x_m", 0.0)),
        camera_y_m=float(get("rig", "camera_y_m")),
        nozzle_x_m=tuple(float(x) for x in sorted(get("rig", "nozzle_x_m"))),
        nozzle_height_m=float(get("rig", "nozzle_height_m")),
        pattern_length_m=float(get("rig", "pattern_length_m")),
        wheel_radius_m=float(get("rig", "wheel_radius_m")),
        encoder_ticks_per_rev=int(get("rig", "encoder_ticks_per_rev")),
        wheel_joints=joints,  # type: ignore[arg-type]
        topics={**DEFAULT_TOPICS, **cfg.get("topics", {})},
        schedule_model=str(get("schedule", "model")),
        margin_m=float(get("schedule", "margin_m")),
        trigger_line_frac=float(get("schedule", "trigger_line_frac")),
        processing_time_s=float(get("schedule", "processing_time_s")),
        command_latency_s=float(get("schedule", "command_latency_s")),
        valve_open_s=float(get("schedule", "valve_open_s")),
        valve_close_s=float(get("schedule", "valve_close_s")),
        droplet_speed_m_s=float(get("schedule", "droplet_speed_m_s")),
        speed_window_s=float(get("schedule", "speed_window_s")),
        nozzle_flow_lpm=float(get("actuate", "nozzle_flow_lpm")),
        nominal_pressure_pa=float(get("actuate", "nominal_pressure_pa")),
    )
