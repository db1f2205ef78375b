"""The simulated machine's rig and nominal timing, read from its pipeline file.

The pipeline file (``pipelines/<name>.toml``) is the single source of truth for the rig
geometry (camera pose, nozzle line, pattern length, wheels) and for the *nominal* timing the
on-board scheduler believes in (``[schedule]``). The true latencies of the simulated machine
are scenario parameters (scenarios.py), close to but not equal to these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import FieldevalError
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
    """The rig of ``pipelines/<pipeline_file>``, read (and checked against the schema) by
    :func:`fieldeval.config.load_pipeline`, the one reader of pipeline files."""
    from ..config import load_pipeline

    path = pipelines_dir() / pipeline_file
    if not path.is_file():
        raise FieldevalError(f"pipeline file {path} not found (the simulator reads its rig from it)")
    cfg = load_pipeline(path)
    rig, sch, act = cfg.rig, cfg.schedule, cfg.actuate
    return Rig(
        pipeline_file=pipeline_file,
        camera_height_m=float(rig.camera_height_m),
        camera_tilt_rad=math.radians(float(rig.camera_tilt_deg)),
        camera_x_m=float(rig.camera_x_m),
        camera_y_m=float(rig.camera_y_m),
        nozzle_x_m=tuple(float(x) for x in rig.nozzle_x_m),
        nozzle_height_m=float(rig.nozzle_height_m),
        pattern_length_m=float(rig.pattern_length_m),
        wheel_radius_m=float(rig.wheel_radius_m),
        encoder_ticks_per_rev=int(rig.encoder_ticks_per_rev),
        wheel_joints=tuple(rig.wheel_joints),  # type: ignore[arg-type]
        topics=cfg.topics.to_dict(),
        schedule_model=sch.model,
        margin_m=float(sch.margin_m),
        trigger_line_frac=float(sch.trigger_line_frac),
        processing_time_s=float(sch.processing_time_s),
        command_latency_s=float(sch.command_latency_s),
        valve_open_s=float(sch.valve_open_s),
        valve_close_s=float(sch.valve_close_s),
        droplet_speed_m_s=float(sch.droplet_speed_m_s),
        speed_window_s=float(sch.speed_window_s),
        nozzle_flow_lpm=float(act.nozzle_flow_lpm),
        nominal_pressure_pa=float(act.nominal_pressure_pa),
    )
