"""Tiny logs with every role of docs/conventions.md and known values, for tests.

``make_tiny_log(...)`` builds the messages and the tables the readers must return for them
(computed here from the written values, not through fieldeval's readers);
``write_tiny_log(path, ...)`` writes them as ROS 2 MCAP with fieldeval's McapLogWriter;
``write_rosbag2`` / ``write_rosbag1`` write the same messages with rosbags' own writers;
``convert_log`` converts a log with ``rosbags.convert``.

Known values are exact in their wire types (float64, float32 for the pump, integer
nanoseconds), so everything must come back bit for bit.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd

from fieldeval import __version__
from fieldeval.logs.msgdefs import typestore
from fieldeval.logs.roles import DEFAULT_TOPICS
from fieldeval.logs.writer import McapLogWriter, header

T0_NS = 1_700_000_000_000_000_000
ALL_ROLES = tuple(DEFAULT_TOPICS)
WHEEL_JOINTS = ("wheel_left_joint", "wheel_right_joint")
TICKS_PER_REV = 2048
FRAME_LATENCY_NS = 12_345_678      # header.stamp = capture time, log time is later
TYPES = {
    "frames": "sensor_msgs/msg/CompressedImage", "camera_info": "sensor_msgs/msg/CameraInfo",
    "wheels": "sensor_msgs/msg/JointState", "pressure": "sensor_msgs/msg/FluidPressure",
    "pump": "std_msgs/msg/Float32", "valves": "fieldeval_msgs/msg/ValveCommand",
    "gt_plants": "std_msgs/msg/String", "gt_boxes": "std_msgs/msg/String",
    "gt_pose": "geometry_msgs/msg/PoseStamped", "gt_stains": "std_msgs/msg/String",
}


@dataclass
class Event:
    topic: str
    msgtype: str
    msg: dict[str, Any]      # ROS 2 field names; byte arrays as bytes, number arrays as lists
    log_time_ns: int


@dataclass
class TinyLog:
    """What was written, and what the readers must return for it."""

    events: list[Event]
    topics: dict[str, str]                         # role -> topic (roles written)
    frames: list[tuple[int, int, str, Any]]        # (stamp_ns, log_time_ns, encoding, data)
    camera_info: dict[str, Any] | None
    tables: dict[str, pd.DataFrame]                # role -> expected reader table
    metadata: dict[str, dict[str, str]]
    path: Path | None = None
    counts: dict[str, int] = field(default_factory=dict)   # topic -> messages

    @property
    def start_ns(self) -> int:
        return min(e.log_time_ns for e in self.events)

    @property
    def end_ns(self) -> int:
        return max(e.log_time_ns for e in self.events)


def _image(i: int, width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """BGR test image: soil-brown background, a green disc that moves down frame by frame,
    a little noise."""
    img = np.empty((height, width, 3), np.uint8)
    img[:] = (40, 70, 110)
    cy = (i * 3) % height
    cv2.circle(img, (width // 2, cy), max(3, width // 8), (40, 180, 60), -1)
    noise = rng.integers(0, 12, size=img.shape, dtype=np.uint8)
    return cv2.add(img, noise)


def _stable(df: pd.DataFrame, by) -> pd.DataFrame:
    return df.sort_values(by, kind="stable").reset_index(drop=True) if len(df) else df


def make_tiny_log(n_frames: int = 20, frame_hz: float = 10.0, *, width: int = 64, height: int = 48,
                  image: str = "jpeg", n_nozzles: int = 4, wheel_hz: float = 50.0,
                  pressure_hz: float = 100.0, pump_hz: float = 20.0, pose_hz: float = 100.0,
                  roles: Iterable[str] = ALL_ROLES, topics: dict[str, str] | None = None,
                  drop: dict[str, tuple[float, float]] | None = None, seed: int = 0,
                  pipeline: str = "zhou2021.toml", t0_ns: int = T0_NS) -> TinyLog:
    """Messages of a short run (n_frames / frame_hz seconds) and their expected tables.

    image: "jpeg" or "png" (CompressedImage) or "rgb8" / "bgr8" / "mono8" (Image).
    drop: role -> (start_s, end_s): messages of that role with log time in
    [t0 + start_s, t0 + end_s) are left out (to make gaps).
    """
    roles = tuple(roles)
    topics = {r: (topics or {}).get(r, DEFAULT_TOPICS[r]) for r in roles}
    rng = np.random.default_rng(seed)
    duration_ns = round(n_frames * 1e9 / frame_hz)
    drop = drop or {}
    events: list[Event] = []

    def keep(role: str, t: int) -> bool:
        if role not in roles:
            return False
        if role in drop:
            a, b = drop[role]
            return not (t0_ns + round(a * 1e9) <= t < t0_ns + round(b * 1e9))
        return True

    def add(role: str, msg: dict, t: int, msgtype: str | None = None) -> bool:
        if not keep(role, t):
            return False
        events.append(Event(topics[role], msgtype or TYPES[role], msg, t))
        return True

    def ticks(hz: float, offset_ns: int = 0) -> list[int]:
        n = int(math.floor(duration_ns * hz / 1e9))
        return [t0_ns + offset_ns + round(k * 1e9 / hz) for k in range(n)]

    tables: dict[str, pd.DataFrame] = {}

    # camera_info: one message at t0
    cam = None
    if add("camera_info", {
        "header": header(t0_ns, "camera"), "height": height, "width": width,
        "distortion_model": "plumb_bob", "d": [-0.12, 0.034, 0.001, -0.002, 0.0],
        "k": [80.5, 0.0, 31.5, 0.0, 81.25, 23.5, 0.0, 0.0, 1.0],
        "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "p": [80.5, 0.0, 31.5, 0.0, 0.0, 81.25, 23.5, 0.0, 0.0, 0.0, 1.0, 0.0],
        "binning_x": 0, "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}, t0_ns):
        cam = {"width": width, "height": height, "fx": 80.5, "fy": 81.25, "cx": 31.5, "cy": 23.5,
               "distortion_model": "plumb_bob", "distortion_coeffs": [-0.12, 0.034, 0.001, -0.002, 0.0],
               "frame_id": "camera", "stamp_ns": t0_ns}

    # ground-truth plants: one message near the start
    plants = [{"id": k, "row": k % n_nozzles, "x_min_m": -0.11 + 0.25 * k, "x_max_m": 0.12 + 0.25 * k,
               "y_min_m": 0.40 + 0.3 * k, "y_max_m": 0.63 + 0.3 * k} for k in range(3)]
    if add("gt_plants", {"data": json.dumps({"schema": "fieldeval/ground_truth_plants/1",
                                             "plants": plants})}, t0_ns + 1_000_000):
        tables["gt_plants"] = pd.DataFrame({
            "plant_id": np.array([p["id"] for p in plants], np.int64),
            "row": np.array([p["row"] for p in plants], np.int64),
            **{k: np.array([p[k] for p in plants], np.float64)
               for k in ("x_min_m", "x_max_m", "y_min_m", "y_max_m")}})

    # frames and one ground-truth boxes message per frame (same log time)
    frames, box_rows = [], []
    period = round(1e9 / frame_hz)
    for i in range(n_frames):
        t = t0_ns + 50_000_000 + i * period
        stamp = t - FRAME_LATENCY_NS
        img = _image(i, width, height, rng)
        if image in ("jpeg", "png"):
            ok, enc = cv2.imencode(".jpg" if image == "jpeg" else ".png", img)
            assert ok
            data = enc.tobytes()
            msg, truth, mtype = {"header": header(stamp, "camera"), "format": image, "data": data}, data, None
        else:
            if image == "bgr8":
                raw, truth = img, img
            elif image == "rgb8":
                raw, truth = img[:, :, ::-1], img
            elif image == "mono8":
                gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
                raw, truth = gray, np.repeat(gray[:, :, None], 3, axis=2)
            else:
                raise ValueError(image)
            ch = 1 if image == "mono8" else 3
            msg = {"header": header(stamp, "camera"), "height": height, "width": width,
                   "encoding": image, "is_bigendian": 0, "step": width * ch,
                   "data": np.ascontiguousarray(raw).tobytes()}
            mtype = "sensor_msgs/msg/Image"
        if add("frames", msg, t, mtype):
            frames.append((stamp, t, image, truth))
        boxes = [{"plant_id": k, "x_min_px": 10.5 + i + k, "y_min_px": 20.0 + k,
                  "x_max_px": 30.25 + i + k, "y_max_px": 40.0 + 2 * k, "truncated": (i + k) % 4 == 0}
                 for k in range(i % 3)]          # frames with 0, 1 or 2 boxes
        if add("gt_boxes", {"data": json.dumps({"schema": "fieldeval/ground_truth_boxes/1",
                                                "frame_stamp_ns": stamp, "boxes": boxes})}, t):
            box_rows += [(stamp, b) for b in boxes]
    if "gt_boxes" in roles:
        tables["gt_boxes"] = pd.DataFrame({
            "frame_stamp_ns": np.array([s for s, _ in box_rows], np.int64),
            "plant_id": np.array([b["plant_id"] for _, b in box_rows], np.int64),
            **{k: np.array([b[k] for _, b in box_rows], np.float64)
               for k in ("x_min_px", "y_min_px", "x_max_px", "y_max_px")},
            "truncated": np.array([b["truncated"] for _, b in box_rows], bool)})

    # wheels: quantized encoder angles; joint order changes between messages
    tick = 2 * math.pi / TICKS_PER_REV
    rows = []
    for k, t in enumerate(ticks(wheel_hz, 2_000_000)):
        left, right = 3 * k * tick, (3 * k + k // 10) * tick
        if k % 2 == 0:
            names, pos = ["wheel_left_joint", "wheel_right_joint", "caster_joint"], [left, right, 0.5]
        else:
            names, pos = ["caster_joint", "wheel_right_joint", "wheel_left_joint"], [0.5, right, left]
        stamp = t - 1_000_000
        if add("wheels", {"header": header(stamp, "base"), "name": names, "position": pos,
                          "velocity": [], "effort": []}, t):
            rows.append((stamp, left, right))
    if "wheels" in roles:
        tables["wheels"] = pd.DataFrame({"t_ns": np.array([r[0] for r in rows], np.int64),
                                         "left_rad": np.array([r[1] for r in rows], np.float64),
                                         "right_rad": np.array([r[2] for r in rows], np.float64)})

    # boom pressure
    rows = []
    for k, t in enumerate(ticks(pressure_hz, 3_000_000)):
        p = 300000.0 + 125.0 * (k % 7) - 0.25 * k
        stamp = t - 500_000
        if add("pressure", {"header": header(stamp, "boom"), "fluid_pressure": p, "variance": 0.0}, t):
            rows.append((stamp, p))
    if "pressure" in roles:
        tables["pressure"] = pd.DataFrame({"t_ns": np.array([r[0] for r in rows], np.int64),
                                           "pressure_pa": np.array([r[1] for r in rows], np.float64)})

    # pump command (no header: sample time = log time); values exact in float32
    rows = []
    for k, t in enumerate(ticks(pump_hz, 4_000_000)):
        v = 100.0 + 0.5 * (k % 40)
        if add("pump", {"data": v}, t):
            rows.append((t, v))
    if "pump" in roles:
        tables["pump"] = pd.DataFrame({"t_ns": np.array([r[0] for r in rows], np.int64),
                                       "pwm": np.array([r[1] for r in rows], np.float64)})

    # valve commands on change: nozzle j open when bit j of k is set
    rows = []
    for k, t in enumerate(ticks(4.0, 5_000_000)):
        states = [bool((k >> j) & 1) for j in range(n_nozzles)]
        stamp = t - 2_000_000
        if add("valves", {"header": header(stamp, "boom"), "open": states}, t):
            rows.append((stamp, t, states))
    if "valves" in roles:
        tables["valves"] = pd.DataFrame({
            "t_ns": np.array([r[0] for r in rows], np.int64),
            "log_time_ns": np.array([r[1] for r in rows], np.int64),
            **{f"open_{j}": np.array([r[2][j] for r in rows], bool) for j in range(n_nozzles)}})

    # true boom pose
    rows = []
    for _k, t in enumerate(ticks(pose_hz, 6_000_000)):
        x, y, z = 0.01, 0.5 * (t - t0_ns) / 1e9, 0.3
        if add("gt_pose", {"header": header(t, "field"),
                           "pose": {"position": {"x": x, "y": y, "z": z},
                                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}, t):
            rows.append((t, x, y, z))
    if "gt_pose" in roles:
        tables["gt_pose"] = pd.DataFrame({"t_ns": np.array([r[0] for r in rows], np.int64),
                                          **{c: np.array([r[i + 1] for r in rows], np.float64)
                                             for i, c in enumerate(("x_m", "y_m", "z_m"))}})

    # ground-truth stains: one message at the end
    stains = [{"nozzle": (2 * k + 1) % n_nozzles, "y_start_m": 0.37 + 0.3 * k, "y_end_m": 0.66 + 0.3 * k}
              for k in range(3)]
    if add("gt_stains", {"data": json.dumps({"schema": "fieldeval/ground_truth_stains/1",
                                             "stains": stains})}, t0_ns + duration_ns + 60_000_000):
        tables["gt_stains"] = _stable(pd.DataFrame({
            "nozzle": np.array([s["nozzle"] for s in stains], np.int64),
            "y_start_m": np.array([s["y_start_m"] for s in stains], np.float64),
            "y_end_m": np.array([s["y_end_m"] for s in stains], np.float64)}), ["nozzle", "y_start_m"])

    for role in ("wheels", "pressure", "pump", "valves", "gt_pose"):
        if role in tables:
            tables[role] = _stable(tables[role], "t_ns")
    events.sort(key=lambda e: e.log_time_ns)     # stable: same-time events keep build order
    counts: dict[str, int] = {}
    for e in events:
        counts[e.topic] = counts.get(e.topic, 0) + 1
    meta = {"fieldeval": {"pipeline": pipeline, "scenario": "tiny", "seed": str(seed),
                          "fieldeval_version": __version__}}
    return TinyLog(events, topics, frames, cam, tables, meta, None, counts)


def write_mcap(path: str | Path, tiny: TinyLog, chunk_size: int = 16 * 1024,
               metadata: bool = True) -> Path:
    path = Path(path)
    with McapLogWriter(path, chunk_size=chunk_size) as w:
        for e in tiny.events:
            w.write(e.topic, e.msgtype, e.msg, e.log_time_ns)
        if metadata:
            for name, data in tiny.metadata.items():
                w.add_metadata(name, data)
    tiny.path = path
    return path


def write_tiny_log(path: str | Path, n_frames: int = 20, *, chunk_size: int = 16 * 1024,
                   metadata: bool = True, **kwargs) -> TinyLog:
    """make_tiny_log(n_frames, **kwargs) written as ROS 2 MCAP to ``path``; returns the truth."""
    tiny = make_tiny_log(n_frames, **kwargs)
    write_mcap(path, tiny, chunk_size=chunk_size, metadata=metadata)
    return tiny


# --------------------------------------------------------------------------------------
# rosbags writers


_NP_DTYPES = {"bool": np.bool_, "int8": np.int8, "uint8": np.uint8, "byte": np.uint8, "char": np.uint8,
              "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32,
              "int64": np.int64, "uint64": np.uint64, "float32": np.float32, "float64": np.float64}


def to_rosbags(ts, msgtype: str, d: dict[str, Any], seq: int = 0):
    """A rosbags message object from a ROS 2 style dict (ROS 1 typestores: upper-case
    CameraInfo fields are filled from the lower-case keys, Header.seq = ``seq``)."""
    from rosbags.typesys.base import Nodetype

    _, fields = ts.fielddefs[msgtype]
    kwargs = {}
    for name, (kind, desc) in fields:
        if name in d:
            v = d[name]
        elif name.lower() in d:
            v = d[name.lower()]
        elif name == "seq":
            v = seq
        else:
            raise KeyError(f"{msgtype}: no value for field {name}")
        if kind == Nodetype.NAME:
            v = to_rosbags(ts, desc, v, seq)
        elif kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            (sub_kind, sub_desc), _ = desc
            if sub_kind == Nodetype.NAME:
                v = [to_rosbags(ts, sub_desc, x, seq) for x in v]
            elif sub_desc[0] == "string":
                v = list(v)
            elif isinstance(v, (bytes, bytearray)):
                v = np.frombuffer(v, dtype=np.uint8).copy()
            else:
                v = np.asarray(v, dtype=_NP_DTYPES[sub_desc[0]])
        kwargs[name] = v
    return ts.types[msgtype](**kwargs)


def write_rosbag2(path: str | Path, tiny: TinyLog, storage: str = "sqlite3") -> Path:
    """The tiny log as a ROS 2 bag folder written by rosbags' Writer (sqlite3 or mcap)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    path = Path(path)
    if path.exists():
        shutil.rmtree(path)
    ts = typestore(2)
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {}
        for e in tiny.events:
            if e.topic not in conns:
                conns[e.topic] = w.add_connection(e.topic, e.msgtype, typestore=ts)
            w.write(conns[e.topic], e.log_time_ns, ts.serialize_cdr(to_rosbags(ts, e.msgtype, e.msg), e.msgtype))
    tiny.path = path
    return path


