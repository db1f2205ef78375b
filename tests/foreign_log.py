"""Logs in other dialects for tests: a native log rewritten the way other sprayers record a
field run (issue 20), each with its survey as CSV files.

Every writer reads a native log (docs/conventions.md) with fieldeval's reader
(:func:`read_native`) and writes, by code other than the simulator's:

1. ``write_foreign_log`` (MCAP, fieldeval's McapLogWriter), a typical ROS 2 sprayer:
   - the frames and camera_info as they are, on other topic names;
   - ``nav_msgs/msg/Odometry`` instead of the wheel JointState: ``pose.pose.position.x`` = the
     along-track distance mean(left, right) x wheel_radius_m (computed here from the wheel
     angles and the rig of the pipeline file, read with tomllib), header stamps = the wheel
     stamps, ``twist.twist.linear.x`` = the finite-difference speed;
   - the valves as ``std_msgs/msg/UInt8MultiArray`` (one 0/1 per nozzle, no header), each at
     the log time of the original command's header stamp (so sample time = issue time);
   - the boom pressure as ``std_msgs/msg/Float32`` in bar (no header: at the log time of the
     original sample's stamp);
2. ``write_ros2_dialect`` (a ROS 2 bag, rosbags' rosbag2 Writer and ROS 2 type store):
   ``geometry_msgs/msg/TwistStamped`` travel (``twist.linear.x`` = :func:`along_track_speed`,
   central differences of the distance at the wheel stamps), ``std_msgs/msg/Float32`` pressure
   in bar, one ``std_msgs/msg/Bool`` topic per nozzle (a message when that nozzle's state
   changes, the first one with its first state, at the log time of the original command);
3. ``write_ros1_dialect`` (a ROS 1 bag, rosbags' rosbag1 Writer): custom types that only the
   bag's connection records define (``my_robot_msgs/WheelTicks``: header, both wheel angles
   and the distance; ``my_robot_msgs/BoomPressure``: header, float32 ``kpa``) and a
   ``std_msgs/UInt8`` valve bitmask (bit i = nozzle i, at the original command's stamp);

none with ground-truth topics, a pump or a ``fieldeval`` metadata record; the surveyed plants
and stains as CSV files from the native log's ground-truth JSON (:func:`write_survey`).
Everything a test compares against is computed here from what was written.
"""

from __future__ import annotations

import csv
import json
import shutil
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from logfactory import to_rosbags

from fieldeval.logs.reader import open_log
from fieldeval.logs.writer import McapLogWriter, header

ROOT = Path(__file__).resolve().parent.parent
ZHOU = ROOT / "pipelines" / "zhou2021.toml"

#: role -> topic of the foreign dialect.
FOREIGN_TOPICS = {
    "frames": "/front_camera/image/compressed",
    "camera_info": "/front_camera/camera_info",
    "wheels": "/odom",
    "pressure": "/boom/pressure_bar",
    "valves": "/sprayer/valves",
}
FOREIGN_TYPES = {
    "frames": "sensor_msgs/msg/CompressedImage",
    "camera_info": "sensor_msgs/msg/CameraInfo",
    "wheels": "nav_msgs/msg/Odometry",
    "pressure": "std_msgs/msg/Float32",
    "valves": "std_msgs/msg/UInt8MultiArray",
}
#: Native topics (pipelines/zhou2021.toml, docs/conventions.md).
NATIVE = {"frames": "/camera/image/compressed", "camera_info": "/camera/camera_info",
          "wheels": "/wheel/joint_states", "pressure": "/boom/pressure", "valves": "/valves/command",
          "gt_plants": "/ground_truth/plants", "gt_stains": "/ground_truth/stains"}
PA_PER_BAR = 100_000.0
PA_PER_KPA = 1_000.0

#: Dialect 2 (ROS 2 bag): role -> topic; valves: one Bool topic per nozzle, NOZZLE_TOPIC.format(i).
ROS2_TOPICS = {"frames": "/camera/front/image_raw/compressed", "camera_info": "/camera/front/camera_info",
               "wheels": "/vehicle/twist", "pressure": "/boom/pressure_bar"}
