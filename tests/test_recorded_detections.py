"""The robot's own detections (issue 20 point 4): ``[detect].detector = "recorded"`` replays a log's
``vision_msgs/msg/Detection2DArray`` boxes (role ``detections``) instead of re-running a detector.

The test log is sample_logs/zhou2021_E1.mcap copied message for message (mcap's own reader and
writer: schemas, channels, payloads byte for byte, its metadata) plus a detections topic written
here: vision_msgs 4.x definitions typed in below, registered in a rosbags type store and
serialized by rosbags' CDR serializer. For each frame, its ground-truth boxes (/ground_truth/boxes,
read here with rosbags' deserializer) become Detection2D: centre = box middle, size = box extent,
one hypothesis with score 0.9, array stamp = the frame's stamp, logged 40 ms after the frame (the
detector's latency). Edges written on purpose: the first frame's message is stamped 5 ms late (more
than the 1 ms tolerance: unmatched, that frame has no detections), the last frame has no message, a
middle frame's is 0.4 ms late (matched), another frame gets a second message with a bogus box (a
duplicate: ignored), and one message lies between two frames (unmatched).

Tolerances: box corners 1e-9 px: (a + b) / 2 - (b - a) / 2 in float64 differs from a by a few ulp
(< 1e-12 px at < 400 px); everything else is exact (counts, stamps, precision and recall of boxes
equal to the truth).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from numeric import same_bytes
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from fieldeval.detection.recorded import recorded_detect
from fieldeval.errors import FieldevalError
from fieldeval.logs.images import iter_frames
from fieldeval.logs.reader import open_log
from fieldeval.run import run_log

ROOT = Path(__file__).resolve().parent.parent
E1 = ROOT / "sample_logs" / "zhou2021_E1.mcap"
ZHOU = ROOT / "pipelines" / "zhou2021.toml"
FRAMES, BOXES, PLANTS = "/camera/image/compressed", "/ground_truth/boxes", "/ground_truth/plants"
DETECTIONS = "/camera/detections"
ARRAY = "vision_msgs/msg/Detection2DArray"
LATENCY_NS = 40_000_000
CORNER_PX = 1e-9

#: vision_msgs 4.x (ROS 2 Humble) and 3.x (Foxy) definitions, as the packages spell them.
V4 = {
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": "vision_msgs/ObjectHypothesis hypothesis\n"
                                                "geometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/Detection2D": "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
                                   "vision_msgs/BoundingBox2D bbox\nstring id\n",
    ARRAY: "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n",
}
V3 = {
    "vision_msgs/msg/BoundingBox2D": "geometry_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": "string id\nfloat64 score\ngeometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/Detection2D": "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
                                   "vision_msgs/BoundingBox2D bbox\nstring id\n",
    ARRAY: "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n",
}


def vision_store(defs: dict[str, str]):
    store = get_typestore(Stores.ROS2_HUMBLE)          # a fresh store: fieldeval's own is not touched
    types = {}
    for name, text in defs.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def _time(store, t_ns: int):
    return store.types["builtin_interfaces/msg/Time"](sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def _header(store, t_ns: int):
    return store.types["std_msgs/msg/Header"](stamp=_time(store, t_ns), frame_id="camera")


def _pose(store):
    g = store.types
    pose = g["geometry_msgs/msg/Pose"](position=g["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                                       orientation=g["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
    return g["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))


def detection_v4(store, stamp_ns: int, cx: float, cy: float, sx: float, sy: float, scores: list[float], ident: str):
    v = store.types
    hyps = [v["vision_msgs/msg/ObjectHypothesisWithPose"](
        hypothesis=v["vision_msgs/msg/ObjectHypothesis"](class_id="plant", score=s), pose=_pose(store)) for s in scores]
    centre = v["vision_msgs/msg/Pose2D"](position=v["vision_msgs/msg/Point2D"](x=cx, y=cy), theta=0.0)
    return v["vision_msgs/msg/Detection2D"](header=_header(store, stamp_ns), results=hyps,
                                            bbox=v["vision_msgs/msg/BoundingBox2D"](center=centre, size_x=sx, size_y=sy),
                                            id=ident)


def array_msg(store, stamp_ns: int, detections: list):
    return store.types[ARRAY](header=_header(store, stamp_ns), detections=detections)


def gt_boxes_by_frame(path: Path) -> tuple[list[tuple[int, int]], dict[int, list[dict]], int]:
    """([(frame stamp, frame log time)] in log order, frame stamp -> its ground-truth boxes,
    number of surveyed plants), read with mcap's reader and rosbags' deserializer."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    frames, boxes, n_plants = [], {}, 0
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=[FRAMES, BOXES, PLANTS]):
            if channel.topic == FRAMES:
                img = store.deserialize_cdr(message.data, "sensor_msgs/msg/CompressedImage")
                frames.append((img.header.stamp.sec * 1_000_000_000 + img.header.stamp.nanosec, message.log_time))
            else:
                obj = json.loads(store.deserialize_cdr(message.data, "std_msgs/msg/String").data)
                if channel.topic == BOXES:
                    boxes[obj["frame_stamp_ns"]] = obj["boxes"]
                else:
                    n_plants = len(obj["plants"])
    return frames, boxes, n_plants


