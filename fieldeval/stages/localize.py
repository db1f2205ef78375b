"""localize: pixel boxes -> ground boxes in the vehicle and odometry frames.

Camera models: the inverse pinhole model of Nasir et al. 2023 (Eq 1-5; camera height h_c
and tilt phi from the rig, intrinsics from CameraInfo), or Zhou's conveyor scale r_p
(pixel per mm, a downward camera). The vehicle pose at each frame is the along-track
distance from the wheel encoders (docs/conventions.md, odometry frame).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .. import geometry
from ..errors import FieldevalError
from ..pipeline import stage


def odometry(wheels: pd.DataFrame, wheel_radius_m: float) -> pd.DataFrame:
    """Along-track distance s (m) since the first wheel sample: mean wheel angle x radius."""
    if len(wheels) < 2:
        raise FieldevalError(f"the wheel encoder topic has {len(wheels)} message(s); at least 2 are needed "
                             "to measure the distance travelled")
    angle = wheels[["left_rad", "right_rad"]].to_numpy(float).mean(axis=1)
    return pd.DataFrame({"t_ns": wheels["t_ns"].to_numpy("int64"), "s_m": (angle - angle[0]) * wheel_radius_m})


def distance_at(odo: pd.DataFrame, t_ns) -> np.ndarray:
    """s(t) by linear interpolation between encoder samples (held outside their span)."""
    return np.interp(np.asarray(t_ns, dtype=np.float64), odo["t_ns"].to_numpy(np.float64), odo["s_m"].to_numpy())


def speed_at(odo: pd.DataFrame, t_ns, window_s: float) -> np.ndarray:
    """Mean encoder speed (m/s) over the ``window_s`` before each time (causal)."""
    t = np.asarray(t_ns, dtype=np.float64)
    t0 = np.maximum(t - window_s * 1e9, float(odo["t_ns"].iloc[0]))
    dt = np.maximum((t - t0) / 1e9, 1e-9)
    return (distance_at(odo, t) - distance_at(odo, t0)) / dt


def camera_intrinsics(cfg: dict, camera_info: dict | None) -> tuple[np.ndarray, int, int]:
    """K and image size: ``[rig].camera_matrix`` if given, else the log's CameraInfo."""
    rig = cfg["rig"]
    if "camera_matrix" in rig:
        fx, fy, cx, cy = rig["camera_matrix"]
        w, h = rig.get("image_size_px", [int(2 * cx + 1), int(2 * cy + 1)])
        return geometry.intrinsic_matrix(fx, fy, cx, cy), int(w), int(h)
    if not camera_info:
        raise FieldevalError("no camera intrinsics: the log has no camera_info topic "
                             f"({cfg['topics']['camera_info']}) and the pipeline sets no [rig].camera_matrix")
    ci = camera_info
    return geometry.intrinsic_matrix(ci["fx"], ci["fy"], ci["cx"], ci["cy"]), int(ci["width"]), int(ci["height"])


def boxes_to_vehicle_frame(det: pd.DataFrame, cfg: dict, K: np.ndarray) -> pd.DataFrame:
    """Ground extents of the boxes relative to the boom: lateral x, along-track y (m).

    The four box corners are projected; the ground box is their axis-aligned hull.
    """
    rig = cfg["rig"]
    u = det[["x_min_px", "x_max_px", "x_max_px", "x_min_px"]].to_numpy(float)
    v = det[["y_min_px", "y_min_px", "y_max_px", "y_max_px"]].to_numpy(float)
    if cfg["localize"]["camera_model"] == "pixel_per_mm":
        if "pixels_per_mm" not in cfg["localize"]:
            raise FieldevalError("[localize].camera_model = 'pixel_per_mm' needs [localize].pixels_per_mm")
        gx, gy = geometry.pixel_per_mm_to_ground(u, v, cfg["localize"]["pixels_per_mm"], K[0, 2], K[1, 2],
                                                 rig["camera_x_m"], rig["camera_y_m"])
    else:
        R = geometry.camera_rotation(np.radians(rig["camera_tilt_deg"]))
        C = geometry.camera_centre(rig["camera_height_m"], rig["camera_x_m"], rig["camera_y_m"])
        gx, gy = geometry.pixel_to_ground(u, v, K, R, C)
    return pd.DataFrame({"x_min_m": gx.min(axis=1), "x_max_m": gx.max(axis=1),
                         "y_near_m": gy.min(axis=1), "y_far_m": gy.max(axis=1)})


@stage(version=1, sections=("rig", "localize", "detect", "schedule"))
def localize(detect: dict, read: dict, cfg) -> dict:
    """Ground boxes of all detections (vehicle frame relative to the boom, and odometry
    frame ``s``), plus the odometry table ``s(t)``."""
    rig = cfg["rig"]
    odo = odometry(read["wheels"], rig["wheel_radius_m"])
    K, width, height = camera_intrinsics(cfg, read.get("camera_info"))
    det = detect["detections"]
    ground = boxes_to_vehicle_frame(det, cfg, K)
    border = cfg["detect"]["ignore_border_px"]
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
        "speed_m_s": speed_at(odo, det["stamp_ns"], cfg["schedule"]["speed_window_s"]),
    })
    valid = np.isfinite(out[["x_min_m", "y_near_m"]].to_numpy()).all(axis=1)
    return {"ground_detections": out[valid].reset_index(drop=True), "odometry": odo}