NOZZLE_TOPIC = "/nozzle_{}/open"
#: Dialect 3 (ROS 1 bag): role -> topic, and the custom types only the bag defines.
ROS1_TOPICS = {"frames": "/usb_cam/image_raw/compressed", "camera_info": "/usb_cam/camera_info",
               "wheels": "/wheel_ticks", "pressure": "/boom_pressure", "valves": "/valve_mask"}
WHEEL_TICKS = "my_robot_msgs/msg/WheelTicks"
BOOM_PRESSURE = "my_robot_msgs/msg/BoomPressure"
WHEEL_TICKS_MSG = "std_msgs/Header header\nfloat64 left_rad\nfloat64 right_rad\nfloat64 distance_m\n"
BOOM_PRESSURE_MSG = "std_msgs/Header header\nfloat32 kpa\n"


@dataclass
class ForeignLog:
    """What was written and the values a reader must recover from it."""

    path: Path
    plants_csv: Path
    stains_csv: Path
    topics: dict[str, str]               # role -> topic in the foreign log
    plants: pd.DataFrame                 # the native ground truth (plant_id, row, x/y extents), field frame
    stains: pd.DataFrame                 # nozzle, y_start_m, y_end_m
    odometry: pd.DataFrame               # t_ns, s_m: the travel a reader must compute from what was written
    pressure_pa: pd.DataFrame            # t_ns, pressure_pa as the written value carries it
    n_nozzles: int
    distance: pd.DataFrame | None = None     # t_ns, s_m: mean(left, right) x radius since the first sample (native)
    valves: pd.DataFrame | None = None       # t_ns, open_0..: the valve state table a reader must recover
    bindings: dict[str, dict[str, Any]] = field(default_factory=dict)   # [topics] tables a user writes by hand


@dataclass
class NativeLog:
    """The messages of a native log that the dialects rewrite; ``order``: the message's place
    in the log (ties at one log time keep it)."""

    rig: dict[str, Any]
    frames: list[tuple[int, int, dict]]               # (log time, order, CompressedImage as dicts)
    camera_info: list[tuple[int, int, dict]]
    wheels: list[tuple[int, int, int, float, float]]  # (log time, order, stamp, left, right wheel angle rad)
    pressure: list[tuple[int, int, int, float]]       # (log time, order, stamp, Pa)
    valves: list[tuple[int, int, int, tuple[bool, ...]]]   # (log time, order, stamp = issue time, open states)
    plants: dict[str, Any]                            # ground-truth JSON
    stains: dict[str, Any]

    @property
    def n_nozzles(self) -> int:
        return len(self.rig["nozzle_x_m"])

    def distance_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(wheel stamps, mean(left, right) x wheel_radius_m): the odometry frame's distance
        (docs/conventions.md) before its first value is subtracted."""
        return (np.array([w[2] for w in self.wheels], np.int64),
                np.array([(w[3] + w[4]) / 2 for w in self.wheels]) * float(self.rig["wheel_radius_m"]))


def plain(msg: Any) -> Any:
    """A decoded ROS message as the dicts McapLogWriter writes (byte arrays as bytes)."""
    if isinstance(msg, (bytes, bytearray, memoryview)):
        return bytes(msg)
    if isinstance(msg, np.ndarray):
        return msg.tobytes() if msg.dtype == np.uint8 else msg.tolist()
    if isinstance(msg, (list, tuple)):
        return [plain(v) for v in msg]
    slots = getattr(msg, "__slots__", None)
    if slots:
        return {s: plain(getattr(msg, s)) for s in slots}
    return msg


def stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def rig_of(pipeline: Path) -> dict[str, Any]:
    return tomllib.loads(pipeline.read_text())["rig"]


def write_csv(path: Path, columns: list[str], rows: list[list[Any]]) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for r in rows:
            w.writerow([repr(v) if isinstance(v, float) else v for v in r])
    return path


def read_native(src: str | Path, pipeline: str | Path = ZHOU) -> NativeLog:
    """The frames, camera info, wheel angles, pressure, valve commands and ground truth of a
    native log, read with fieldeval's reader; the rig from ``pipeline`` (tomllib)."""
    rig = rig_of(Path(pipeline))
    left_joint, right_joint = rig["wheel_joints"]
    out = NativeLog(rig, [], [], [], [], [], {}, {})
    with open_log(src) as log:
        for k, (topic, t, payload) in enumerate(log.raw_messages(sorted(NATIVE.values()))):
            msg = log.decode(topic, payload, t)
            if topic == NATIVE["frames"]:
                out.frames.append((t, k, plain(msg)))
            elif topic == NATIVE["camera_info"]:
                out.camera_info.append((t, k, plain(msg)))
            elif topic == NATIVE["wheels"]:
                names, pos = list(msg.name), list(msg.position)
                out.wheels.append((t, k, stamp_ns(msg), pos[names.index(left_joint)], pos[names.index(right_joint)]))
            elif topic == NATIVE["pressure"]:
                out.pressure.append((t, k, stamp_ns(msg), float(msg.fluid_pressure)))
            elif topic == NATIVE["valves"]:
                states = tuple(bool(o) for o in msg.open)
                assert len(states) == out.n_nozzles, (len(states), out.n_nozzles)
                out.valves.append((t, k, stamp_ns(msg), states))
            elif topic == NATIVE["gt_plants"] and not out.plants:
                out.plants = json.loads(msg.data)
            elif topic == NATIVE["gt_stains"]:
                out.stains = json.loads(msg.data)      # the last message holds the stains
    assert out.plants and out.stains, f"{src} has no ground-truth plants / stains"
    return out


