"""Field logs for tests from real photographs (or any drawn ground), written independently of
fieldeval's simulator.

The ground is a strip of images laid end to end along the direction of travel at
``GROUND_PX_M`` (0.75 mm) per ground pixel, centred laterally on the boom (field x = 0). The
rig is the one of ``pipelines/zhou2021.toml`` (read from that file): a camera looking straight
down (tilt 0) from 0.8 m, ``camera_y_m`` = 0.60 m ahead of the nozzle line, centred (x = 0).
Each frame is the ground under the camera, resampled to 320 x 240 at 1.5 mm per pixel
(fx = fy = 0.8 m / 1.5 mm = 533.33 px, cx = 159.5, cy = 119.5: pixel centres at integers,
the image spans [-0.5, 319.5] x [-0.5, 239.5], the convention of the intrinsic matrix, of
fieldeval's detector boxes and of its simulator's truth boxes). With tilt 0 the image's top
edge is the far (forward, +y) side and image x to the right is field +x (docs/conventions.md).

Geometry of a log (field frame, boom b(t0) = 0, constant speed v):

* the camera window of the first frame starts ``lead_in_m`` before the first image, so with
  ``lead_in_m = 0`` the first frame shows the first image exactly and its plants are in view at
  the first encoder sample: the first image's near edge lies at y = camera_y_m - 0.18 m;
* camera and wheel encoders start at the same instant t0; frames at ``fps``, wheels, and the
  true boom pose at 100 Hz, until the camera window reaches the end of the ground strip;
* after the last image the strip goes on for ``lead_out_m`` of bare soil (no plants), so that the
  boom passes the last plants before the log ends.

Topics (docs/conventions.md defaults): CompressedImage (JPEG, quality 90), CameraInfo (one, no
distortion), JointState (``wheel_left_joint``, ``wheel_right_joint``, rad, quantized down to
2048 ticks/rev, wheel radius 0.30 m), ``/ground_truth/plants`` (every labelled plant is a
target), ``/ground_truth/boxes`` (one per frame) and ``/ground_truth/boom_pose`` (100 Hz,
y = b(t), z = 0.30 m nozzle height). No valve commands. Pressure: none by default (the replay
then uses ``[actuate].nominal_pressure_pa``); ``pressure_pa=`` adds a constant FluidPressure
at 100 Hz. The MCAP gets the metadata record ``fieldeval`` with ``pipeline = zhou2021.toml``,
written before the messages so that a log cut short still names its pipeline.

Written with ``mcap`` / ``mcap-ros2-support`` directly (message definitions from
``fieldeval.logs.msgdefs``); nothing from ``fieldeval/sim/`` or fieldeval's own log writer.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from conftest import aral_tobacco_dir
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer as Ros2Writer

from fieldeval.logs.msgdefs import msgdef_text

REPO = Path(__file__).resolve().parents[1]
PIPELINE_FILE = REPO / "pipelines" / "zhou2021.toml"
T0_NS = 1_700_000_000 * 10**9
GROUND_PX_M = 0.00075            # ground strip: 0.75 mm per pixel (a 640 x 480 photo = 0.48 m x 0.36 m)
IMAGE_W_PX, IMAGE_H_PX = 320, 240
IMAGE_PX_M = 0.0015              # 1.5 mm per image pixel on the ground
WHEEL_HZ = 100.0
POSE_HZ = 100.0
JPEG_QUALITY = 90
SOIL_BGR = (92.0, 118.0, 146.0)  # light dry soil for the lead-in / lead-out strip
PHOTO_STEP = 6                   # every 6th photo: consecutive numbers are often the same spot
N_PHOTOS = 30

TOPICS = {
    "frames": "/camera/image/compressed", "camera_info": "/camera/camera_info",
    "wheels": "/wheel/joint_states", "pressure": "/boom/pressure",
    "gt_plants": "/ground_truth/plants", "gt_boxes": "/ground_truth/boxes",
    "gt_pose": "/ground_truth/boom_pose",
}
TYPES = {
    "frames": "sensor_msgs/msg/CompressedImage", "camera_info": "sensor_msgs/msg/CameraInfo",
    "wheels": "sensor_msgs/msg/JointState", "pressure": "sensor_msgs/msg/FluidPressure",
    "gt_plants": "std_msgs/msg/String", "gt_boxes": "std_msgs/msg/String",
    "gt_pose": "geometry_msgs/msg/PoseStamped",
}
#: Box in a ground image's pixels, origin at the top-left corner of its top-left pixel:
#: (x_min, y_min, x_max, y_max); y down = towards the near (rear) side.
Box = tuple[float, float, float, float]


# --------------------------------------------------------------------------------------
# rig and data


def zhou_rig() -> dict:
    """``[rig]`` of pipelines/zhou2021.toml (the rig the test logs are made for)."""
    rig = tomllib.loads(PIPELINE_FILE.read_text())["rig"]
    if rig["camera_tilt_deg"] != 0.0 or rig["camera_x_m"] != 0.0:
        raise ValueError(f"{PIPELINE_FILE}: the test log writer needs a centred downward camera")
    return rig


def yolo_boxes(label_file: Path, width_px: int, height_px: int) -> list[Box]:
    """YOLO ``class cx cy w h`` (normalized) lines -> pixel boxes, clipped to the image."""
    boxes = []
    for line in label_file.read_text().splitlines():
        parts = line.split()
        if len(parts) < 5:
            continue
        cx, cy, w, h = (float(v) for v in parts[1:5])
        x0, x1 = np.clip([(cx - w / 2) * width_px, (cx + w / 2) * width_px], 0.0, width_px)
        y0, y1 = np.clip([(cy - h / 2) * height_px, (cy + h / 2) * height_px], 0.0, height_px)
        if x1 > x0 and y1 > y0:
            boxes.append((float(x0), float(y0), float(x1), float(y1)))
    return boxes


def tobacco_photos(step: int = PHOTO_STEP, n: int = N_PHOTOS) -> tuple[list[Path], list[np.ndarray], list[list[Box]]]:
    """A fixed choice of the shared photos (sorted, every ``step``-th, the first ``n``):
    (paths, BGR images, label boxes in pixels)."""
    d = aral_tobacco_dir()
    paths = sorted((d / "images").glob("*.jpg"))[::step][:n]
    images, boxes = [], []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{p}: not a readable image")
        images.append(img)
        boxes.append(yolo_boxes(d / "labels" / f"{p.stem}.txt", img.shape[1], img.shape[0]))
    return paths, images, boxes


def soil(height_px: int, width_px: int, rng: np.random.Generator, base_bgr=SOIL_BGR) -> np.ndarray:
    """Bare soil: a base colour with smooth brightness mottling (the same in every channel, so
    the excess green 2G - R - B stays flat) and a little per-channel grain."""
    coarse = rng.normal(0.0, 14.0, (height_px // 8 + 2, width_px // 8 + 2)).astype(np.float32)
    lum = cv2.resize(coarse, (width_px, height_px), interpolation=cv2.INTER_CUBIC)
    img = np.asarray(base_bgr, np.float32)[None, None, :] + lum[:, :, None]
    img += rng.normal(0.0, 2.0, (height_px, width_px, 3)).astype(np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------
# what was written


@dataclass
class FieldLog:
    """A written log and its truth (field frame, docs/conventions.md)."""

    path: Path
    t0_ns: int
    speed_m_s: float
    fps: float
    frame_stamps_ns: np.ndarray
    wheel_stamps_ns: np.ndarray
    plants: pd.DataFrame            # plant_id, row, x_min_m, x_max_m, y_min_m, y_max_m
    boxes: pd.DataFrame             # frame_index, frame_stamp_ns, plant_id, x_min_px .. y_max_px, truncated
    rig: dict
    camera: dict                    # fx, fy, cx, cy, width, height
    ground_start_m: float           # field y of the first image's near edge
    ground_end_m: float             # field y of the last image's far edge (before the lead-out)
    n_messages: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def start_ns(self) -> int:
        """First wheel stamp (= first frame stamp)."""
        return int(self.wheel_stamps_ns[0])

    @property
    def end_ns(self) -> int:
        """Last wheel stamp."""
        return int(self.wheel_stamps_ns[-1])

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    def boom_y_m(self, t_ns) -> np.ndarray:
        """True boom position b(t) = v (t - t0)."""
        return self.speed_m_s * (np.asarray(t_ns, np.float64) - self.t0_ns) / 1e9

    def fully_seen_ids(self) -> set[int]:
        """Plants with an untruncated box in at least one frame."""
        b = self.boxes
        return set(b.loc[~b["truncated"], "plant_id"].astype(int).tolist())


# --------------------------------------------------------------------------------------
# geometry


def camera_model(rig: dict) -> dict:
    """Intrinsics that make 1.5 mm per pixel on the ground from the rig's camera height."""
    f = rig["camera_height_m"] / IMAGE_PX_M
    return {"fx": f, "fy": f, "cx": (IMAGE_W_PX - 1) / 2, "cy": (IMAGE_H_PX - 1) / 2,
            "width": IMAGE_W_PX, "height": IMAGE_H_PX}


