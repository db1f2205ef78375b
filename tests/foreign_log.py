"""A "foreign" log for tests: a native log rewritten the way a typical ROS 2 sprayer records
a field run (issue 20), with its survey as CSV files.

``write_foreign_log(src, out_dir)`` reads a native log (docs/conventions.md) with fieldeval's
reader and writes, with fieldeval's McapLogWriter:

- the frames and camera_info as they are, on other topic names;
- ``nav_msgs/msg/Odometry`` instead of the wheel JointState: ``pose.pose.position.x`` = the
  along-track distance mean(left, right) x wheel_radius_m (computed here from the wheel
  angles and the rig of the pipeline file, read with tomllib), header stamps = the wheel
  stamps, ``twist.twist.linear.x`` = the finite-difference speed;
- the valves as ``std_msgs/msg/UInt8MultiArray`` (one 0/1 per nozzle, no header), each at
  the log time of the original command's header stamp (so sample time = issue time);
- the boom pressure as ``std_msgs/msg/Float32`` in bar (no header: at the log time of the
  original sample's stamp);
- no ground-truth topics, no pump, no ``fieldeval`` metadata record;

and the surveyed plants and stains as CSV files from the native log's ground-truth JSON.
Everything a test compares against is computed here from what was written.
"""

from __future__ import annotations

import csv
import json
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from fieldeval.logs.reader import open_log
from fieldeval.logs.writer import McapLogWriter, header

ROOT = Path(__file__).resolve().parent.parent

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


@dataclass
class ForeignLog:
    """What was written and the values a reader must recover from it."""

    path: Path
    plants_csv: Path
    stains_csv: Path
    topics: dict[str, str]               # role -> topic in the foreign log
    plants: pd.DataFrame                 # the native ground truth (plant_id, row, x/y extents), field frame
    stains: pd.DataFrame                 # nozzle, y_start_m, y_end_m
    odometry: pd.DataFrame               # t_ns, s_m: along-track distance since the first sample
    pressure_pa: pd.DataFrame            # t_ns, pressure_pa as the Float32 bar value carries it
    n_nozzles: int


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


