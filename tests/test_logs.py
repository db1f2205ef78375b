"""Log readers and role tables: every format reads back the written values exactly;
damaged and wrong inputs give one clean FieldevalError or a salvage warning."""

from __future__ import annotations

import json
import struct
import threading
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from logfactory import (
    T0_NS,
    Event,
    convert_log,
    make_tiny_log,
    to_rosbags,
    write_mcap,
    write_rosbag1,
    write_rosbag2,
    write_tiny_log,
)

from fieldeval.errors import FieldevalError
from fieldeval.logs import LogDamageWarning, cdr, ground_truth, images, open_log, roles, signals
from fieldeval.logs.msgdefs import msgdef_text, typestore

TABLE_ROLES = ["wheels", "pressure", "pump", "valves", "gt_pose", "gt_plants", "gt_boxes", "gt_stains"]


def read_table(log, role):
    return getattr(ground_truth if role.startswith("gt_") and role != "gt_pose" else signals, f"read_{role}")(log)


def read_all(log):
    out = {role: read_table(log, role) for role in TABLE_ROLES}
    out["frames"] = [(f.index, f.stamp_ns, f.log_time_ns, f.encoding, f.data) for f in images.iter_frames(log)]
    out["camera_info"] = signals.read_camera_info(log)
    return out


# --------------------------------------------------------------------------------------
# the same tiny log in every format


@pytest.fixture(scope="module")
def tiny():
    return make_tiny_log(20)


@pytest.fixture(scope="module")
def logs(tiny, tmp_path_factory):
    d = tmp_path_factory.mktemp("formats")
    src = write_mcap(d / "tiny.mcap", tiny)
    paths = {
        "mcap": (src, "mcap"),
        "rosbags-sqlite3": (write_rosbag2(d / "w_sqlite", tiny, "sqlite3"), "ros2-bag"),
        "rosbags-mcap": (write_rosbag2(d / "w_mcap", tiny, "mcap"), "ros2-bag"),
        "rosbags-ros1": (write_rosbag1(d / "w.bag", tiny), "ros1-bag"),
        "convert-sqlite3": (convert_log(src, d / "c_sqlite", "sqlite3"), "ros2-bag"),
        "convert-mcap": (convert_log(src, d / "c_mcap", "mcap"), "ros2-bag"),
        "convert-ros1": (convert_log(src, d / "c.bag"), "ros1-bag"),
    }
    tiny.path = src
    return paths


FORMAT_IDS = ["mcap", "rosbags-sqlite3", "rosbags-mcap", "rosbags-ros1", "convert-sqlite3",
              "convert-mcap", "convert-ros1"]


@pytest.mark.parametrize("which", FORMAT_IDS)
def test_every_format_reads_the_written_values_exactly(which, logs, tiny):
    path, fmt = logs[which]
    with open_log(path) as log:
        assert log.format == fmt
        assert {t: i.message_count for t, i in log.topics().items()} == tiny.counts
        assert log.topics()["/valves/command"].msgtype == "fieldeval_msgs/msg/ValveCommand"
        assert (log.start_ns, log.end_ns) == (tiny.start_ns, tiny.end_ns)
        got = read_all(log)
    for role in TABLE_ROLES:
        pd.testing.assert_frame_equal(got[role], tiny.tables[role], check_exact=True)
    assert got["frames"] == [(i, s, t, "jpeg", d) for i, (s, t, _, d) in enumerate(tiny.frames)]
    assert got["camera_info"] == tiny.camera_info


def assert_log_times_are_those_read(log) -> None:
    """``log.log_times`` (MCAP: recorded per chunk when the log opened) against the log
    times of the messages that reading yields, topic by topic."""
    read: dict[str, list[int]] = {t: [] for t in log.topics()}
    for topic, t, _ in log.raw_messages():
        read[topic].append(t)
    got = log.log_times(list(read))
    assert {t: v.tolist() for t, v in got.items()} == {t: sorted(v) for t, v in read.items()}
    assert all(v.dtype == np.int64 for v in got.values())
    assert log.log_times([]) == {}


@pytest.mark.parametrize("which", FORMAT_IDS)
def test_log_times_without_reading_the_messages(which, logs):
    with open_log(logs[which][0]) as log:
        assert_log_times_are_those_read(log)
        assert len(log.log_times(["/camera/image/compressed"])["/camera/image/compressed"]) == 20