def write_survey(native: NativeLog, out_dir: Path, name: str, *, with_rows: bool = False,
                 survey_origin_m: tuple[float, float] = (0.0, 0.0)) -> tuple[pd.DataFrame, pd.DataFrame, Path, Path]:
    """The native ground truth as survey CSV files ``NAME_plants.csv`` / ``NAME_stains.csv``
    (numbers written with repr(): exact); returns (plants, stains, their paths)."""
    p_obj, s_obj = native.plants["plants"], native.stains["stains"]
    plants = pd.DataFrame({"plant_id": np.array([p["id"] for p in p_obj], np.int64),
                           "row": np.array([p["row"] for p in p_obj], np.int64),
                           **{k: np.array([p[k] for p in p_obj], np.float64)
                              for k in ("x_min_m", "x_max_m", "y_min_m", "y_max_m")}})
    plants = plants.sort_values("plant_id", kind="stable").reset_index(drop=True)
    stains = pd.DataFrame({"nozzle": np.array([s["nozzle"] for s in s_obj], np.int64),
                           "y_start_m": np.array([s["y_start_m"] for s in s_obj], np.float64),
                           "y_end_m": np.array([s["y_end_m"] for s in s_obj], np.float64)})
    stains = stains.sort_values(["nozzle", "y_start_m"], kind="stable").reset_index(drop=True)
    ox, oy = survey_origin_m
    cols = ["plant_id", "x_min_m", "x_max_m", "y_min_m", "y_max_m"] + (["row"] if with_rows else [])
    plants_csv = write_csv(out_dir / f"{name}_plants.csv", cols, [
        [int(p.plant_id), p.x_min_m + ox, p.x_max_m + ox, p.y_min_m + oy, p.y_max_m + oy]
        + ([int(p.row)] if with_rows else []) for p in plants.itertuples()])
    stains_csv = write_csv(out_dir / f"{name}_stains.csv", ["nozzle", "y_start_m", "y_end_m"],
                           [[int(s.nozzle), s.y_start_m + oy, s.y_end_m + oy] for s in stains.itertuples()])
    return plants, stains, plants_csv, stains_csv


def _odometry_msg(stamp: int, x: float, v: float) -> dict:
    return {"header": header(stamp, "odom"), "child_frame_id": "base_link",
            "pose": {"pose": {"position": {"x": x, "y": 0.0, "z": 0.0},
                              "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}, "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": {"x": v, "y": 0.0, "z": 0.0},
                                "angular": {"x": 0.0, "y": 0.0, "z": 0.0}}, "covariance": [0.0] * 36}}


