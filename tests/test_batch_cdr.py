"""Batch decoding of fixed-layout messages (fieldeval.logs.cdr.decode_fixed) and the signal
readers' batch path: equal to the per-message decoders (mcap_ros2 on the sample logs, rosbags
on hand-made messages), and the readers' tables equal to those of the per-message path."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest

from fieldeval.logs import cdr, fields, ground_truth, signals
from fieldeval.logs.msgdefs import typestore
from fieldeval.logs.reader import open_log
from fieldeval.logs.writer import McapLogWriter, header

SAMPLES = Path(__file__).resolve().parent.parent / "sample_logs"
SPECS = {"/wheel/joint_states": cdr.JOINT_STATE, "/boom/pressure": cdr.FLUID_PRESSURE,
         "/pump/command": cdr.FLOAT32, "/ground_truth/boom_pose": cdr.POSE_STAMPED,
         "/valves/command": cdr.VALVE_COMMAND}


def field_of(msg, name):
    for part in name.split("."):
        msg = getattr(msg, part)
    return msg


def assert_batch_equals_messages(got, msgs, spec):
    """Every field of every message, as the per-message decoder read it, bit for bit."""
    out, structure = got
    stamps = [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in msgs] \
        if spec[0][1] == "header" else None
    if stamps is not None:
        assert out["stamp_ns"].dtype == np.int64 and out["stamp_ns"].tolist() == stamps
        assert all(m.header.frame_id == structure["frame_id"] for m in msgs)
    for name, kind in spec:
        if kind == "header":
            continue
        if kind == "str[]":
            assert all(list(field_of(m, name)) == structure[name] for m in msgs)
            continue
        col = out[name]
        ref = [field_of(m, name) for m in msgs]
        if kind == "bool[]":
            assert (col != 0).tolist() == [[bool(v) for v in r] for r in ref]
        elif kind.endswith("[]"):
            assert col.shape == (len(msgs), len(ref[0]))
            assert np.asarray(ref, np.float64).reshape(col.shape).tobytes() == col.astype(np.float64).tobytes()
        else:
            assert np.asarray(ref, np.float64).tobytes() == col.astype(np.float64).tobytes()


@pytest.mark.parametrize("log_name", ["zhou2021_E1.mcap", "nasir2023_tobacco.mcap"])
def test_batch_equals_mcap_ros2_on_the_sample_logs(log_name):
    with open_log(SAMPLES / log_name) as log:
        for topic, spec in SPECS.items():
            raw = [(t, bytes(p)) for _, t, p in log.raw_messages([topic])]
            got = cdr.decode_fixed([p for _, p in raw], spec)
            assert got is not None, topic                    # the simulator writes one layout per topic
            assert_batch_equals_messages(got, [log.decode(topic, p, t) for t, p in raw], spec)


def ser(msgtype, msg):
    return bytes(typestore(2).serialize_cdr(msg, msgtype))


def joint_state(t_ns, names, pos, vel=(), frame="base"):
    store = typestore(2)
    JS, Header, Time = (store.types[n] for n in ("sensor_msgs/msg/JointState", "std_msgs/msg/Header",
                                                 "builtin_interfaces/msg/Time"))
    h = Header(stamp=Time(sec=t_ns // 10 ** 9, nanosec=t_ns % 10 ** 9), frame_id=frame)
    return JS(header=h, name=list(names), position=np.asarray(pos, np.float64),
              velocity=np.asarray(vel, np.float64), effort=np.zeros(0))


def deser(msgtype, buf):
    return typestore(2).deserialize_cdr(buf, msgtype)


def test_hand_made_joint_states_edge_values():
    js = "sensor_msgs/msg/JointState"
    vals = [0.0, -0.0, math.inf, -math.inf, math.nan, 5e-324, 1.7976931348623157e308, -1.5]
    msgs = [joint_state(1_700_000_000_123_456_789 + k, ["l", "r"], [vals[k], vals[-1 - k]], [k, -k], frame="odd")
            for k in range(len(vals))]
    bufs = [ser(js, m) for m in msgs]
    got = cdr.decode_fixed(bufs, cdr.JOINT_STATE)
    assert got is not None
    assert_batch_equals_messages(got, [deser(js, b) for b in bufs], cdr.JOINT_STATE)
    assert got[1] == {"frame_id": "odd", "name": ["l", "r"]}
    assert math.copysign(1.0, got[0]["position"][1, 0]) == -1.0            # -0.0 kept
    assert got[0]["stamp_ns"][0] == 1_700_000_000_123_456_789


@pytest.mark.parametrize("change", ["names", "name_length", "frame_id", "sequence_length"])
def test_layouts_that_differ_between_messages_fall_back(change):
    js = "sensor_msgs/msg/JointState"
    base = [joint_state(10 ** 9 + k, ["left", "right"], [1.0, 2.0]) for k in range(3)]
    other = {"names": joint_state(5, ["lefx", "right"], [1.0, 2.0]),           # same length, other text
             "name_length": joint_state(5, ["left", "righ"], [1.0, 2.0]),
             "frame_id": joint_state(5, ["left", "right"], [1.0, 2.0], frame="bose"),
             "sequence_length": joint_state(5, ["left", "right"], [1.0, 2.0, 3.0])}[change]
    bufs = [ser(js, m) for m in base + [other]]
    assert cdr.decode_fixed(bufs, cdr.JOINT_STATE) is None
    assert cdr.decode_fixed(bufs[:3], cdr.JOINT_STATE) is not None


def test_other_encapsulations_and_short_messages_fall_back():
    buf = ser("std_msgs/msg/Float32", typestore(2).types["std_msgs/msg/Float32"](data=1.5))
    assert cdr.decode_fixed([buf], cdr.FLOAT32)[0]["data"].tolist() == [1.5]
    big_endian = b"\x00\x00\x00\x00" + struct.pack(">f", 1.5)
    assert cdr.decode_fixed([big_endian], cdr.FLOAT32) is None
    assert cdr.decode_fixed([buf[:6]], cdr.FLOAT32) is None                     # cut short
    assert cdr.decode_fixed([buf + b"\x00" * 8], cdr.FLOAT32) is None            # trailing bytes
    assert cdr.decode_fixed([], cdr.FLOAT32) is None
    js = ser("sensor_msgs/msg/JointState", joint_state(1, ["a"], [1.0]))
    assert cdr.decode_fixed([js[:-4]], cdr.JOINT_STATE) is None


def test_valve_command_bools_and_float_specs():
    store = typestore(2)
    VC, Header, Time = (store.types[n] for n in ("fieldeval_msgs/msg/ValveCommand", "std_msgs/msg/Header",
                                                 "builtin_interfaces/msg/Time"))
    states = [[True, False, True], [False, False, False], [True, True, True]]
    bufs = [ser("fieldeval_msgs/msg/ValveCommand",
                VC(header=Header(stamp=Time(sec=k, nanosec=7), frame_id=""), open=np.asarray(s, bool)))
            for k, s in enumerate(states)]
    out, _ = cdr.decode_fixed(bufs, cdr.VALVE_COMMAND)
    assert (out["open"] != 0).tolist() == states and out["stamp_ns"].tolist() == [7, 10 ** 9 + 7, 2 * 10 ** 9 + 7]
    f64 = [ser("std_msgs/msg/Float64", store.types["std_msgs/msg/Float64"](data=v)) for v in (0.1, -2.5)]
    assert cdr.decode_fixed(f64, cdr.FLOAT64)[0]["data"].tolist() == [0.1, -2.5]


def test_cdr_string():
    S = typestore(2).types["std_msgs/msg/String"]
    for text in ("", "plain", '{"x": "\u00e9\u4e2d"}', "a" * 1001):
        assert cdr.cdr_string(ser("std_msgs/msg/String", S(data=text))) == text
    buf = ser("std_msgs/msg/String", S(data="abc"))
    assert cdr.cdr_string(buf[:-1]) is None and cdr.cdr_string(b"\x00\x00" + buf[2:]) is None
    assert cdr.cdr_string(buf[:8] + b"\xff\xfe\x00" + buf[11:]) is None      # not UTF-8


def write_log(path, events):
    with McapLogWriter(path) as w:
        for topic, msgtype, msg, t in events:
            w.write(topic, msgtype, msg, t)


def read_all(path, n_nozzles=3):
    """Every signal reader's table and checks, and the ground truth, of one log."""
    checks: dict = {}
    with open_log(path) as log:
        out = {"wheels": signals.read_wheels(log, checks=checks), "pressure": signals.read_pressure(log, checks=checks),
               "pump": signals.read_pump(log, checks=checks),
               "valves": signals.read_valves(log, checks=checks, n_nozzles=n_nozzles),
               "pose": signals.read_gt_pose(log, checks=checks)}
        if "/ground_truth/stains" in log.topics():
            out["stains"] = ground_truth.read_gt_stains(log)
    return out, checks