def nearest_nozzle(x_m: float, nozzle_x_m: Sequence[float]) -> int:
    return int(np.argmin(np.abs(np.asarray(nozzle_x_m, float) - x_m)))


def project_box(p: dict, y_cam_m: float, cam: dict, height_m: float) -> tuple[list[float], bool] | None:
    """Field extent of a plant -> image box (pinhole, camera straight down at field
    (0, y_cam_m, height_m)), clipped to [-0.5, W - 0.5] x [-0.5, H - 0.5]; None if not visible."""
    u0 = cam["cx"] + cam["fx"] * p["x_min_m"] / height_m
    u1 = cam["cx"] + cam["fx"] * p["x_max_m"] / height_m
    v0 = cam["cy"] - cam["fy"] * (p["y_max_m"] - y_cam_m) / height_m   # far edge = top
    v1 = cam["cy"] - cam["fy"] * (p["y_min_m"] - y_cam_m) / height_m
    box = [u0, v0, u1, v1]
    lo_u, hi_u, lo_v, hi_v = -0.5, cam["width"] - 0.5, -0.5, cam["height"] - 0.5
    clipped = [min(max(u0, lo_u), hi_u), min(max(v0, lo_v), hi_v), min(max(u1, lo_u), hi_u), min(max(v1, lo_v), hi_v)]
    if clipped[2] - clipped[0] <= 1e-9 or clipped[3] - clipped[1] <= 1e-9:
        return None
    truncated = any(abs(a - b) > 1e-9 for a, b in zip(box, clipped))
    return clipped, truncated