def write_foreign_log(src: str | Path, out_dir: str | Path, *, pipeline: str | Path = ZHOU,
                      name: str = "foreign", with_rows: bool = False, second_image_topic: str | None = None,
                      survey_origin_m: tuple[float, float] = (0.0, 0.0)) -> ForeignLog:
    """Dialect 1: rewrite ``src`` into ``out_dir/NAME.mcap`` plus ``NAME_plants.csv`` / ``NAME_stains.csv``.

    with_rows: write the plants' ``row`` column (else the reader must take the nearest nozzle).
    second_image_topic: also copy the first two frames onto this topic (an ambiguous log).
    survey_origin_m: (boom_x_m, boom_start_y_m) added to the survey's coordinates, as a field
    team whose origin is elsewhere would measure them.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    native = read_native(src, pipeline)
    n = native.n_nozzles
    events: list[tuple[int, int, int, str, str, dict]] = []   # (log time, order, sub-order, topic, type, msg)
    for i, (t, k, d) in enumerate(native.frames):
        events.append((t, k, 0, FOREIGN_TOPICS["frames"], FOREIGN_TYPES["frames"], d))
        if second_image_topic and i < 2:
            events.append((t, k, 1, second_image_topic, FOREIGN_TYPES["frames"], d))
    events += [(t, k, 0, FOREIGN_TOPICS["camera_info"], FOREIGN_TYPES["camera_info"], d) for t, k, d in native.camera_info]
    pressure = []
    for _, k, s, pa in native.pressure:
        bar = float(np.float32(pa / PA_PER_BAR))
        pressure.append((s, bar * PA_PER_BAR))
        events.append((s, k, 0, FOREIGN_TOPICS["pressure"], FOREIGN_TYPES["pressure"], {"data": bar}))
    for _, k, s, states in native.valves:
        events.append((s, k, 0, FOREIGN_TOPICS["valves"], FOREIGN_TYPES["valves"],
                       {"layout": {"dim": [{"label": "nozzle", "size": n, "stride": n}], "data_offset": 0},
                        "data": bytes(int(o) for o in states)}))
    stamps, x_m = native.distance_m()
    speed = np.diff(x_m) / (np.diff(stamps) / 1e9)
    speed = np.concatenate([speed[:1], speed])
    late = 1 << 40                                 # after every native message at the same log time
    for (t, _, s, *_), x, v in zip(native.wheels, x_m, speed):
        events.append((t, late, 0, FOREIGN_TOPICS["wheels"], FOREIGN_TYPES["wheels"], _odometry_msg(s, float(x), float(v))))
    events.sort(key=lambda e: e[:3])
    path = out_dir / f"{name}.mcap"
    with McapLogWriter(path) as w:
        for t, _, _, topic, msgtype, msg in events:
            w.write(topic, msgtype, msg, t)
    plants, stains, plants_csv, stains_csv = write_survey(native, out_dir, name, with_rows=with_rows,
                                                          survey_origin_m=survey_origin_m)
    odometry = pd.DataFrame({"t_ns": stamps, "s_m": x_m - x_m[0]})
    return ForeignLog(path, plants_csv, stains_csv, dict(FOREIGN_TOPICS), plants, stains, odometry,
                      pd.DataFrame({"t_ns": np.array([s for s, _ in pressure], np.int64),
                                    "pressure_pa": np.array([p for _, p in pressure], np.float64)}), n,
                      distance=odometry.copy(),
                      bindings={"pressure": {"topic": FOREIGN_TOPICS["pressure"], "type": FOREIGN_TYPES["pressure"],
                                             "field": "data", "unit": "bar"}})


# --------------------------------------------------------------------------------------
# dialect 2: a ROS 2 bag, TwistStamped travel, Float32 bar, one Bool topic per nozzle


def along_track_speed(t_ns: np.ndarray, x_m: np.ndarray, difference: str = "central") -> np.ndarray:
    """Speed (m/s) at each sample from the distances. ``central``: (x[k+1] - x[k-1]) /
    (t[k+1] - t[k-1]) inside, one-sided at the first and last sample; ``forward``:
    (x[k+1] - x[k]) / (t[k+1] - t[k]), the last sample repeating the one before."""
    t = (t_ns - t_ns[0]) / 1e9
    fwd = np.diff(x_m) / np.diff(t)
    if difference == "forward":
        return np.concatenate([fwd, fwd[-1:]])
    v = np.empty_like(x_m)
    v[1:-1] = (x_m[2:] - x_m[:-2]) / (t[2:] - t[:-2])
    v[0], v[-1] = fwd[0], fwd[-1]
    return v


def trapezoid_m(t_ns: np.ndarray, v_m_s: np.ndarray) -> np.ndarray:
    """Distance since the first sample, sum of (v[k] + v[k+1]) / 2 x (t[k+1] - t[k]): what a
    reader integrating the speed by the trapezoidal rule (docs/conventions.md) must give."""
    s = [0.0]
    for k in range(len(v_m_s) - 1):
        s.append(s[-1] + (v_m_s[k] + v_m_s[k + 1]) / 2 * ((int(t_ns[k + 1]) - int(t_ns[k])) / 1e9))
    return np.array(s)


def _bool_changes(native: NativeLog) -> list[tuple[int, int, int, bool]]:
    """(log time, order, nozzle, state): a message when a nozzle's state changes, the first
    with its first state, at the original command's log time."""
    last: list[bool | None] = [None] * native.n_nozzles
    out = []
    for t, k, _, states in native.valves:
        for i, s in enumerate(states):
            if s != last[i]:
                out.append((t, k, i, s))
                last[i] = s
    return out


