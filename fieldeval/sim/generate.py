"""``simulate()``: one scenario -> one MCAP log with ground truth (docs/conventions.md).

Order of work: layout -> motion -> mosaic -> ground-truth boxes (true pose) -> on-board
detections and valve commands -> stains -> boom hydraulics -> the log, with frames rendered
lazily while it is written. Every random draw comes from one seeded SeedSequence, split into
independent streams per subsystem, so the same arguments give the same file bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from fieldeval import __version__
from fieldeval.errors import FieldevalError
from fieldeval.geometry import intrinsic_matrix

from . import record as rec
from .field import Mosaic, build_field, layout
from .hydraulics import boom_trace
from .lighting import Lighting, channel_gain, exposure_error, make_lighting, shadow_mask, shadow_polygons
from .onboard import command_stream, decide, detect
from .render import apply_camera_effects, encode_jpeg, image_footprint, warp_ground
from .rig import Rig, load_rig
from .scenarios import CameraSpec, Scenario, get_scenario
from .truth import frame_boxes, stains, valve_intervals
from .vehicle import (
    Motion,
    boom_y,
    boom_z,
    chassis_y,
    make_motion,
    nominal_camera,
    time_at_chassis_y,
    true_camera,
    wheel_positions_rad,
)

T0_NS = rec.T0_NS
_STREAMS = ("layout", "field", "motion", "lighting", "onboard", "decide", "hydraulics", "frames", "recording")
WHEEL_PERIOD_NS = 20_000_000     # 50 Hz
POSE_PERIOD_NS = 10_000_000      # 100 Hz


def _ns(t_s: float) -> int:
    return T0_NS + int(round(t_s * 1e9))


def _t(ns: int) -> float:
    return (ns - T0_NS) / 1e9


def simulate(scenario: str, out: str | Path, seed: int | None = None, *, length_factor: float = 1.0,
             width_px: int | None = None, height_px: int | None = None, fps: float | None = None) -> dict:
    """Simulate ``scenario`` and write its MCAP log to ``out`` (atomically). Returns a summary.

    ``seed=None`` takes the scenario's default seed; ``length_factor`` scales the field length
    (plants per row, log duration); ``width_px``, ``height_px`` and ``fps`` override the camera
    (the intrinsics scale with the image size, so the field of view stays)."""
    sc = get_scenario(scenario)
    if not (length_factor > 0 and math.isfinite(length_factor)):
        raise FieldevalError(f"simulate: length_factor must be a positive number, got {length_factor}")
    for name, val in (("width_px", width_px), ("height_px", height_px), ("fps", fps)):
        if val is not None and not (val > 0):
            raise FieldevalError(f"simulate: {name} must be positive, got {val}")
    seed = sc.seed if seed is None else int(seed)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return _simulate(sc, Path(out), seed, float(length_factor), sc.camera.resized(width_px, height_px, fps))
    finally:
        cv2.setNumThreads(threads)


def _simulate(sc: Scenario, out: Path, seed: int, length_factor: float, cam: CameraSpec) -> dict:
    rig = load_rig(sc.pipeline)
    rng = {n: np.random.default_rng(s) for n, s in zip(_STREAMS, np.random.SeedSequence(seed).spawn(len(_STREAMS)))}
    W, H = cam.width_px, cam.height_px
    K = intrinsic_matrix(cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px)
    R0, C0 = nominal_camera(rig)
    fp = image_footprint(K, R0, C0, W, H)  # vehicle frame
    fx0, fx1, fy0, fy1 = fp[:, 0].min(), fp[:, 0].max(), fp[:, 1].min(), fp[:, 1].max()
    # the pipeline's trigger line is a row of the scenario's native image; a resized camera
    # keeps it at the same relative height (the same ground line)
    trigger_line_px = rig.trigger_line_frac * H

    seeds = layout(sc.field, rig, fy1 + sc.field.lead_m, rng["layout"], length_factor)
    run_m = max(s.y_m + 0.7 * s.diameter_m for s in seeds) + sc.field.tail_m
    m = sc.motion
    v_low = m.speed_m_s * (1.0 - m.speed_fluct_frac - m.speed_jitter_frac)
    motion = make_motion(m, sc.vibration, rig, run_m / v_low + 2.0, rng["motion"])
    t_end = time_at_chassis_y(motion, run_m)
    n_frames = int(math.floor(t_end * cam.fps)) + 1
    frame_ns = [T0_NS + int(round(k * 1e9 / cam.fps)) for k in range(n_frames)]
    frame_t = np.array([_t(ns) for ns in frame_ns])

    margin = 0.3
    mosaic, plants, n_weeds = build_field(
        sc.field, rig, seeds, (fx0 - margin, fx1 + margin),
        (float(chassis_y(motion, 0.0)) + fy0 - margin, float(chassis_y(motion, t_end)) + fy1 + margin), rng["field"])
    light = make_lighting(sc.lighting, t_end, W, H, rng["lighting"])

    poses = [true_camera(motion, rig, float(t)) for t in frame_t]
    boxes = []
    for _, (R, C) in zip(frame_t, poses):
        yc = C[1] - rig.camera_y_m
        boxes.append(frame_boxes(plants, K, R, C, W, H, (yc + fy0 - 0.3, yc + fy1 + 0.3)))

    dets = detect(boxes, exposure_error(light, frame_t), W, H, sc.perception, rng["onboard"])
    decisions = decide(dets, frame_t, K, R0, C0, rig, sc.machine, motion, trigger_line_px, t_end, rng["decide"])
    cmds_ns: list[tuple[int, tuple[bool, ...]]] = []
    for t, state in command_stream(decisions, rig.n_nozzles):
        ns = _ns(t)
        if cmds_ns and cmds_ns[-1][0] == ns:
            cmds_ns[-1] = (ns, state)
        else:
            cmds_ns.append((ns, state))
    intervals = valve_intervals([(_t(ns), st) for ns, st in cmds_ns], rig.n_nozzles, t_end)
    stain_list = stains(intervals, motion, rig, sc.machine)

    boom = boom_trace(sc, rig, intervals, t_end, int(rng["hydraulics"].integers(2**31)))

    topics = rig.topics
    end_ns = _ns(t_end) + 50_000_000
    streams = [
        iter([(T0_NS, 0, topics["gt_plants"], "std_msgs/msg/String",
               rec.string_msg({"schema": "fieldeval/ground_truth_plants/1", "plants": [p.as_json() for p in plants]}))]),
        _frame_stream(sc, cam, K, rig, mosaic, light, motion, poses, boxes, frame_ns, (fx0, fx1, fy0, fy1),
                      rng["frames"], rng["recording"], topics),
        _wheel_stream(motion, rig, t_end, topics["wheels"]),
        ((_ns(t) + 500_000, 4, topics["pressure"], "sensor_msgs/msg/FluidPressure",
          rec.fluid_pressure(_ns(t), p, boom.sensor_variance_pa2)) for t, p in zip(boom.sensor_t_s, boom.sensor_pa)),
        ((_ns(t), 5, topics["pump"], "std_msgs/msg/Float32", rec.float32(u)) for t, u in zip(boom.control_t_s, boom.pwm)),
        ((ns + 200_000, 6, topics["valves"], "fieldeval_msgs/msg/ValveCommand", rec.valve_command(ns, st))
         for ns, st in cmds_ns),
        _pose_stream(motion, rig, t_end, topics["gt_pose"]),
        iter([(end_ns, 8, topics["gt_stains"], "std_msgs/msg/String",
               rec.string_msg({"schema": "fieldeval/ground_truth_stains/1", "stains": stain_list}))]),
    ]
    meta = {"pipeline": rig.pipeline_file, "scenario": sc.name, "seed": str(seed), "fieldeval_version": __version__,
            "length_factor": repr(length_factor), "camera": f"{W}x{H}@{cam.fps:g}fps"}
    n_msgs, size = rec.write_log(out, streams, meta)

    sprayed = {p.id for p in plants for s in stain_list
               if s["nozzle"] == p.row and s["y_start_m"] <= p.y_max_m and s["y_end_m"] >= p.y_min_m}
    return {"scenario": sc.name, "seed": seed, "path": str(out), "size_bytes": size, "n_messages": n_msgs,
            "n_frames": n_frames, "width_px": W, "height_px": H, "fps": cam.fps, "duration_s": round(t_end, 3),
            "n_plants": len(plants), "n_weed_tufts": n_weeds, "n_light_changes": int(len(light.step_t_s)),
            "n_triggered": len(decisions),
            "n_valve_commands": len(cmds_ns), "n_stains": len(stain_list), "n_plants_sprayed": len(sprayed)}


def _frame_stream(sc: Scenario, cam: CameraSpec, K: np.ndarray, rig: Rig, mosaic: Mosaic, light: Lighting,
                  motion: Motion, poses, boxes, frame_ns, footprint, rng_frames: np.random.Generator,
                  rng_rec: np.random.Generator, topics: dict) -> Iterator[rec.Record]:
    """Frames (rendered on demand), CameraInfo at 1 Hz and the per-frame GT boxes."""
    W, H = cam.width_px, cam.height_px
    spec = sc.lighting
    delays_ns = (6_000_000 + rng_rec.uniform(0, 3_000_000, len(frame_ns))).astype(np.int64)
    info_every = max(int(round(cam.fps)), 1)
    for k, ((R, C), ns) in enumerate(zip(poses, frame_ns)):
        t = _t(ns)
        img = warp_ground(mosaic, K, R, C, W, H)
        shade = light.static_gain
        if spec.shadow_strength > 0:
            yc = float(chassis_y(motion, t))
            polys = [p + np.array([0.0, yc]) for p in shadow_polygons(footprint, light, t)]
            shade = shade * (1.0 - np.float32(spec.shadow_strength) * shadow_mask(polys, K, R, C, W, H, 0.03 * W))
        img = apply_camera_effects(img, channel_gain(light, t), shade, spec.noise_sd, spec.blur_sigma_px, rng_frames)
        log_ns = ns + int(delays_ns[k])
        yield (log_ns, 0, topics["frames"], "sensor_msgs/msg/CompressedImage",
               rec.compressed_image(ns, encode_jpeg(img, cam.jpeg_quality)))
        if k % info_every == 0:
            yield (log_ns, 1, topics["camera_info"], "sensor_msgs/msg/CameraInfo",
                   rec.camera_info(ns, W, H, cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px))
        yield (log_ns, 2, topics["gt_boxes"], "std_msgs/msg/String",
               rec.string_msg({"schema": "fieldeval/ground_truth_boxes/1", "frame_stamp_ns": ns, "boxes": boxes[k]}))


def _wheel_stream(motion: Motion, rig: Rig, t_end: float, topic: str) -> Iterator[rec.Record]:
    n = int(math.floor(t_end * 1e9 / WHEEL_PERIOD_NS)) + 1
    stamps = [T0_NS + k * WHEEL_PERIOD_NS for k in range(n)]
    pos = wheel_positions_rad(motion, np.array([_t(s) for s in stamps]))
    for s, (left, right) in zip(stamps, pos):
        yield (s + 1_000_000, 3, topic, "sensor_msgs/msg/JointState", rec.joint_state(s, rig.wheel_joints, (left, right)))


def _pose_stream(motion: Motion, rig: Rig, t_end: float, topic: str) -> Iterator[rec.Record]:
    n = int(math.floor(t_end * 1e9 / POSE_PERIOD_NS)) + 1
    stamps = [T0_NS + k * POSE_PERIOD_NS for k in range(n)]
    t = np.array([_t(s) for s in stamps])
    b, z = boom_y(motion, t), boom_z(motion, rig, t)
    for s, bi, zi in zip(stamps, b, z):
        yield (s, 7, topic, "geometry_msgs/msg/PoseStamped", rec.boom_pose(s, 0.0, bi, zi))