def _strip(grounds: Sequence[np.ndarray], lead_in_px: int, lead_out_px: int,
           rng: np.random.Generator) -> np.ndarray:
    """Ground strip as one image, far end at the top: [lead-out, image n-1, ..., image 0, lead-in]."""
    width = grounds[0].shape[1]
    parts = [soil(lead_out_px, width, rng)] if lead_out_px else []
    parts += [np.ascontiguousarray(g) for g in reversed(grounds)]
    if lead_in_px:
        parts.append(soil(lead_in_px, width, rng))
    return np.vstack(parts)


def render_frame(strip: np.ndarray, strip_far_m: float, y_cam_m: float, window_px: tuple[int, int]) -> np.ndarray:
    """The image under the camera: the ground window centred on ``y_cam_m`` (bilinear at
    sub-pixel position), downscaled with INTER_AREA to 320 x 240."""
    win_w, win_h = window_px
    # continuous row (edge origin) of the window centre; getRectSubPix wants pixel-centre coordinates
    u_centre = (strip_far_m - y_cam_m) / GROUND_PX_M
    centre = ((strip.shape[1] - 1) / 2.0, u_centre - 0.5)
    window = cv2.getRectSubPix(strip, (win_w, win_h), centre)
    return cv2.resize(window, (IMAGE_W_PX, IMAGE_H_PX), interpolation=cv2.INTER_AREA)


# --------------------------------------------------------------------------------------
# messages


def _stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // 1_000_000_000), "nanosec": int(t_ns % 1_000_000_000)}


def _header(t_ns: int, frame_id: str) -> dict:
    return {"stamp": _stamp(t_ns), "frame_id": frame_id}