def _merged_states(changes: list[tuple[int, int, int, bool]], n: int) -> pd.DataFrame:
    """The state table one Bool topic per nozzle means (docs/conventions.md ``per_topic``): a
    row per message time, the other nozzles at their last state, closed before their first."""
    state = [False] * n
    rows: dict[int, list[bool]] = {}
    for t, _, i, s in changes:
        state[i] = s
        rows[t] = list(state)
    return pd.DataFrame({"t_ns": np.array(list(rows), np.int64),
                         **{f"open_{i}": [r[i] for r in rows.values()] for i in range(n)}})


def _write_rosbag2(path: Path, events: list[tuple], storage: str) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    if path.exists():
        shutil.rmtree(path)
    ts = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns: dict[str, Any] = {}
        for t, *_, topic, msgtype, msg in sorted(events, key=lambda e: e[:3]):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], t, ts.serialize_cdr(to_rosbags(ts, msgtype, msg), msgtype))
    return path


def _camera_events(native, tp: dict[str, str]) -> list[tuple]:
    """The frames and CameraInfo of ``native`` as they are, on the dialect's topic names ``tp``."""
    return ([(t, k, 0, tp["frames"], FOREIGN_TYPES["frames"], d) for t, k, d in native.frames]
            + [(t, k, 0, tp["camera_info"], FOREIGN_TYPES["camera_info"], d) for t, k, d in native.camera_info])


def write_ros2_dialect(src: str | Path, out_dir: str | Path, *, pipeline: str | Path = ZHOU, name: str = "ros2_dialect",
                       storage: str = "sqlite3", difference: str = "central") -> ForeignLog:
    """Dialect 2: ``src`` as the ROS 2 bag folder ``out_dir/NAME`` (storage ``sqlite3`` or
    ``mcap``) plus the survey CSVs (module doc); ``difference``: how the speed is taken
    (:func:`along_track_speed`). ``odometry`` is the trapezoid of the written speeds
    (:func:`trapezoid_m`), ``distance`` the native distance it approximates."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    native = read_native(src, pipeline)
    n, tp = native.n_nozzles, ROS2_TOPICS
    events = _camera_events(native, tp)
    bars = [float(np.float32(pa / PA_PER_BAR)) for *_, pa in native.pressure]
    events += [(s, k, 0, tp["pressure"], "std_msgs/msg/Float32", {"data": b})
               for (_, k, s, _), b in zip(native.pressure, bars)]
    changes = _bool_changes(native)
    events += [(t, k, i, NOZZLE_TOPIC.format(i), "std_msgs/msg/Bool", {"data": s}) for t, k, i, s in changes]
    stamps, x_m = native.distance_m()
    speed = along_track_speed(stamps, x_m, difference)
    zero = {"x": 0.0, "y": 0.0, "z": 0.0}
    events += [(t, k, 0, tp["wheels"], "geometry_msgs/msg/TwistStamped",
                {"header": header(s, "base_link"), "twist": {"linear": {**zero, "x": float(v)}, "angular": zero}})
               for (t, k, s, *_), v in zip(native.wheels, speed)]
    path = _write_rosbag2(out_dir / name, events, storage)
    plants, stains, plants_csv, stains_csv = write_survey(native, out_dir, name)
    topics = {**tp, "valves": ",".join(NOZZLE_TOPIC.format(i) for i in range(n))}
    return ForeignLog(path, plants_csv, stains_csv, topics, plants, stains,
                      pd.DataFrame({"t_ns": stamps, "s_m": trapezoid_m(stamps, speed)}),
                      pd.DataFrame({"t_ns": np.array([s for _, _, s, _ in native.pressure], np.int64),
                                    "pressure_pa": np.array(bars) * PA_PER_BAR}), n,
                      distance=pd.DataFrame({"t_ns": stamps, "s_m": x_m - x_m[0]}), valves=_merged_states(changes, n),
                      bindings={"pressure": {"topic": tp["pressure"], "type": "std_msgs/msg/Float32", "field": "data",
                                             "unit": "bar"},
                                "valves": {"topics": [NOZZLE_TOPIC.format(i) for i in range(n)], "encoding": "per_topic"}})


# --------------------------------------------------------------------------------------
# dialect 3: a ROS 1 bag, custom types known only from the bag, a valve bitmask


def _write_rosbag1(path: Path, events: list[tuple]) -> Path:
    """A ROS 1 bag (rosbags' Writer, Noetic type store plus the custom types registered here
    only: each connection record carries its full definition)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    path.unlink(missing_ok=True)
    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register({**get_types_from_msg(WHEEL_TICKS_MSG, WHEEL_TICKS), **get_types_from_msg(BOOM_PRESSURE_MSG, BOOM_PRESSURE)})
    with Writer(path) as w:
        conns: dict[str, Any] = {}
        for seq, (t, *_, topic, msgtype, msg) in enumerate(sorted(events, key=lambda e: e[:3])):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], t, ts.serialize_ros1(to_rosbags(ts, msgtype, msg, seq=seq), msgtype))
    return path