def hand_log(path, odd_frame=False, bad_pressure=False):
    t0 = 1_700_000_000 * 10 ** 9
    ev = []
    for k in range(40):
        t = t0 + k * 10_000_000
        stamp_t = t - 1000 if k != 17 else t - 2 * 10 ** 9 + 1       # one stamp goes back
        ev.append(("/wheel/joint_states", "sensor_msgs/msg/JointState",
                   {"header": header(stamp_t, "odom"), "name": ["wheel_right_joint", "wheel_left_joint"],
                    "position": [0.01 * k, -0.02 * k], "velocity": [], "effort": []}, t))
        p = math.nan if (bad_pressure and k == 3) else 1.2e5 + 17.25 * k
        ev.append(("/boom/pressure", "sensor_msgs/msg/FluidPressure",
                   {"header": header(t, "boomx" if (odd_frame and k == 20) else "boom"), "fluid_pressure": p,
                    "variance": 0.0}, t + 1))
        ev.append(("/pump/command", "std_msgs/msg/Float32", {"data": 100.0 + 0.5 * k}, t + 2))
        ev.append(("/ground_truth/boom_pose", "geometry_msgs/msg/PoseStamped",
                   {"header": header(t, "field"), "pose": {"position": {"x": 0.1, "y": 0.01 * k, "z": 0.5},
                                                          "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}},
                   t + 3))
        if k % 10 == 0:
            ev.append(("/valves/command", "fieldeval_msgs/msg/ValveCommand",
                       {"header": header(t), "open": [k % 20 == 0, True, False]}, t + 4))
    stains = '{"schema": "fieldeval/ground_truth_stains/1", "stains": [{"nozzle": 0, "y_start_m": 0.5, "y_end_m": 0.75}]}'
    ev.append(("/ground_truth/stains", "std_msgs/msg/String", {"data": stains}, t0 + 5))
    ev.sort(key=lambda e: e[3])
    write_log(path, ev)


@pytest.mark.parametrize("variant", [{}, {"odd_frame": True}, {"bad_pressure": True}])
def test_readers_batch_and_per_message_paths_give_equal_tables(tmp_path, monkeypatch, variant):
    path = tmp_path / "hand.mcap"
    hand_log(path, **variant)
    fast, fast_checks = read_all(path)
    monkeypatch.setattr(cdr, "decode_fixed", lambda payloads, spec: None)
    monkeypatch.setattr(ground_truth, "cdr_string", lambda buf: None)
    slow, slow_checks = read_all(path)
    assert fast_checks == slow_checks and fast_checks["/wheel/joint_states"] == {"stamp_went_back": 1}
    for name in fast:
        assert fast[name].equals(slow[name]), name
        assert list(fast[name].dtypes) == list(slow[name].dtypes), name
    # known values, independent of both paths
    assert fast["pump"]["pwm"].tolist() == [100.0 + 0.5 * k for k in range(40)]
    assert fast["wheels"]["left_rad"].iloc[1] == -0.02 and fast["wheels"]["right_rad"].iloc[1] == 0.01
    assert fast["valves"][["open_0", "open_1", "open_2"]].to_numpy().tolist() == \
        [[True, True, False], [False, True, False]] * 2
    assert fast["stains"]["y_end_m"].tolist() == [0.75]


def test_a_reader_decodes_each_topic_once_and_reads_the_log_in_one_pass(tmp_path, monkeypatch):
    path = tmp_path / "hand.mcap"
    hand_log(path)
    with open_log(path) as log:
        passes = []
        real = type(log).raw_messages

        def counting(self, topics=None, *a, **kw):
            passes.append(tuple(topics or ()))
            return real(self, topics, *a, **kw)

        monkeypatch.setattr(type(log), "raw_messages", counting)
        signals.read_wheels(log)
        signals.read_pressure(log)
        signals.read_pump(log)
        assert len(passes) == 1 and "/boom/pressure" in passes[0]
        signals.read_pressure(log)                         # a second read of a topic: its own pass
        assert passes[-1] == ("/boom/pressure",)
        t, raw = fields.topic_payloads(log, "/pump/command")
        assert len(t) == len(raw) == 40 and all(isinstance(b, bytes) for b in raw)


def test_camera_info_the_same_with_and_without_the_read_ahead():
    path = SAMPLES / "zhou2021_E2.mcap"
    with open_log(path) as log:
        alone = signals.read_camera_info(log)                  # lazy: up to the first message
    with open_log(path) as log:
        signals.read_pressure(log)                             # reads ahead, camera_info included
        assert fields._READ_AHEAD[log].get("/camera/camera_info")
        after = signals.read_camera_info(log)
        assert "/camera/camera_info" not in fields._READ_AHEAD[log]
    assert after == alone and alone["width"] == 320 and alone["fx"] > 0