def _camera_info(t_ns: int, cam: dict) -> dict:
    fx, fy, cx, cy = cam["fx"], cam["fy"], cam["cx"], cam["cy"]
    return {"header": _header(t_ns, "camera"), "height": cam["height"], "width": cam["width"],
            "distortion_model": "plumb_bob", "d": [0.0] * 5,
            "k": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
            "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "p": [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}


class _Mcap:
    """Messages collected, then written in log-time order (ties: order of addition)."""

    def __init__(self) -> None:
        self.items: list[tuple[int, int, str, str, dict]] = []

    def add(self, role: str, msg: dict, log_time_ns: int) -> None:
        self.items.append((int(log_time_ns), len(self.items), TOPICS[role], TYPES[role], msg))

    def write(self, path: Path, metadata: dict[str, dict[str, str]], chunk_size: int) -> int:
        with open(path, "wb") as f:
            w = Ros2Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            # metadata first: a log cut short still names its pipeline
            for name, data in metadata.items():
                w.add_metadata(name, {str(k): str(v) for k, v in data.items()})
            schemas = {}
            for t, _, topic, msgtype, msg in sorted(self.items, key=lambda it: (it[0], it[1])):
                if msgtype not in schemas:
                    schemas[msgtype] = w.register_msgdef(msgtype, msgdef_text(msgtype))
                w.write_message(topic, schemas[msgtype], msg, log_time=t, publish_time=t)
            w.finish()
        return len(self.items)


# --------------------------------------------------------------------------------------
# the writer


def ground_plants(grounds: Sequence[np.ndarray], boxes: Sequence[Sequence[Box]], ground_start_m: float,
                  nozzle_x_m: Sequence[float]) -> pd.DataFrame:
    """Plant extents in the field frame from boxes in the ground images (image i starts at
    ``ground_start_m`` + the lengths of images 0..i-1; its top row is its far end).
    Ids in order of (y_min, x_min)."""
    rows = []
    y_seg = ground_start_m
    for img, bxs in zip(grounds, boxes):
        h_px, w_px = img.shape[:2]
        for x0, y0, x1, y1 in bxs:
            x_min, x_max = (x0 - w_px / 2) * GROUND_PX_M, (x1 - w_px / 2) * GROUND_PX_M
            y_min, y_max = y_seg + (h_px - y1) * GROUND_PX_M, y_seg + (h_px - y0) * GROUND_PX_M
            rows.append((x_min, x_max, y_min, y_max))
        y_seg += h_px * GROUND_PX_M
    rows.sort(key=lambda r: (r[2], r[0]))
    return pd.DataFrame({
        "plant_id": np.arange(len(rows), dtype=np.int64),
        "row": np.array([nearest_nozzle((r[0] + r[1]) / 2, nozzle_x_m) for r in rows], np.int64),
        "x_min_m": [r[0] for r in rows], "x_max_m": [r[1] for r in rows],
        "y_min_m": [r[2] for r in rows], "y_max_m": [r[3] for r in rows],
    }).astype({"x_min_m": float, "x_max_m": float, "y_min_m": float, "y_max_m": float})


def write_field_log(path: str | Path, grounds: Sequence[np.ndarray], boxes: Sequence[Sequence[Box]], *,
                    speed_m_s: float = 0.4, fps: float = 15.0, lead_in_m: float = 0.0, lead_out_m: float = 0.9,
                    pressure_pa: float | None = None, seed: int = 0, t0_ns: int = T0_NS,
                    pipeline: str = "zhou2021.toml", chunk_size: int = 256 * 1024) -> FieldLog:
    """Write a field log over a strip of BGR ground images (all the same width, 0.75 mm per
    pixel, laid end to end in the order given) with plant boxes in each image's pixels; see
    the module docstring for the geometry. Returns the truth."""
    if not grounds or len(grounds) != len(boxes):
        raise ValueError("need one list of boxes per ground image, and at least one image")
    widths = {g.shape[1] for g in grounds}
    if len(widths) != 1:
        raise ValueError(f"ground images must share one width, got {sorted(widths)}")
    rig = zhou_rig()
    cam = camera_model(rig)
    height_m, cam_y_m = rig["camera_height_m"], rig["camera_y_m"]
    half_along_m = cam["height"] / 2 * height_m / cam["fy"]
    win = (round(IMAGE_W_PX * IMAGE_PX_M / GROUND_PX_M), round(IMAGE_H_PX * IMAGE_PX_M / GROUND_PX_M))
    rng = np.random.default_rng(seed)
    lead_in_px, lead_out_px = round(lead_in_m / GROUND_PX_M), round(lead_out_m / GROUND_PX_M)
    strip = _strip(grounds, lead_in_px, lead_out_px, rng)

    strip_near_m = cam_y_m - half_along_m            # window near edge of the first frame (b = 0)
    ground_start_m = strip_near_m + lead_in_px * GROUND_PX_M
    ground_end_m = ground_start_m + sum(g.shape[0] for g in grounds) * GROUND_PX_M
    strip_far_m = strip_near_m + strip.shape[0] * GROUND_PX_M
    plants = ground_plants(grounds, boxes, ground_start_m, rig["nozzle_x_m"])
    plant_dicts = plants.to_dict("records")

    # frames until the camera window reaches the strip's far end
    b_last_m = strip_far_m - half_along_m - cam_y_m
    n_frames = int(math.floor(b_last_m / speed_m_s * fps + 1e-9)) + 1
    frame_ns = np.array([t0_ns + round(k * 1e9 / fps) for k in range(n_frames)], np.int64)
    t_end_ns = int(frame_ns[-1])
    wheel_ns = np.arange(t0_ns, t_end_ns + 1, round(1e9 / WHEEL_HZ), dtype=np.int64)
    pose_ns = np.arange(t0_ns, t_end_ns + 1, round(1e9 / POSE_HZ), dtype=np.int64)

    out = _Mcap()
    out.add("camera_info", _camera_info(t0_ns, cam), t0_ns)
    extents = ("x_min_m", "x_max_m", "y_min_m", "y_max_m")
    gt_plants = [{"id": int(p["plant_id"]), "row": int(p["row"]), **{k: float(p[k]) for k in extents}}
                 for p in plant_dicts]
    out.add("gt_plants", {"data": json.dumps({"schema": "fieldeval/ground_truth_plants/1", "plants": gt_plants})},
            t0_ns)

    box_rows = []
    for k, t in enumerate(frame_ns):
        y_cam = speed_m_s * (t - t0_ns) / 1e9 + cam_y_m
        img = render_frame(strip, strip_far_m, y_cam, win)
        ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        assert ok
        out.add("frames", {"header": _header(int(t), "camera"), "format": "jpeg", "data": jpg.tobytes()}, t)
        frame_boxes = []
        for p in plant_dicts:
            hit = project_box(p, y_cam, cam, height_m)
            if hit is None:
                continue
            (x0, y0, x1, y1), truncated = hit
            frame_boxes.append({"plant_id": int(p["plant_id"]), "x_min_px": x0, "y_min_px": y0,
                                "x_max_px": x1, "y_max_px": y1, "truncated": bool(truncated)})
            box_rows.append((k, int(t), int(p["plant_id"]), x0, y0, x1, y1, bool(truncated)))
        out.add("gt_boxes", {"data": json.dumps({"schema": "fieldeval/ground_truth_boxes/1",
                                                 "frame_stamp_ns": int(t), "boxes": frame_boxes})}, t)

    tick_rad = 2 * math.pi / rig["encoder_ticks_per_rev"]
    joints = list(rig["wheel_joints"])
    for t in wheel_ns:
        angle = speed_m_s * (t - t0_ns) / 1e9 / rig["wheel_radius_m"]
        q = math.floor(angle / tick_rad + 1e-9) * tick_rad
        out.add("wheels", {"header": _header(int(t), "base_link"), "name": joints, "position": [q, q],
                           "velocity": [], "effort": []}, t)
    for t in pose_ns:
        out.add("gt_pose", {"header": _header(int(t), "field"), "pose": {
            "position": {"x": 0.0, "y": speed_m_s * (t - t0_ns) / 1e9, "z": rig["nozzle_height_m"]},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}, t)
    if pressure_pa is not None:
        for t in wheel_ns:
            out.add("pressure", {"header": _header(int(t), "boom"), "fluid_pressure": float(pressure_pa),
                                 "variance": 0.0}, t)

    path = Path(path)
    n = out.write(path, {"fieldeval": {"pipeline": pipeline, "scenario": "realfield-test", "seed": str(seed)}},
                  chunk_size)
    boxes_df = pd.DataFrame(box_rows, columns=["frame_index", "frame_stamp_ns", "plant_id", "x_min_px", "y_min_px",
                                               "x_max_px", "y_max_px", "truncated"])
    boxes_df = boxes_df.astype({"frame_index": "int64", "frame_stamp_ns": "int64", "plant_id": "int64",
                                "truncated": bool})
    return FieldLog(path=path, t0_ns=t0_ns, speed_m_s=speed_m_s, fps=fps, frame_stamps_ns=frame_ns,
                    wheel_stamps_ns=wheel_ns, plants=plants, boxes=boxes_df, rig=rig, camera=cam,
                    ground_start_m=ground_start_m, ground_end_m=ground_end_m, n_messages=n)


def write_tobacco_log(path: str | Path, *, step: int = PHOTO_STEP, n_photos: int = N_PHOTOS, **kwargs) -> FieldLog:
    """The real-photo log: the fixed choice of shared tobacco photos as the ground strip, 0.4 m/s,
    15 fps, plants in view in the first frame (``write_field_log`` defaults)."""
    paths, images, boxes = tobacco_photos(step, n_photos)
    if not paths:
        raise FileNotFoundError(f"no photos under {aral_tobacco_dir() / 'images'}")
    log = write_field_log(path, images, boxes, **kwargs)
    log.extra["photos"] = [p.name for p in paths]
    return log