def write_ros1_dialect(src: str | Path, out_dir: str | Path, *, pipeline: str | Path = ZHOU,
                       name: str = "ros1_dialect") -> ForeignLog:
    """Dialect 3: ``src`` as the ROS 1 bag ``out_dir/NAME.bag`` plus the survey CSVs (module
    doc). WheelTicks at the wheels' log times with their stamps (``distance_m`` = mean(left,
    right) x radius); BoomPressure at the pressure's log times with its stamps; the bitmask at
    the commands' stamps."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    native = read_native(src, pipeline)
    n, tp = native.n_nozzles, ROS1_TOPICS
    events = _camera_events(native, tp)
    kpa = [float(np.float32(pa / PA_PER_KPA)) for *_, pa in native.pressure]
    events += [(t, k, 0, tp["pressure"], BOOM_PRESSURE, {"header": header(s, "boom"), "kpa": p})
               for (t, k, s, _), p in zip(native.pressure, kpa)]
    masks = [sum(1 << i for i, o in enumerate(states) if o) for *_, states in native.valves]
    events += [(s, k, 0, tp["valves"], "std_msgs/msg/UInt8", {"data": m}) for (_, k, s, _), m in zip(native.valves, masks)]
    stamps, x_m = native.distance_m()
    events += [(t, k, 0, tp["wheels"], WHEEL_TICKS, {"header": header(s, "base_link"), "left_rad": left,
                                                   "right_rad": right, "distance_m": float(x)})
               for (t, k, s, left, right), x in zip(native.wheels, x_m)]
    path = _write_rosbag1(out_dir / f"{name}.bag", events)
    plants, stains, plants_csv, stains_csv = write_survey(native, out_dir, name)
    valves = pd.DataFrame({"t_ns": np.array([s for _, _, s, _ in native.valves], np.int64),
                           **{f"open_{i}": [bool((m >> i) & 1) for m in masks] for i in range(n)}})
    distance = pd.DataFrame({"t_ns": stamps, "s_m": x_m - x_m[0]})
    return ForeignLog(path, plants_csv, stains_csv, dict(tp), plants, stains, distance,
                      pd.DataFrame({"t_ns": np.array([s for _, _, s, _ in native.pressure], np.int64),
                                    "pressure_pa": np.array(kpa) * PA_PER_KPA}), n,
                      distance=distance, valves=valves,
                      bindings={"wheels": {"topic": tp["wheels"], "type": WHEEL_TICKS, "field": "distance_m",
                                           "quantity": "distance", "unit": "m"},
                                "pressure": {"topic": tp["pressure"], "type": BOOM_PRESSURE, "field": "kpa", "unit": "kPa"},
                                "valves": {"topic": tp["valves"], "type": "std_msgs/msg/UInt8", "field": "data",
                                           "encoding": "bitmask"}})