def write_foreign_log(src: str | Path, out_dir: str | Path, *, pipeline: str | Path = ROOT / "pipelines" / "zhou2021.toml",
                      name: str = "foreign", with_rows: bool = False, second_image_topic: str | None = None,
                      survey_origin_m: tuple[float, float] = (0.0, 0.0)) -> ForeignLog:
    """Rewrite ``src`` into ``out_dir/NAME.mcap`` plus ``NAME_plants.csv`` / ``NAME_stains.csv``.

    with_rows: write the plants' ``row`` column (else the reader must take the nearest nozzle).
    second_image_topic: also copy the first two frames onto this topic (an ambiguous log).
    survey_origin_m: (boom_x_m, boom_start_y_m) added to the survey's coordinates, as a field
    team whose origin is elsewhere would measure them.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rig = rig_of(Path(pipeline))
    radius = float(rig["wheel_radius_m"])
    left_joint, right_joint = rig["wheel_joints"]
    n = len(rig["nozzle_x_m"])
    events: list[tuple[int, int, str, str, dict]] = []   # (log time, order, topic, type, msg)
    wheel: list[tuple[int, int, float]] = []              # (log time, stamp, mean angle)
    pressure: list[tuple[int, float]] = []
    plants_obj = stains_obj = None
    n_frames_copied = 0
    with open_log(src) as log:
        for topic, t, payload in log.raw_messages(sorted(NATIVE.values())):
            msg = log.decode(topic, payload, t)
            if topic == NATIVE["frames"]:
                d = plain(msg)
                events.append((t, len(events), FOREIGN_TOPICS["frames"], FOREIGN_TYPES["frames"], d))
                if second_image_topic and n_frames_copied < 2:
                    events.append((t, len(events), second_image_topic, FOREIGN_TYPES["frames"], d))
                    n_frames_copied += 1
            elif topic == NATIVE["camera_info"]:
                events.append((t, len(events), FOREIGN_TOPICS["camera_info"], FOREIGN_TYPES["camera_info"], plain(msg)))
            elif topic == NATIVE["wheels"]:
                names = list(msg.name)
                pos = list(msg.position)
                wheel.append((t, stamp_ns(msg), (pos[names.index(left_joint)] + pos[names.index(right_joint)]) / 2))
            elif topic == NATIVE["pressure"]:
                bar = float(np.float32(msg.fluid_pressure / PA_PER_BAR))
                s = stamp_ns(msg)
                pressure.append((s, bar * PA_PER_BAR))
                events.append((s, len(events), FOREIGN_TOPICS["pressure"], FOREIGN_TYPES["pressure"], {"data": bar}))
            elif topic == NATIVE["valves"]:
                states = bytes(int(bool(o)) for o in msg.open)
                assert len(states) == n, (len(states), n)
                events.append((stamp_ns(msg), len(events), FOREIGN_TOPICS["valves"], FOREIGN_TYPES["valves"],
                               {"layout": {"dim": [{"label": "nozzle", "size": n, "stride": n}], "data_offset": 0},
                                "data": states}))
            elif topic == NATIVE["gt_plants"] and plants_obj is None:
                plants_obj = json.loads(msg.data)
            elif topic == NATIVE["gt_stains"]:
                stains_obj = json.loads(msg.data)      # the last message holds the stains
    assert plants_obj is not None and stains_obj is not None, f"{src} has no ground-truth plants / stains"
    x_m = np.array([a for _, _, a in wheel]) * radius
    stamps = np.array([s for _, s, _ in wheel], np.int64)
    speed = np.diff(x_m) / (np.diff(stamps) / 1e9)
    speed = np.concatenate([speed[:1], speed])
    for (t, s, _), x, v in zip(wheel, x_m, speed):
        events.append((t, len(events), FOREIGN_TOPICS["wheels"], FOREIGN_TYPES["wheels"], {
            "header": header(s, "odom"), "child_frame_id": "base_link",
            "pose": {"pose": {"position": {"x": float(x), "y": 0.0, "z": 0.0},
                              "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}, "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": {"x": float(v), "y": 0.0, "z": 0.0},
                                "angular": {"x": 0.0, "y": 0.0, "z": 0.0}}, "covariance": [0.0] * 36}}))
    events.sort(key=lambda e: (e[0], e[1]))
    path = out_dir / f"{name}.mcap"
    with McapLogWriter(path) as w:
        for t, _, topic, msgtype, msg in events:
            w.write(topic, msgtype, msg, t)

    plants = pd.DataFrame({"plant_id": np.array([p["id"] for p in plants_obj["plants"]], np.int64),
                           "row": np.array([p["row"] for p in plants_obj["plants"]], np.int64),
                           **{k: np.array([p[k] for p in plants_obj["plants"]], np.float64)
                              for k in ("x_min_m", "x_max_m", "y_min_m", "y_max_m")}})
    plants = plants.sort_values("plant_id", kind="stable").reset_index(drop=True)
    stains = pd.DataFrame({"nozzle": np.array([s["nozzle"] for s in stains_obj["stains"]], np.int64),
                           "y_start_m": np.array([s["y_start_m"] for s in stains_obj["stains"]], np.float64),
                           "y_end_m": np.array([s["y_end_m"] for s in stains_obj["stains"]], np.float64)})
    stains = stains.sort_values(["nozzle", "y_start_m"], kind="stable").reset_index(drop=True)
    ox, oy = survey_origin_m
    cols = ["plant_id", "x_min_m", "x_max_m", "y_min_m", "y_max_m"] + (["row"] if with_rows else [])
    plants_csv = write_csv(out_dir / f"{name}_plants.csv", cols, [
        [int(p.plant_id), p.x_min_m + ox, p.x_max_m + ox, p.y_min_m + oy, p.y_max_m + oy]
        + ([int(p.row)] if with_rows else []) for p in plants.itertuples()])
    stains_csv = write_csv(out_dir / f"{name}_stains.csv", ["nozzle", "y_start_m", "y_end_m"],
                           [[int(s.nozzle), s.y_start_m + oy, s.y_end_m + oy] for s in stains.itertuples()])
    odometry = pd.DataFrame({"t_ns": stamps, "s_m": x_m - x_m[0]})
    topics = dict(FOREIGN_TOPICS)
    return ForeignLog(path, plants_csv, stains_csv, topics, plants, stains, odometry,
                      pd.DataFrame({"t_ns": np.array([s for s, _ in pressure], np.int64),
                                    "pressure_pa": np.array([p for _, p in pressure], np.float64)}), n)