def copy_with_detections(src: Path, dst: Path, extra: list[tuple[int, bytes]], msgdef: str) -> None:
    """``src`` copied record for record into ``dst``, plus ``extra`` (log time, CDR payload) on
    the detections topic, whose schema is ``msgdef`` (ros2msg)."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="test_recorded_detections")
        schemas, channels = {}, {}
        rows = []
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                          schemas[schema.id], channel.metadata)
            rows.append((message.log_time, len(rows), channels[channel.id], message.data))
        det_channel = w.register_channel(DETECTIONS, "cdr", w.register_schema(ARRAY, "ros2msg", msgdef.encode()))
        rows += [(t, len(rows) + i, det_channel, data) for i, (t, data) in enumerate(extra)]
        for t, seq, ch, data in sorted(rows, key=lambda r: (r[0], r[1])):
            w.add_message(ch, log_time=t, data=bytes(data), publish_time=t, sequence=seq % 2**32)
        for record in reader.iter_metadata():
            w.add_metadata(record.name, record.metadata)
        w.finish()


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """The test log, what it holds, and the two runs: recorded and re-run (exg-otsu)."""
    d = tmp_path_factory.mktemp("recorded")
    frames, boxes, n_plants = gt_boxes_by_frame(E1)
    store = vision_store(V4)
    extra, kept = [], {}          # kept: frame stamp -> the boxes the run must take for it
    dup_frame, late_frame = frames[len(frames) // 3][0], frames[len(frames) // 2][0]
    for i, (stamp, log_time) in enumerate(frames):
        if i == len(frames) - 1:
            continue                                     # the last frame: no message
        gt = boxes.get(stamp, [])
        dets = [detection_v4(store, stamp, (b["x_min_px"] + b["x_max_px"]) / 2, (b["y_min_px"] + b["y_max_px"]) / 2,
                             b["x_max_px"] - b["x_min_px"], b["y_max_px"] - b["y_min_px"], [0.9], str(b["plant_id"]))
                for b in gt]
        shift = 5_000_000 if i == 0 else 400_000 if stamp == late_frame else 0
        extra.append((log_time + LATENCY_NS, store.serialize_cdr(array_msg(store, stamp + shift, dets), ARRAY)))
        if i > 0:
            kept[stamp] = gt
        if stamp == dup_frame:                           # a second message for this frame: ignored
            bogus = detection_v4(store, stamp, 50.0, 50.0, 10.0, 10.0, [0.5], "bogus")
            extra.append((log_time + 2 * LATENCY_NS, store.serialize_cdr(array_msg(store, stamp, [bogus]), ARRAY)))
    between = (frames[10][0] + frames[11][0]) // 2       # between two frames: unmatched
    bogus = detection_v4(store, between, 60.0, 60.0, 10.0, 10.0, [0.5], "between")
    extra.append((frames[10][1] + LATENCY_NS, store.serialize_cdr(array_msg(store, between, [bogus]), ARRAY)))
    log = d / "recorded.mcap"
    copy_with_detections(E1, log, extra, store.generate_msgdef(ARRAY, ros_version=2)[0])
    with pytest.warns(UserWarning, match=r"/camera/image/compressed: 2 frames skipped \(2 no_detections\)"):
        recorded = run_log(log, d / "run_recorded", pipeline=str(ZHOU), overrides={"detect.detector": "recorded"})
    rerun = run_log(log, d / "run_rerun", pipeline=str(ZHOU))
    return {"dir": d, "log": log, "frames": frames, "kept": kept, "n_plants": n_plants, "n_messages": len(extra),
            "recorded": recorded, "rerun": rerun}


def test_recorded_boxes_are_the_written_ones(written):
    frames, kept = written["frames"], written["kept"]
    out = written["recorded"]
    table = out.table("detect.frames")
    assert len(table) == len(frames) and table["stamp_ns"].tolist() == [s for s, _ in frames]
    status = dict(zip(table["stamp_ns"], table["status"]))
    assert status[frames[0][0]] == status[frames[-1][0]] == "no_detections"       # first: 5 ms late; last: none
    assert all(status[s] == "ok" for s in kept)
    with open(E1, "rb") as f:      # the full size, from a decode here (the stage reads only the header)
        _, _, first = next(make_reader(f).iter_messages(topics=[FRAMES]))
    img = cv2.imdecode(np.frombuffer(get_typestore(Stores.ROS2_HUMBLE).deserialize_cdr(
        first.data, "sensor_msgs/msg/CompressedImage").data, np.uint8), cv2.IMREAD_COLOR)
    assert set(table["width_px"]) == {img.shape[1]} and set(table["height_px"]) == {img.shape[0]}
    det = out.table("detect.detections")
    want = pd.DataFrame([(s, b["x_min_px"], b["y_min_px"], b["x_max_px"], b["y_max_px"])
                         for s in sorted(kept) for b in kept[s]],
                        columns=["stamp_ns", "x_min_px", "y_min_px", "x_max_px", "y_max_px"])
    assert det["stamp_ns"].tolist() == want["stamp_ns"].tolist()
    corners = ["x_min_px", "y_min_px", "x_max_px", "y_max_px"]
    np.testing.assert_allclose(det[corners].to_numpy(), want[corners].to_numpy(), rtol=0, atol=CORNER_PX)
    assert set(det["score"]) == {0.9}
    n_per_frame = dict(zip(table["stamp_ns"], table["n_detections"]))
    assert all(n_per_frame[s] == len(b) for s, b in kept.items())


def test_counts_in_data_quality(written):
    frames, kept = written["frames"], written["kept"]
    dq = written["recorded"].metrics["data_quality"]
    rec = dq["recorded_detections"]
    assert rec["topic"] == DETECTIONS and rec["layout"].startswith("vision_msgs 4.x")
    assert rec["messages"] == written["n_messages"] == len(frames) - 1 + 2
    assert (rec["matched"], rec["unmatched"], rec["duplicate"], rec["on_skipped_frames"]) == (len(frames) - 2, 2, 1, 0)
    assert rec["frames_without_message"] == 2 and rec["stamp_tolerance_ns"] == 1_000_000
    assert rec["boxes"] == sum(len(b) for b in kept.values()) and rec["boxes_outside_image"] == rec["invalid_boxes"] == 0
    assert dq["frames"]["skipped"] == {"no_detections": 2} and dq["frames"]["n_decoded"] == len(frames) - 2
    assert "recorded_detections" not in written["rerun"].metrics["data_quality"]


def test_recorded_run_measures_the_machines_detector(written):
    kept, m = written["kept"], written["recorded"].metrics
    n_whole = sum(not b["truncated"] for boxes in kept.values() for b in boxes)
    n_truncated = sum(b["truncated"] for boxes in kept.values() for b in boxes)
    det = m["detection"]
    assert (det["precision"], det["recall"], det["tp"], det["fp"], det["fn"]) == (1.0, 1.0, n_whole, 0, 0)
    assert det["n_ignored_gt"] == n_truncated
    reg = m["registration"]
    assert reg["n_true_plants"] == written["n_plants"] and reg["n_true_matched"] == written["n_plants"]
    assert reg["n_true_missed"] == reg["n_extra"] == 0
    # the truth's own boxes land on the surveyed plants: across the track to the truth JSON's 0.001 px
    # (a few um on the ground), along it to one encoder tick of travel (2 pi x 0.30 m / 2048 = 0.92 mm)
    err = reg["localization_error_mm"]
    assert max(err["x_min"]["max_abs"], err["x_max"]["max_abs"]) < 0.01
    assert max(err["y_near"]["max_abs"], err["y_far"]["max_abs"]) < 2 * math.pi * 300.0 / 2048


def test_compare_recorded_with_a_rerun(written):
    a, b = written["rerun"], written["recorded"]
    proc = subprocess.run([sys.executable, "-m", "fieldeval.cli", "compare", str(a.out_dir), str(b.out_dir),
                           "--metrics", "detection.*", "--fail-if", "B:detection.recall<1"],
                          capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    rows = {x.split()[0]: x.split()[1:] for x in proc.stdout.splitlines() if x.startswith("detection.")}
    pa, pb = a.metrics["detection"]["precision"], b.metrics["detection"]["precision"]
    assert pb == 1.0 and pa <= 1.0
    value, other, diff = (float(v) for v in rows["detection.precision"][:3])    # printed to 6 significant digits
    assert (value, other) == (pytest.approx(pa, rel=1e-5), 1.0) and diff == pytest.approx(1.0 - pa, rel=1e-5, abs=1e-9)
    assert a.table("detect.frames")["status"].eq("ok").all()      # the re-run decodes and detects every frame
    assert a.metrics["detection"]["tp"] + a.metrics["detection"]["fp"] + a.metrics["detection"]["n_ignored_det"] == \
        len(a.table("detect.detections")) != len(b.table("detect.detections"))     # its own boxes, not the recorded ones


def test_missing_topic_is_one_line_before_any_stage(tmp_path):
    ran = []
    with pytest.raises(FieldevalError) as e:
        run_log(E1, tmp_path / "out", pipeline=str(ZHOU), overrides={"detect.detector": "recorded"},
                progress=lambda *a: ran.append(a))
    line = str(e.value)
    assert "\n" not in line and ran == [] and not (tmp_path / "out" / "metrics.json").exists()
    assert f"no topic '{DETECTIONS}' for role 'detections' (pipeline [topics].detections)" in line
    assert str(E1) in line and "[detect].detector = 'recorded'" in line
    with pytest.raises(FieldevalError) as e:
        run_log(E1, tmp_path / "out", pipeline=str(ZHOU), overrides={"detect.detector": "recorded",
                                                                    "topics.detections": BOXES})
    assert "\n" not in str(e.value) and f"topic '{BOXES}' for role 'detections'" in str(e.value)
    assert "carries std_msgs/msg/String; role 'detections' reads vision_msgs/msg/Detection2DArray" in str(e.value)


def _v3_detection(store, stamp_ns: int, cx, cy, sx, sy, theta, scores):
    v = store.types
    hyps = [v["vision_msgs/msg/ObjectHypothesisWithPose"](id="plant", score=s, pose=_pose(store)) for s in scores]
    centre = v["geometry_msgs/msg/Pose2D"](x=cx, y=cy, theta=theta)
    return v["vision_msgs/msg/Detection2D"](header=_header(store, stamp_ns), results=hyps,
                                            bbox=v["vision_msgs/msg/BoundingBox2D"](center=centre, size_x=sx, size_y=sy),
                                            id="")


def test_vision_msgs_3_layout_in_a_ros2_bag(tmp_path):
    """The Foxy layout (Pose2D {x, y, theta}, hypothesis {id, score}) from a ROS 2 bag whose only
    definition of it is the bag's own: a rotated box, the best of two scores, no result (1.0), a
    NaN size and a centre outside the image (both dropped and counted), an array stamped only in
    its detections."""
    from rosbags.rosbag2 import Writer as BagWriter

    store = vision_store(V3)
    frames = []
    with open(E1, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=[FRAMES]):
            frames.append(message)
            if len(frames) == 3:
                break
    stamps = [get_typestore(Stores.ROS2_HUMBLE).deserialize_cdr(m.data, "sensor_msgs/msg/CompressedImage").header.stamp
              for m in frames]
    stamps = [s.sec * 1_000_000_000 + s.nanosec for s in stamps]
    msgs = [array_msg(store, stamps[0], [_v3_detection(store, stamps[0], 100.0, 80.0, 40.0, 10.0, math.pi / 2, [0.3, 0.8]),
                                         _v3_detection(store, stamps[0], 20.0, 30.0, 6.0, 4.0, 0.0, []),
                                         _v3_detection(store, stamps[0], 20.0, 30.0, float("nan"), 4.0, 0.0, [0.5]),
                                         _v3_detection(store, stamps[0], 900.0, 30.0, 6.0, 4.0, 0.0, [0.5])]),
            array_msg(store, 0, [_v3_detection(store, stamps[2], 50.0, 60.0, 8.0, 2.0, 0.0, [0.7])])]
    bag = tmp_path / "v3_bag"
    with BagWriter(bag, version=8) as w:
        img = w.add_connection(FRAMES, "sensor_msgs/msg/CompressedImage", typestore=get_typestore(Stores.ROS2_HUMBLE))
        det = w.add_connection(DETECTIONS, ARRAY, typestore=store)
        for m in frames:
            w.write(img, m.log_time, bytes(m.data))
        for i, msg in enumerate(msgs):
            w.write(det, frames[2 * i].log_time + LATENCY_NS, store.serialize_cdr(msg, ARRAY))
    with open_log(bag) as log:
        out = recorded_detect(log, {"detections": DETECTIONS}, iter_frames(log, FRAMES, check_stamps=True))
    rec = out["recorded"]
    assert rec["layout"].startswith("vision_msgs 3.x") and (rec["invalid_boxes"], rec["boxes_outside_image"]) == (1, 1)
    assert (rec["matched"], rec["unmatched"], rec["frames_without_message"]) == (2, 0, 1)
    assert out["frames"]["status"].tolist() == ["ok", "no_detections", "ok"]
    d = out["detections"]
    assert d["frame_index"].tolist() == [0, 0, 2] and d["stamp_ns"].tolist() == [stamps[0], stamps[0], stamps[2]]
    want = [[95.0, 60.0, 105.0, 100.0, 0.8],      # 40 x 10 turned by 90 deg: a 10 x 40 hull
            [17.0, 28.0, 23.0, 32.0, 1.0],        # no hypothesis: score 1.0
            [46.0, 59.0, 54.0, 61.0, 0.7]]        # the array's stamp is 0: its detection's stamp
    np.testing.assert_allclose(d[["x_min_px", "y_min_px", "x_max_px", "y_max_px", "score"]].to_numpy(), want,
                               rtol=0, atol=1e-12)   # cos(pi/2) = 6e-17: the hull moves by 1e-15 px


def test_stamp_matching_edges():
    """Nearest frame within the tolerance: exactly 1 ms off still matches, 1 ns more does not;
    before the first and after the last frame; a tie goes to the earlier frame; frames out of
    order (a stamp that jumps back) are matched by stamp, not by position."""
    from fieldeval.detection.recorded import STAMP_TOLERANCE_NS as TOL
    from fieldeval.detection.recorded import match_to_frames

    frames = np.array([1_000, 84_000_000, 50_000_000, 166_000_000], np.int64) + 10**18   # the third jumps back
    msgs = np.array([1_000 - TOL, 1_000 - TOL - 1, 166_000_000 + TOL, 166_000_000 + TOL + 1, 50_000_000,
                     67_000_000, 84_000_000 - 5], np.int64) + 10**18
    assert match_to_frames(frames, msgs).tolist() == [0, -1, 3, -1, 2, -1, 1]
    assert match_to_frames(np.array([0, 2 * TOL], np.int64), np.array([TOL], np.int64)).tolist() == [0]   # a tie
    assert match_to_frames(np.zeros(0, np.int64), msgs[:2]).tolist() == [-1, -1]


def test_inspect_lists_and_the_draft_binds_the_detections(written, tmp_path):
    """The only Detection2DArray topic: listed by inspect, bound by --draft-pipeline with its comment."""
    from fieldeval.cli import main
    from fieldeval.config import load_pipeline
    from fieldeval.inspection import inspect_log

    assert inspect_log(written["log"])["roles"]["detections"] == {
        "topic": "/camera/detections", "status": "found", "type": ARRAY}
    assert "detections" not in inspect_log(E1)["roles"]                  # an optional role: listed where present
    assert main(["inspect", str(written["log"]), "--draft-pipeline", str(tmp_path / "d.toml"), "--like", "zhou2021"]) == 0
    text = (tmp_path / "d.toml").read_text()
    assert f"# detections: the only {ARRAY} topic: the robot's own boxes" in text
    assert load_pipeline(tmp_path / "d.toml").topics.detections == "/camera/detections"


def test_recorded_with_two_jobs_and_the_helper_process_gives_the_same_outputs(written, tmp_path, monkeypatch):
    """``detector = "recorded"`` with -j 2: no frame workers, but the boom loops go to the
    helper process (forced here for this short log), which starts the forkserver itself:
    the outputs are those of one process, byte for byte."""
    from fieldeval.hydraulics import simulate

    monkeypatch.setattr(simulate, "HELPER_MIN_STEPS", 1)
    with pytest.warns(UserWarning, match=r"2 frames skipped \(2 no_detections\)"):
        run_log(written["log"], tmp_path / "two", pipeline=str(ZHOU), overrides={"detect.detector": "recorded"},
                frame_workers=2)
    assert same_bytes(written["dir"] / "run_recorded", tmp_path / "two")