def test_all_formats_agree_with_each_other(logs):
    """Identical reads, format against format (not only against the truth)."""
    ref = None
    for which in FORMAT_IDS:
        with open_log(logs[which][0]) as log:
            got = read_all(log)
            msgs = [(topic, t) for topic, t, _ in log.messages()]
        if ref is None:
            ref = (got, msgs)
            continue
        for role in TABLE_ROLES:
            pd.testing.assert_frame_equal(got[role], ref[0][role], check_exact=True)
        assert got["frames"] == ref[0]["frames"] and got["camera_info"] == ref[0]["camera_info"]
        assert sorted(msgs) == sorted(ref[1])
        assert [t for _, t in msgs] == sorted(t for _, t in msgs)


@pytest.mark.parametrize("fmt", ["mcap", "ros2-sqlite3", "ros2-mcap", "ros1"])
def test_two_threads_read_one_open_log_at_once(fmt, tmp_path):
    """Stages side by side (``-j N``) read one open log from two threads at once. Each
    thread's passes get what one thread alone reads, payload for payload: a file position
    shared by the threads mixed chunks up (seen before the fix on every format, as
    "chunk index points at something that is not this chunk" and rosbags' "Truncated record")."""
    tiny = make_tiny_log(200)
    path = {"mcap": lambda: write_mcap(tmp_path / "t.mcap", tiny), "ros1": lambda: write_rosbag1(tmp_path / "t.bag", tiny),
            "ros2-sqlite3": lambda: write_rosbag2(tmp_path / "s", tiny, "sqlite3"),
            "ros2-mcap": lambda: write_rosbag2(tmp_path / "m", tiny, "mcap")}[fmt]()
    with open_log(path) as log:
        def everything():
            return [(topic, t, bytes(p)) for topic, t, p in log.raw_messages()]
        alone = everything()
        got: list = []

        def passes() -> None:
            for _ in range(10):
                try:
                    got.append(everything() == alone)
                except FieldevalError as exc:
                    got.append(str(exc))
        threads = [threading.Thread(target=passes) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
    assert len(alone) == sum(tiny.counts.values())
    assert got == [True] * 20


def test_known_values_by_hand(logs):
    """A few values written in logfactory, checked literally."""
    with open_log(logs["convert-ros1"][0]) as log:
        p = signals.read_pressure(log)
        w = signals.read_wheels(log)
        v = signals.read_valves(log)
        pump = signals.read_pump(log)
    assert p["pressure_pa"].iloc[3] == 300000.0 + 3 * 125.0 - 0.75
    assert p["t_ns"].iloc[3] == T0_NS + 3_000_000 + 30_000_000 - 500_000
    assert w["right_rad"].iloc[10] == (3 * 10 + 1) * 2 * np.pi / 2048      # odd message: joints reversed
    assert w["left_rad"].iloc[11] == 33 * 2 * np.pi / 2048
    assert list(v.columns) == ["t_ns", "log_time_ns", "open_0", "open_1", "open_2", "open_3"]
    assert v.iloc[5][["open_0", "open_1", "open_2", "open_3"]].tolist() == [True, False, True, False]
    assert pump["pwm"].iloc[7] == 103.5 and pump["t_ns"].iloc[7] == T0_NS + 4_000_000 + 350_000_000
    assert p.dtypes.to_dict() == {"t_ns": np.int64, "pressure_pa": np.float64}
    assert v["open_0"].dtype == bool


def test_metadata_and_roles(logs, tiny):
    with open_log(logs["mcap"][0]) as log:
        assert log.metadata() == tiny.metadata
        assert roles.resolve_roles(log) == dict(roles.DEFAULT_TOPICS)
        assert roles.resolve_roles(log, {"frames": "/other"})["frames"] is None
        assert roles.require(log, {"pressure": "/boom/pressure"}, "pressure") == "/boom/pressure"
    with open_log(logs["convert-sqlite3"][0]) as log:
        assert log.metadata() == {}


def test_time_window_is_inclusive_and_ordered(logs, tiny):
    a, b = T0_NS + 503_000_000, T0_NS + 1_003_000_000        # pressure log times on the grid
    want = sorted((e.topic, e.log_time_ns) for e in tiny.events if a <= e.log_time_ns <= b)
    for which in ("mcap", "rosbags-ros1", "convert-sqlite3"):
        with open_log(logs[which][0]) as log:
            got = [(topic, t) for topic, t, _ in log.messages(start_ns=a, end_ns=b)]
            press = [t for _, t, _ in log.messages(["/boom/pressure"], a, b)]
        assert sorted(got) == want and [t for _, t in got] == sorted(t for _, t in got)
        assert press[0] == a and press[-1] == b and len(press) == 51


def test_unknown_topic_in_messages_names_the_topics(logs):
    with open_log(logs["mcap"][0]) as log, pytest.raises(FieldevalError, match="no topic '/nope'.*/boom/pressure"):
        list(log.messages(["/nope"]))


# --------------------------------------------------------------------------------------
# raw images and the fast parsers


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8"])
def test_raw_image_frames_come_back_as_bgr(encoding, tmp_path):
    tiny = make_tiny_log(6, image=encoding, roles=["frames"])
    for path in (write_mcap(tmp_path / "raw.mcap", tiny), write_rosbag1(tmp_path / "raw.bag", tiny)):
        with open_log(path) as log:
            frames = list(images.iter_frames(log))
        assert len(frames) == 6
        for f, (stamp, t, _, truth) in zip(frames, tiny.frames):
            assert (f.stamp_ns, f.log_time_ns, f.encoding) == (stamp, t, encoding)
            assert f.data.dtype == np.uint8 and f.data.shape == (48, 64, 3)
            np.testing.assert_array_equal(f.data, truth)


def test_padded_rows_and_png(tmp_path):
    img = np.arange(5 * 4 * 3, dtype=np.uint8).reshape(5, 4, 3)
    step = 4 * 3 + 4                                               # 4 bytes of padding per row
    data = np.zeros((5, step), np.uint8)
    data[:, :12] = img[:, :, ::-1].reshape(5, 12)                  # written as rgb8
    tiny = make_tiny_log(2, image="png", roles=["frames"])
    tiny.events.append(Event("/cam/raw", "sensor_msgs/msg/Image", {
        "header": {"stamp": {"sec": 1, "nanosec": 5}, "frame_id": ""}, "height": 5, "width": 4,
        "encoding": "rgb8", "is_bigendian": 0, "step": step, "data": data.tobytes()}, T0_NS + 10**9))
    tiny.events.append(Event("/cam/depth", "sensor_msgs/msg/Image", {
        "header": {"stamp": {"sec": 1, "nanosec": 5}, "frame_id": ""}, "height": 1, "width": 2,
        "encoding": "16UC1", "is_bigendian": 0, "step": 4, "data": bytes(4)}, T0_NS + 10**9 + 7))
    write_mcap(tmp_path / "p.mcap", tiny)
    with open_log(tmp_path / "p.mcap") as log:
        png = list(images.iter_frames(log))
        raw = list(images.iter_frames(log, "/cam/raw"))
        with pytest.raises(FieldevalError, match=rf"/cam/depth at log time {T0_NS + 10**9 + 7} .*"
                                                 r"unsupported Image encoding '16UC1'"):
            list(images.iter_frames(log, "/cam/depth"))
    assert [f.encoding for f in png] == ["png", "png"] and png[1].data == tiny.frames[1][3]
    assert raw[0].stamp_ns == 1_000_000_005 and not raw[0].data.flags.writeable
    np.testing.assert_array_equal(raw[0].data, img)


def test_fast_parsers_match_rosbags_decoding_both_endians():
    """Second implementation: rosbags' serializer/deserializer, little and big endian CDR
    and ROS 1."""
    ts2, ts1 = typestore(2), typestore(1)
    comp = {"header": {"stamp": {"sec": 1_700_000_123, "nanosec": 999_999_999}, "frame_id": "cam7"},
            "format": "rgb8; jpeg compressed bgr8", "data": bytes(range(7))}
    image = {"header": {"stamp": {"sec": 5, "nanosec": 6}, "frame_id": "odd"}, "height": 2, "width": 3,
             "encoding": "mono8", "is_bigendian": 0, "step": 3, "data": bytes(range(6))}
    for le in (True, False):
        raw = ts2.serialize_cdr(to_rosbags(ts2, roles.COMPRESSED_IMAGE, comp), roles.COMPRESSED_IMAGE,
                                little_endian=le)
        assert cdr.parse_compressed_image(raw, "cdr") == (1_700_000_123_999_999_999, comp["format"], comp["data"])
        raw = ts2.serialize_cdr(to_rosbags(ts2, roles.IMAGE, image), roles.IMAGE, little_endian=le)
        stamp, h, w, enc, big, step, data = cdr.parse_image(raw, "cdr")
        assert (stamp, h, w, enc, big, step, bytes(data)) == (5_000_000_006, 2, 3, "mono8", 0, 3, image["data"])
    raw = ts1.serialize_ros1(to_rosbags(ts1, roles.COMPRESSED_IMAGE, comp), roles.COMPRESSED_IMAGE)
    assert cdr.parse_compressed_image(raw, "ros1") == (1_700_000_123_999_999_999, comp["format"], comp["data"])
    raw = ts1.serialize_ros1(to_rosbags(ts1, roles.IMAGE, image), roles.IMAGE)
    assert cdr.parse_image(raw, "ros1")[:6] == (5_000_000_006, 2, 3, "mono8", 0, 3)
    assert images.compressed_encoding("rgb8; jpeg compressed bgr8") == "jpeg"


# --------------------------------------------------------------------------------------
# ordering against mcap's own reader


def test_log_time_order_matches_mcap_library_on_overlapping_chunks(tmp_path):
    """Messages written out of time order (chunks overlap in time) come out in the same
    order as mcap's SeekingReader gives (log time, ties by file position)."""
    from mcap.reader import make_reader

    from fieldeval.logs.writer import McapLogWriter, header

    rng = np.random.default_rng(7)
    shuffled = [int(rng.integers(0, 300)) for _ in range(600)]           # many ties
    # sorted inside each chunk, chunks overlapping: even times first, then odd times
    interleaved = [2 * k for k in range(300)] + [2 * k + 1 for k in range(300)]
    for name, ticks in [("shuffled", shuffled), ("interleaved", interleaved)]:
        path = tmp_path / f"{name}.mcap"
        with McapLogWriter(path, chunk_size=2048) as w:
            for k, tick in enumerate(ticks):
                t = T0_NS + tick * 1_000_000
                w.write(f"/p{k % 3}", "sensor_msgs/msg/FluidPressure",
                        {"header": header(t), "fluid_pressure": float(k), "variance": 0.0}, t)
        with open(path, "rb") as f:
            ref = [(ch.topic, m.log_time, bytes(m.data))
                   for _, ch, m in make_reader(f).iter_messages(log_time_order=True)]
        with open_log(path) as log:
            got = [(topic, t, bytes(p)) for topic, t, p in log.raw_messages()]
            sub = [(topic, t, bytes(p)) for topic, t, p in log.raw_messages(["/p1", "/p2"])]
        assert len(got) == 600 and got == ref
        assert sub == [r for r in ref if r[0] in ("/p1", "/p2")]


def test_header_stamps_that_go_back_are_dropped_and_counted(tmp_path):
    """Sample time is header.stamp; a sample whose stamp goes back (or repeats) against the
    ones before it in log order is a sensor fault: dropped, and counted per reason."""
    from fieldeval.logs.writer import McapLogWriter, header

    stamps = [5, 3, 3, 9, 1]                 # ms after t0, written at increasing log times
    with McapLogWriter(tmp_path / "s.mcap") as w:
        for k, ms in enumerate(stamps):
            w.write("/boom/pressure", "sensor_msgs/msg/FluidPressure",
                    {"header": header(T0_NS + ms * 1_000_000), "fluid_pressure": float(k), "variance": 0.0},
                    T0_NS + 10**9 + k)
    checks: dict = {}
    with open_log(tmp_path / "s.mcap") as log:
        p = signals.read_pressure(log, checks=checks)
    assert p["t_ns"].tolist() == [T0_NS + ms * 1_000_000 for ms in (5, 9)]
    assert p["pressure_pa"].tolist() == [0.0, 3.0]
    assert checks == {"/boom/pressure": {"stamp_went_back": 3}}


# --------------------------------------------------------------------------------------
# damaged files


@pytest.fixture(scope="module")
def damaged_src(tmp_path_factory):
    d = tmp_path_factory.mktemp("damage")
    tiny = write_tiny_log(d / "ok.mcap", 20, chunk_size=8 * 1024)
    return tiny, d / "ok.mcap"


def _chunk_messages(path, index):
    """(chunk index record, messages in that chunk) via mcap's own reader."""
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    with open(path, "rb") as f:
        cis = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
        ci = cis[index]
        f.seek(ci.chunk_start_offset)
        chunk = next(r for r in StreamReader(f, skip_magic=True, emit_chunks=True).records if isinstance(r, Chunk))
    return ci, [r for r in breakup_chunk(chunk) if isinstance(r, Message)]


def test_flipped_byte_in_a_chunk_is_skipped_with_exact_count(damaged_src, tmp_path):
    tiny, src = damaged_src
    ci, lost = _chunk_messages(src, 3)
    data = bytearray(src.read_bytes())
    data[ci.chunk_start_offset + ci.chunk_length // 2] ^= 0xFF
    bad = tmp_path / "flip.mcap"
    bad.write_bytes(data)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with open_log(bad, salvage=True) as log:
            n = sum(1 for _ in log.raw_messages())
            assert_log_times_are_those_read(log)
            press = signals.read_pressure(log)
            damage = log.damage
            report = log.damage_report()
    msgs = [str(w.message) for w in caught if issubclass(w.category, LogDamageWarning)]
    assert n == sum(tiny.counts.values()) - len(lost)
    assert len(msgs) == 1 and len(damage) == 1            # warned once, at open, not per pass
    assert f"{len(lost)} messages lost" in msgs[0] and f"byte {ci.chunk_start_offset}" in msgs[0]
    assert report["messages_lost_total"] == len(lost) and report["messages_lost_exact"]
    assert report["time_ranges_lost_ns"] == [[ci.message_start_time, ci.message_end_time]]
    lost_press = {m.log_time for m in lost if m.channel_id == _channel_id(src, "/boom/pressure")}
    assert len(press) == len(tiny.tables["pressure"]) - len(lost_press) > 0
    with pytest.raises(FieldevalError, match="damaged log: .*(CRC mismatch|does not decompress).*--salvage"):
        open_log(bad)                                      # the default: stop, before anything is read


def _channel_id(path, topic):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return next(c.id for c in make_reader(f).get_summary().channels.values() if c.topic == topic)


@pytest.mark.parametrize("fraction", [0.3, 0.7])
def test_truncated_file_keeps_every_complete_chunk(damaged_src, tmp_path, fraction):
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    tiny, src = damaged_src
    data = src.read_bytes()
    cut = int(len(data) * fraction)
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(data[:cut])
    ref = []                                 # second implementation: mcap's stream reader
    with open(bad, "rb") as f:
        try:
            for r in StreamReader(f).records:
                if isinstance(r, Message):
                    ref.append(r.log_time)
        except Exception:
            pass
    with pytest.warns(LogDamageWarning, match="truncated"):
        log = open_log(bad, salvage=True)
    with log:
        times = [t for _, t, _ in log.raw_messages()]
        assert sum(i.message_count for i in log.topics().values()) == len(times)
        assert_log_times_are_those_read(log)
        frames = [(f.stamp_ns, f.data) for f in images.iter_frames(log)] if "/camera/image/compressed" in log.topics() else []
    assert sorted(times) == sorted(ref) and times == sorted(times) and len(times) > 0
    assert frames == [(s, d) for s, _, _, d in tiny.frames[:len(frames)]]
    with pytest.raises(FieldevalError, match="damaged log: the file ends inside"):
        open_log(bad)


def test_file_cut_in_its_summary_loses_nothing(damaged_src, tmp_path):
    """Footer and summary gone, data section complete: every message is read, no warning."""
    tiny, src = damaged_src
    data = src.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[:-10])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with open_log(tmp_path / "cut.mcap") as log:
            got = read_all(log)
            assert {t: i.message_count for t, i in log.topics().items()} == tiny.counts
            assert log.damage == []
    for role in TABLE_ROLES:
        pd.testing.assert_frame_equal(got[role], tiny.tables[role], check_exact=True)


def test_truncated_ros1_bag_and_garbage_give_clean_errors(logs, tmp_path):
    data = Path(logs["rosbags-ros1"][0]).read_bytes()
    (tmp_path / "cut.bag").write_bytes(data[: len(data) // 2])
    with pytest.raises(FieldevalError, match=r"cut\.bag"), open_log(tmp_path / "cut.bag") as log:
        list(log.raw_messages())
    (tmp_path / "junk.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 3)
    with pytest.raises(FieldevalError, match=r"junk\.mcap: damaged log: unreadable record .*nothing readable survives"):
        open_log(tmp_path / "junk.mcap")
    with pytest.warns(LogDamageWarning), open_log(tmp_path / "junk.mcap", salvage=True) as log:
        assert log.topics() == {} and log.start_ns is None


def test_undecodable_message_names_topic_and_time(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "bad.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("sensor_msgs/msg/FluidPressure", "ros2msg",
                                msgdef_text("sensor_msgs/msg/FluidPressure").encode())
        cid = w.register_channel("/boom/pressure", "cdr", sid)
        w.add_message(cid, log_time=T0_NS + 42, data=b"\x00\x01\x00\x00\x07", publish_time=T0_NS + 42)
        w.finish()
    with open_log(path) as log, pytest.raises(FieldevalError, match=rf"/boom/pressure at log time {T0_NS + 42} .*FluidPressure"):
        signals.read_pressure(log)


# --------------------------------------------------------------------------------------
# wrong inputs


def test_missing_and_non_log_paths(tmp_path):
    with pytest.raises(FieldevalError, match="no such file or folder"):
        open_log(tmp_path / "nothing.mcap")
    (tmp_path / "notes.mcap").write_text("hello, I am text\n")
    with pytest.raises(FieldevalError, match=r"not an MCAP file or ROS bag \(no MCAP magic.*b'hello, I'"):
        open_log(tmp_path / "notes.mcap")
    (tmp_path / "empty.bag").write_bytes(b"")
    with pytest.raises(FieldevalError, match="an empty file"):
        open_log(tmp_path / "empty.bag")
    (tmp_path / "folder").mkdir()
    with pytest.raises(FieldevalError, match="folder without metadata.yaml"):
        open_log(tmp_path / "folder")


def test_missing_role_topic_lists_the_topics(tmp_path):
    tiny = write_tiny_log(tmp_path / "a.mcap", 3, roles=["pressure", "pump"])
    with open_log(tiny.path) as log:
        with pytest.raises(FieldevalError) as e:
            roles.require(log, {"frames": "/camera/image/compressed"}, "frames")
        assert str(e.value) == (
            f"log {tiny.path} has no topic '/camera/image/compressed' for role 'frames' "
            "(pipeline [topics].frames); topics in the log: /boom/pressure "
            "(sensor_msgs/msg/FluidPressure), /pump/command (std_msgs/msg/Float32)")
        with pytest.raises(FieldevalError, match="no topic '/camera/image/compressed'"):
            next(images.iter_frames(log))
        assert roles.resolve_roles(log)["frames"] is None


def test_wrong_type_on_a_role_topic(tmp_path):
    tiny = write_tiny_log(tmp_path / "a.mcap", 3, roles=["pressure", "pump"],
                          topics={"pump": "/boom/pressure2"})
    with open_log(tiny.path) as log, pytest.raises(FieldevalError, match=r"topic '/boom/pressure2' for role 'pressure'.*carries "
                                             r"std_msgs/msg/Float32; role 'pressure' reads sensor_msgs/msg/FluidPressure"):
        signals.read_pressure(log, "/boom/pressure2")


def _string_log(path, topic, payloads):
    tiny = make_tiny_log(2, roles=["pressure"])
    for k, text in enumerate(payloads):
        tiny.events.append(Event(topic, "std_msgs/msg/String", {"data": text}, T0_NS + 10**9 + k))
    return write_mcap(path, tiny)


@pytest.mark.parametrize("role,payload,pattern", [
    ("gt_plants", '{"schema": "fieldeval/ground_truth_plants/1", "plants": [', r"not JSON \(Expecting value at line 1"),
    ("gt_plants", json.dumps({"schema": "fieldeval/ground_truth_plants/1", "plants": [
        {"id": 0, "row": 0, "x_min_m": 0, "x_max_m": 1, "y_min_m": 0, "y_max_m": 1},
        {"id": 1, "row": 0, "x_min_m": "0.2", "x_max_m": 1, "y_min_m": 0, "y_max_m": 1}]}),
     r"ground_truth_plants.schema.json at \$\.plants\[1\]\.x_min_m: '0.2' is not of type 'number'"),
    ("gt_plants", json.dumps({"schema": "fieldeval/ground_truth_plants/1", "plants": [
        {"id": 0, "row": 0, "x_min_m": 0, "x_max_m": 1, "y_min_m": 2, "y_max_m": 1}]}),
     r"\$\.plants\[0\]: y_min_m = 2 is larger than y_max_m = 1"),
    ("gt_boxes", json.dumps({"schema": "fieldeval/ground_truth_boxes/1", "frame_stamp_ns": 5,
                             "boxes": [{"plant_id": 0, "x_min_px": 1, "y_min_px": 1, "x_max_px": 2}]}),
     r"at \$\.boxes\[0\]: 'y_max_px' is a required property"),
    ("gt_stains", '{"schema": "fieldeval/ground_truth_stains/1", "stains": [{"nozzle": 0, '
                  '"y_start_m": NaN, "y_end_m": 1.0}]}', r"not JSON \(NaN is not a JSON number\)"),
    ("gt_stains", json.dumps({"schema": "fieldeval/ground_truth_plants/1", "stains": []}),
     r"at \$\.schema: 'fieldeval/ground_truth_stains/1' was expected"),
])
def test_malformed_ground_truth_names_topic_time_and_path(tmp_path, role, payload, pattern):
    topic = roles.DEFAULT_TOPICS[role]
    path = _string_log(tmp_path / "gt.mcap", topic, [payload])
    with open_log(path) as log, pytest.raises(FieldevalError, match=rf"topic {topic} at log time {T0_NS + 10**9} .*{pattern}"):
        read_table(log, role)


def test_wheel_joint_missing_and_valve_count_changes(tmp_path):
    tiny = make_tiny_log(10, roles=["wheels", "valves"])
    t_bad = T0_NS + 2 * 10**9
    tiny.events.append(Event("/valves/command", "fieldeval_msgs/msg/ValveCommand",
                             {"header": {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": ""},
                              "open": [True, False]}, t_bad))
    write_mcap(tmp_path / "v.mcap", tiny)
    with open_log(tmp_path / "v.mcap") as log:
        with pytest.raises(FieldevalError, match=rf"at log time {t_bad} .*2 valve states, earlier messages had 4"):
            signals.read_valves(log)
        with pytest.raises(FieldevalError, match="no joint 'rear_left'; joints in the message: "
                                                 "wheel_left_joint, wheel_right_joint, caster_joint"):
            signals.read_wheels(log, joints=["rear_left", "wheel_right_joint"])


def test_empty_camera_info_and_empty_tables(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "e.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        for topic, typ in [("/camera/camera_info", "sensor_msgs/msg/CameraInfo"),
                           ("/boom/pressure", "sensor_msgs/msg/FluidPressure")]:
            w.register_channel(topic, "cdr", w.register_schema(typ, "ros2msg", msgdef_text(typ).encode()))
        w.finish()
    with open_log(path) as log:
        assert log.topics()["/boom/pressure"].message_count == 0 and log.start_ns is None
        p = signals.read_pressure(log)
        assert len(p) == 0 and p.dtypes.to_dict() == {"t_ns": np.int64, "pressure_pa": np.float64}
        with pytest.raises(FieldevalError, match="has no messages"):
            signals.read_camera_info(log)


# --------------------------------------------------------------------------------------
# sidecars


def test_sidecar_ground_truth_reads_like_the_topics(tmp_path, tiny):
    events = {e.topic: [] for e in tiny.events}
    for e in tiny.events:
        events[e.topic].append(e.msg)
    (tmp_path / "plants.json").write_text(events["/ground_truth/plants"][0]["data"])
    (tmp_path / "stains.json").write_text(events["/ground_truth/stains"][0]["data"])
    (tmp_path / "boxes.json").write_text("[" + ",".join(m["data"] for m in events["/ground_truth/boxes"]) + "]")
    (tmp_path / "boxes.jsonl").write_text("\n".join(m["data"] for m in events["/ground_truth/boxes"]) + "\n")
    for name, role in [("plants.json", "gt_plants"), ("stains.json", "gt_stains"),
                       ("boxes.json", "gt_boxes"), ("boxes.jsonl", "gt_boxes")]:
        got_role, table = ground_truth.read_gt_sidecar(tmp_path / name)
        assert got_role == role
        pd.testing.assert_frame_equal(table, tiny.tables[role], check_exact=True)
    (tmp_path / "mixed.json").write_text("[" + events["/ground_truth/plants"][0]["data"] + ","
                                         + events["/ground_truth/stains"][0]["data"] + "]")
    with pytest.raises(FieldevalError, match="mixes gt_plants, gt_stains"):
        ground_truth.read_gt_sidecar(tmp_path / "mixed.json")
    (tmp_path / "bad.jsonl").write_text(events["/ground_truth/boxes"][0]["data"] + "\n{oops\n")
    with pytest.raises(FieldevalError, match=r"bad\.jsonl line 2: ground truth is not JSON"):
        ground_truth.read_gt_sidecar(tmp_path / "bad.jsonl")
    (tmp_path / "other.json").write_text('{"schema": "something/else"}')
    with pytest.raises(FieldevalError, match=r"at \$\.schema: 'something/else' is not one of"):
        ground_truth.read_gt_sidecar(tmp_path / "other.json")


def test_schemas_are_valid_draft_2020_12():
    from jsonschema import Draft202012Validator

    from fieldeval.resources import schemas_dir

    for _role, (ident, name) in ground_truth.GT_SCHEMAS.items():
        schema = json.loads((schemas_dir() / name).read_text())
        Draft202012Validator.check_schema(schema)
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema" and schema["$id"]
        assert schema["properties"]["schema"]["const"] == ident
        items = next(v for k, v in schema["properties"].items() if v.get("type") == "array")["items"]
        assert all("description" in p for p in items["properties"].values())


def test_ros1_header_seq_does_not_leak(logs):
    """ROS 1 headers carry seq; the role tables have the same columns as from ROS 2."""
    with open_log(logs["rosbags-ros1"][0]) as log:
        topic, _, msg = next(log.messages(["/valves/command"]))
        assert hasattr(msg.header, "seq")
        assert list(signals.read_valves(log).columns)[:2] == ["t_ns", "log_time_ns"]
        raw = next(log.raw_messages(["/boom/pressure"]))[2]
        assert struct.unpack_from("<I", raw, 0)[0] >= 0 and log.topics()[topic].serialization == "ros1"


def test_idl_schema_falls_back_to_rosbags_definitions(tmp_path):
    """ros2 bag record may store IDL schemas, which mcap_ros2 cannot parse."""
    from mcap.writer import Writer

    ts = typestore(2)
    msg = {"header": {"stamp": {"sec": T0_NS // 10**9 + 3, "nanosec": 4}, "frame_id": "b"}, "fluid_pressure": 2.5e5,
           "variance": 0.0}
    path = tmp_path / "idl.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("sensor_msgs/msg/FluidPressure", "ros2idl", b"module sensor_msgs { };")
        cid = w.register_channel("/boom/pressure", "cdr", sid)
        data = ts.serialize_cdr(to_rosbags(ts, "sensor_msgs/msg/FluidPressure", msg), "sensor_msgs/msg/FluidPressure")
        w.add_message(cid, log_time=T0_NS, data=bytes(data), publish_time=T0_NS)
        w.finish()
    with open_log(path) as log:
        p = signals.read_pressure(log)
    assert p["t_ns"].tolist() == [T0_NS + 3_000_000_004] and p["pressure_pa"].tolist() == [2.5e5]


def _read_everything(path):
    try:                                          # the default opens clean or stops in one line
        open_log(path).close()
    except FieldevalError as exc:
        assert "\n" not in str(exc)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogDamageWarning)
        with open_log(path, salvage=True) as log:
            for role in TABLE_ROLES:
                if roles.resolve_roles(log)[role]:
                    read_table(log, role)
            if roles.resolve_roles(log)["frames"]:
                list(images.iter_frames(log))
            roles.topic_stats(log)


@pytest.mark.parametrize("which", ["mcap", "rosbags-ros1"])
def test_random_damage_gives_only_clean_errors(which, logs, tmp_path):
    """Property: a flipped byte anywhere (seeded positions) or a cut anywhere reads with
    warnings or fails with FieldevalError, never with a library exception."""
    src = Path(logs[which][0])
    data = src.read_bytes()
    rng = np.random.default_rng(11)
    bad = tmp_path / src.name
    outcomes = {"ok": 0, "error": 0}
    for pos in rng.integers(0, len(data), 25):
        damaged = bytearray(data)
        damaged[pos] ^= 0x5A
        for blob in (bytes(damaged), data[:pos]):
            bad.write_bytes(blob)
            try:
                _read_everything(bad)
                outcomes["ok"] += 1
            except FieldevalError as exc:
                assert "\n" not in str(exc)
                outcomes["error"] += 1
    assert outcomes["ok"] + outcomes["error"] == 50 and outcomes["ok"] > 0


@pytest.mark.parametrize("options", [
    {"use_chunking": False},
    {"compression": "LZ4", "chunk_size": 4096},
    {"compression": "NONE", "chunk_size": 4096, "index_types": "NONE"},
    {"chunk_size": 4096, "use_statistics": False, "repeat_schemas": False, "repeat_channels": False},
    {"chunk_size": 4096, "repeat_schemas": False},
    {"use_chunking": False, "use_statistics": False, "index_types": "NONE"},
])
def test_other_mcap_layouts_read_the_same(options, logs, tiny, tmp_path):
    """Un-chunked, lz4, uncompressed, index-free and statistics-free files (written with mcap's
    own Writer from the records of the tiny log) give the same tables and frames."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, IndexType, Writer

    opts = dict(options)
    if "compression" in opts:
        opts["compression"] = CompressionType[opts["compression"]]
    if "index_types" in opts:
        opts["index_types"] = IndexType[opts["index_types"]]
    path = tmp_path / "layout.mcap"
    with open(logs["mcap"][0], "rb") as src, open(path, "wb") as f:
        reader = make_reader(src)
        w = Writer(f, **opts)
        w.start()
        schema_ids, channel_ids = {}, {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if channel.id not in channel_ids:
                if schema.id not in schema_ids:
                    schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                channel_ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                             schema_ids[schema.id])
            w.add_message(channel_ids[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with open_log(path) as log:
            assert {t: i.message_count for t, i in log.topics().items()} == tiny.counts
            got = read_all(log)
    for role in TABLE_ROLES:
        pd.testing.assert_frame_equal(got[role], tiny.tables[role], check_exact=True)
    assert [f[4] for f in got["frames"]] == [d for *_, d in tiny.frames]


def test_a_bag_that_vanishes_before_a_second_thread_reads_it_is_one_line(tmp_path):
    """A second thread opens its own rosbags reader; if the bag is gone by then, that is one
    FieldevalError line naming the log, not rosbags' traceback."""
    path = write_rosbag1(tmp_path / "gone.bag", make_tiny_log(5))
    errors: list[BaseException] = []
    with open_log(path) as log:
        path.unlink()

        def read() -> None:
            try:
                list(log.raw_messages())
            except BaseException as exc:  # noqa: BLE001 - checked below
                errors.append(exc)
        t = threading.Thread(target=read)
        t.start()
        t.join(30)
    assert len(errors) == 1 and isinstance(errors[0], FieldevalError)
    assert str(path) in str(errors[0]) and "no longer readable" in str(errors[0])
