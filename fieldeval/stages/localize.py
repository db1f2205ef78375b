"""localize: pixel boxes -> ground boxes in the vehicle and odometry frames.

Camera models: the inverse pinhole model of Nasir et al. 2023 (Eq 1-5; camera height h_c
and tilt phi from the rig, intrinsics from CameraInfo), or Zhou's conveyor scale r_p
(pixel per mm, a downward camera). The vehicle pose at each frame is the along-track
distance of the read stage's travel table (docs/conventions.md, odometry frame).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .. import geometry
from ..errors import FieldevalError
from ..frames.detector import camera_intrinsics
from ..sections import Pipeline
from .graph import Output, Record, Table, stage


def odometry(travel: pd.DataFrame) -> pd.DataFrame:
    """The odometry frame ``t_ns, s_m``: the read stage's travel (along-track distance since
    the first sample, from whatever the wheels role is bound to); at least two samples."""
    if len(travel) < 2:
        raise FieldevalError(f"the travel (wheels) topic has {len(travel)} usable message(s); at least 2 are "
                             "needed to measure the distance travelled")
    return pd.DataFrame({"t_ns": travel["t_ns"].to_numpy("int64"), "s_m": travel["s_m"].to_numpy(np.float64)})


def distance_at(odo: pd.DataFrame, t_ns) -> np.ndarray:
    """s(t) by linear interpolation between encoder samples (held outside their span: callers
    that may ask outside it check :func:`encoder_span_ns` first)."""
    return np.interp(np.asarray(t_ns, dtype=np.float64), odo["t_ns"].to_numpy(np.float64), odo["s_m"].to_numpy())


def encoder_span_ns(odo: pd.DataFrame) -> tuple[int, int]:
    """First and last encoder stamp: the only times at which the vehicle pose is known."""
    t = odo["t_ns"].to_numpy("int64")
    return int(t[0]), int(t[-1])


def speed_at(odo: pd.DataFrame, t_ns, window_s: float) -> np.ndarray:
    """Mean encoder speed (m/s) over the ``window_s`` before each time (causal).

    Where fewer than ``window_s / 2`` of encoder history precede ``t`` (the first frames of
    a log, when camera and encoders start together), the window that follows ``t`` is used
    instead: an on-board system would wait for it, and a speed of 0 from a window of zero
    length is no estimate. Outside the encoder span, or where the usable window is shorter
    than ``window_s / 2``, the speed is unknown: NaN, never a floor value.
    """
    t = np.asarray(t_ns, dtype=np.float64)
    first, last = (float(v) for v in encoder_span_ns(odo))
    w = window_s * 1e9
    t0 = np.maximum(t - w, first)
    t1 = t.copy()
    short = (t1 - t0) < w / 2
    t1 = np.where(short, np.minimum(t0 + w, last), t1)
    dt = t1 - t0
    v = (distance_at(odo, t1) - distance_at(odo, t0)) / np.maximum(dt / 1e9, 1e-9)
    unknown = (t < first) | (t > last) | (dt < w / 2)
    return np.where(unknown, np.nan, v)


def ground_to_image(cfg: Pipeline, K: np.ndarray) -> np.ndarray:
    """3x3 homography [u, v, 1] ~ H [x, y, 1] from the ground (vehicle frame, m) to the image
    (px) of the pipeline's camera model: Nasir Eq 1-5, or Zhou's constant scale r_p."""
    rig, loc = cfg.rig, cfg.localize
    if loc.camera_model == "pixel_per_mm":
        k = _pixels_per_mm(cfg) * 1000.0   # px per m
        return np.array([[k, 0.0, K[0, 2] - k * rig.camera_x_m],
                         [0.0, -k, K[1, 2] + k * rig.camera_y_m], [0.0, 0.0, 1.0]])
    R = geometry.camera_rotation(np.radians(rig.camera_tilt_deg))
    C = geometry.camera_centre(rig.camera_height_m, rig.camera_x_m, rig.camera_y_m)
    return geometry.ground_to_image_homography(K, R, C)


def _pixels_per_mm(cfg: Pipeline) -> float:
    if cfg.localize.pixels_per_mm is None:
        raise FieldevalError("[localize].camera_model = 'pixel_per_mm' needs [localize].pixels_per_mm")
    return cfg.localize.pixels_per_mm


def camera_view_m(cfg: Pipeline, K: np.ndarray, width_px: int, height_px: int) -> dict[str, float]:
    """The hull of the ground the camera sees, relative to the boom (vehicle frame, m)."""
    image = pd.DataFrame({"x_min_px": [-0.5], "x_max_px": [width_px - 0.5],
                          "y_min_px": [-0.5], "y_max_px": [height_px - 0.5]})
    g = boxes_to_vehicle_frame(image, cfg, K).iloc[0]
    return {k: float(g[k]) for k in ("x_min_m", "x_max_m", "y_near_m", "y_far_m")}


def boxes_to_vehicle_frame(det: pd.DataFrame, cfg: Pipeline, K: np.ndarray) -> pd.DataFrame:
    """Ground extents of the boxes relative to the boom: lateral x, along-track y (m).

    The four box corners are projected; the ground box is their axis-aligned hull.
    """
    rig = cfg.rig
    u = det[["x_min_px", "x_max_px", "x_max_px", "x_min_px"]].to_numpy(float)
    v = det[["y_min_px", "y_min_px", "y_max_px", "y_max_px"]].to_numpy(float)
    if cfg.localize.camera_model == "pixel_per_mm":
        gx, gy = geometry.pixel_per_mm_to_ground(u, v, _pixels_per_mm(cfg), K[0, 2], K[1, 2],
                                                 rig.camera_x_m, rig.camera_y_m)
    else:
        R = geometry.camera_rotation(np.radians(rig.camera_tilt_deg))
        C = geometry.camera_centre(rig.camera_height_m, rig.camera_x_m, rig.camera_y_m)
        gx, gy = geometry.pixel_to_ground(u, v, K, R, C)
    return pd.DataFrame({"x_min_m": gx.min(axis=1), "x_max_m": gx.max(axis=1),
                         "y_near_m": gy.min(axis=1), "y_far_m": gy.max(axis=1)})


def pose_span_ns(read: dict, odo: pd.DataFrame) -> dict[str, int]:
    """The span in which the boom pose is known: the encoder span, intersected with the
    ground-truth pose's span when the log has one (the footprint then uses that pose).
    Commands, bands and volumes outside it are clipped or excluded, never placed by
    holding the last known pose (docs/architecture.md, "Trust at the edges")."""
    start, end = encoder_span_ns(odo)
    pose = read.get("gt_pose")
    if pose is not None and len(pose) >= 2:
        start, end = max(start, int(pose["t_ns"].iloc[0])), min(end, int(pose["t_ns"].iloc[-1]))
    return {"start_ns": start, "end_ns": end}


#: What the stage returns (checked by the runner: fieldeval.stages.graph.Table).
OUTPUTS: dict[str, Output] = {
    "ground_detections": Table({"det_id": "int64", "frame_index": "int64", "stamp_ns": "int64",
                                "y_max_px": "float64", "truncated": "bool", "x_min_m": "float64",
                                "x_max_m": "float64", "y_near_m": "float64", "y_far_m": "float64",
                                "s_boom_m": "float64", "s_near_m": "float64", "s_far_m": "float64",
                                "speed_m_s": "float64"}),
    "odometry": Table({"t_ns": "int64", "s_m": "float64"}),
    "span": Record(),
    "camera": Record(),
}


@stage(version=4, sections=("rig", "localize", "detect", "schedule"), outputs=OUTPUTS)
def localize(detect: dict, read: dict, camera: dict, cfg: Pipeline) -> dict:
    """Ground boxes of the detections in frames inside the encoder span (vehicle frame
    relative to the boom, and odometry frame ``s``), the odometry table ``s(t)``, the span
    in which the boom pose is known (``span``) and the camera's image size and ground view
    (``camera``)."""
    odo = odometry(read["travel"])
    K, width, height = camera_intrinsics(cfg, camera.get("camera_info"))
    det = detect["detections"]
    ground = boxes_to_vehicle_frame(det, cfg, K)
    border = cfg.detect.ignore_border_px
    truncated = ((det["x_min_px"] <= border) | (det["y_min_px"] <= border)
                 | (det["x_max_px"] >= width - border) | (det["y_max_px"] >= height - border))
    s_boom = distance_at(odo, det["stamp_ns"])
    out = pd.DataFrame({
        "det_id": np.arange(len(det), dtype=np.int64),
        "frame_index": det["frame_index"].to_numpy("int64"),
        "stamp_ns": det["stamp_ns"].to_numpy("int64"),
        "y_max_px": det["y_max_px"].to_numpy(float),
        "truncated": truncated.to_numpy(bool),
        **{c: ground[c].to_numpy() for c in ground},
        "s_boom_m": s_boom,
        "s_near_m": s_boom + ground["y_near_m"].to_numpy(),
        "s_far_m": s_boom + ground["y_far_m"].to_numpy(),
        "speed_m_s": speed_at(odo, det["stamp_ns"], cfg.schedule.speed_window_s),
    })
    first, last = encoder_span_ns(odo)
    stamps = out["stamp_ns"].to_numpy("int64")
    in_span = (stamps >= first) & (stamps <= last)
    valid = np.isfinite(out[["x_min_m", "y_near_m"]].to_numpy()).all(axis=1) & in_span
    camera = {"width_px": width, "height_px": height, "view_m": camera_view_m(cfg, K, width, height),
              "ground_to_image": ground_to_image(cfg, K).tolist(),
              "n_detections_outside_encoder_span": int((~in_span).sum())}
    return {"ground_detections": out[valid].reset_index(drop=True), "odometry": odo,
            "span": pose_span_ns(read, odo), "camera": camera}