def write_rosbag1(path: str | Path, tiny: TinyLog) -> Path:
    """The tiny log as a ROS 1 bag written by rosbags' Writer with the Noetic typestore."""
    from rosbags.rosbag1 import Writer

    path = Path(path)
    path.unlink(missing_ok=True)
    ts = typestore(1)
    with Writer(path) as w:
        conns = {}
        for i, e in enumerate(tiny.events):
            if e.topic not in conns:
                conns[e.topic] = w.add_connection(e.topic, e.msgtype, typestore=ts)
            w.write(conns[e.topic], e.log_time_ns,
                    ts.serialize_ros1(to_rosbags(ts, e.msgtype, e.msg, seq=i), e.msgtype))
    tiny.path = path
    return path


def convert_log(src: str | Path, dst: str | Path, storage: str = "sqlite3") -> Path:
    """rosbags.convert: ROS 2 (MCAP file or bag) -> ROS 2 bag folder (storage "sqlite3" or
    "mcap") or, when ``dst`` ends in .bag, a ROS 1 bag (and ROS 1 -> ROS 2)."""
    from rosbags.convert import convert

    dst = Path(dst)
    convert([Path(src)], dst, dst_storage=storage, dst_version=9, compress=None, compress_mode="file",
            default_typestore=typestore(2), typestore=None, exclude_topics=[], include_topics=[],
            exclude_msgtypes=[], include_msgtypes=[])
    return dst
