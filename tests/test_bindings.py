"""Roles bound to any topic, type and field (fieldeval/logs/bindings.py, adapters.py; issue 20).

Logs are written here with fieldeval's McapLogWriter and with rosbags' own ROS 2 / ROS 1
writers (a ROS 1 bag with a custom type that only the bag's connection records define); the
expected tables are computed in the tests from the values written (path lengths, trapezoids
by hand, unit factors from their definitions), never through fieldeval's readers.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from logfactory import to_rosbags

from fieldeval.config import load_pipeline
from fieldeval.errors import FieldevalError
from fieldeval.logs import adapters
from fieldeval.logs.bindings import check_bindings, format_field_path, get_field, parse_field_path, resolve
from fieldeval.logs.msgdefs import typestore
from fieldeval.logs.reader import open_log
from fieldeval.logs.writer import McapLogWriter, header
from fieldeval.run import run_log
from fieldeval.stages.read import read

ROOT = Path(__file__).resolve().parent.parent
ZHOU = ROOT / "pipelines" / "zhou2021.toml"          # 4 nozzles, wheel radius 0.30 m
T0 = 1_700_000_000 * 10**9
MS = 1_000_000
ODOM, TWIST, FIX = "nav_msgs/msg/Odometry", "geometry_msgs/msg/TwistStamped", "sensor_msgs/msg/NavSatFix"
JOINTS = "sensor_msgs/msg/JointState"


def _cfg(**topics):
    return load_pipeline(ZHOU, {f"topics.{role}": value for role, value in topics.items()})


def _write_mcap(path: Path, events) -> Path:
    with McapLogWriter(path) as w:
        for topic, msgtype, msg, t in sorted(events, key=lambda e: e[3]):
            w.write(topic, msgtype, msg, t)
    return path


def _read(path: Path, cfg) -> dict:
    with open_log(path) as log:
        return read.func(log, cfg)


def _one_line(exc) -> str:
    text = str(exc.value)
    assert "\n" not in text and "Traceback" not in text
    return text


def _odom(t_stamp: int, x: float, y: float, vx: float = 0.0) -> dict:
    return {"header": header(t_stamp, "odom"), "child_frame_id": "base_link",
            "pose": {"pose": {"position": {"x": x, "y": y, "z": 0.0},
                              "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}, "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": {"x": vx, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                      "covariance": [0.0] * 36}}


def _twist(t_stamp: int, vx: float) -> dict:
    return {"header": header(t_stamp, "base"), "twist": {"linear": {"x": vx, "y": 0.0, "z": 0.0},
                                                          "angular": {"x": 0.0, "y": 0.0, "z": 0.0}}}


def _fix(t_stamp: int, lat: float, lon: float, status: int = 0) -> dict:
    return {"header": header(t_stamp, "gps"), "status": {"status": status, "service": 1}, "latitude": lat,
            "longitude": lon, "altitude": 100.0, "position_covariance": [0.0] * 9, "position_covariance_type": 0}


def _joints(t_stamp: int, pos=(0.0, 0.0), vel=(0.0, 0.0)) -> dict:
    return {"header": header(t_stamp, "base"), "name": ["wheel_left_joint", "wheel_right_joint"],
            "position": list(pos), "velocity": list(vel), "effort": []}


def _multiarray(states) -> dict:
    return {"layout": {"dim": [], "data_offset": 0}, "data": bytes(states)}


def _hand_path_length(points) -> list[float]:
    out, s = [0.0], 0.0
    for (x0, y0), (x1, y1) in zip(points, points[1:]):
        s += math.sqrt((x1 - x0) ** 2 + (y1 - y0) ** 2)
        out.append(s)
    return out


# --------------------------------------------------------------------------------------
# field paths


def test_field_paths_parse_and_resolve_in_both_backends(tmp_path):
    assert parse_field_path("a.b[2].c") == ("a", "b", 2, "c")
    assert parse_field_path("position[0]") == ("position", 0)
    assert format_field_path(("a", "b", 2, "c")) == "a.b[2].c"
    for bad in ("a..b", "a[x]", "1a", "a.[0]", ""):
        with pytest.raises(FieldevalError, match="is not a field name"):
            parse_field_path(bad)
    path = _write_mcap(tmp_path / "o.mcap", [("/odom", ODOM, _odom(T0, 1.5, -2.25, 0.75), T0)])
    with open_log(path) as log:
        (_, _, raw), = log.raw_messages()
        msg = log.decode("/odom", raw, T0)
        assert get_field(msg, ("pose", "pose", "position", "y")) == -2.25
        assert get_field(msg, ("pose", "covariance", 35)) == 0.0
        b = resolve(log, {"topic": "/odom", "field": "twist.twist.linear.x", "quantity": "speed"}, "wheels")
        assert b.fields == (("twist", "twist", "linear", "x"),) and b.unit == "m/s" and b.stamped


# --------------------------------------------------------------------------------------
# travel adapters


def test_odometry_position_path_length_with_a_nan_and_a_stamp_that_jumps_back(tmp_path):
    """Default adapter of Odometry (a plain topic): the path length of pose.pose.position in x-y,
    from the first usable sample; a NaN and a stamp 1 s back are dropped and counted."""
    pts = [(0.2 * k + 0.01 * k * k, 0.05 * math.sin(k)) for k in range(40)]
    events = [("/odom", ODOM, _odom(T0 + k * 50 * MS - MS, x, y), T0 + k * 50 * MS) for k, (x, y) in enumerate(pts)]
    events[10][2]["pose"]["pose"]["position"]["x"] = math.nan
    events[20][2]["header"] = header(T0 - 1000 * MS)
    path = _write_mcap(tmp_path / "odom.mcap", events)
    out = _read(path, _cfg(wheels="/odom"))
    kept = [k for k in range(40) if k not in (10, 20)]
    truth = _hand_path_length([pts[k] for k in kept])
    travel = out["travel"]
    assert travel["t_ns"].tolist() == [T0 + k * 50 * MS - MS for k in kept]
    assert travel["s_m"].iloc[0] == 0.0 and travel["s_m"].iloc[-1] == pytest.approx(truth[-1], rel=1e-12)
    np.testing.assert_allclose(travel["s_m"], truth, rtol=1e-12, atol=1e-15)
    assert out["signal_checks"] == {"/odom": {"non_finite": 1, "stamp_went_back": 1}}


def test_odometry_twist_speed_integrated_by_hand(tmp_path):
    """v = 1, 2, 4 m/s at 0, 0.5, 1.5 s: s = 0, (1 + 2) / 2 x 0.5 = 0.75, 0.75 + (2 + 4) / 2 x 1 = 3.75 m."""
    events = [("/odom", ODOM, _odom(T0 + round(t * 1e9), 0.0, 0.0, v), T0 + round(t * 1e9) + MS)
              for t, v in ((0.0, 1.0), (0.5, 2.0), (1.5, 4.0))]
    path = _write_mcap(tmp_path / "tw.mcap", events)
    cfg = _cfg(wheels={"topic": "/odom", "type": ODOM, "field": "twist.twist.linear.x", "quantity": "speed",
                       "unit": "m/s"})
    travel = _read(path, cfg)["travel"]
    assert travel["t_ns"].tolist() == [T0, T0 + 500 * MS, T0 + 1500 * MS]
    assert travel["s_m"].tolist() == [0.0, 0.75, 3.75]


def test_numeric_std_msgs_speed_in_km_h_and_distance_in_m(tmp_path):
    """std_msgs has no header: sample time = log time. 36 km/h = 10 m/s."""
    ev = [("/speed", "std_msgs/msg/Float64", {"data": v}, T0 + k * 100 * MS) for k, v in enumerate([36.0, 36.0, 72.0])]
    ev += [("/dist", "std_msgs/msg/Float32", {"data": d}, T0 + k * 100 * MS + 1) for k, d in enumerate([5.0, 5.5, 6.25])]
    path = _write_mcap(tmp_path / "num.mcap", ev)
    speed = _read(path, _cfg(wheels={"topic": "/speed", "quantity": "speed", "unit": "km/h"}))["travel"]
    assert speed["t_ns"].tolist() == [T0, T0 + 100 * MS, T0 + 200 * MS]
    np.testing.assert_allclose(speed["s_m"], [0.0, 1.0, 1.0 + 1.5], rtol=1e-12)
    dist = _read(path, _cfg(wheels={"topic": "/dist", "unit": "m"}))["travel"]       # the unit implies distance
    assert dist["s_m"].tolist() == [0.0, 0.5, 1.25]


def test_jointstate_wheel_speed_integrated(tmp_path):
    """wheel_speed: mean of the two wheel joints' velocity x 0.30 m, trapezoid over the stamps."""
    vel = [(1.0, 3.0), (2.0, 2.0), (5.0, 3.0)]
    ev = [("/js", JOINTS, _joints(T0 + k * 200 * MS, vel=v), T0 + k * 200 * MS + MS) for k, v in enumerate(vel)]
    path = _write_mcap(tmp_path / "js.mcap", ev)
    travel = _read(path, _cfg(wheels={"topic": "/js", "quantity": "wheel_speed"}))["travel"]
    v = [0.3 * 2.0, 0.3 * 2.0, 0.3 * 4.0]
    np.testing.assert_allclose(travel["s_m"], [0.0, v[0] * 0.2, v[0] * 0.2 + (v[1] + v[2]) / 2 * 0.2], rtol=1e-12)


def test_enu_tangent_plane_against_hand_computed_arcs():
    """1e-5 deg of latitude at the equator is the meridian radius of curvature there,
    M = a (1 - e^2) = 6 335 439.327 m, x 1e-5 x pi / 180 = 1.10574 m (north); 1e-5 deg of
    longitude at 45 deg is N cos(45 deg) x 1e-5 x pi / 180 = 0.78846 m (east)."""
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    e, n, u = adapters.geodetic_to_enu(1e-5, 0.0, 0.0, 0.0, 0.0)
    assert n == pytest.approx(a * (1 - e2) * math.radians(1e-5), rel=1e-7) and n == pytest.approx(1.10574, abs=1e-5)
    assert abs(e) < 1e-9 and abs(u) < 1e-6
    e, n, _ = adapters.geodetic_to_enu(45.0, 7.00001, 0.0, 45.0, 7.0)
    nu = a / math.sqrt(1 - e2 * math.sin(math.radians(45)) ** 2)
    assert e == pytest.approx(nu * math.cos(math.radians(45)) * math.radians(1e-5), rel=1e-6)
    assert e == pytest.approx(0.78846, abs=1e-5) and abs(n) < 1e-5


def test_navsatfix_path_length_drops_no_fix_samples(tmp_path):
    """Fixes stepping north by 1e-5 deg at the equator (1.10574 m each); one without a fix
    (status -1, its position garbage) is dropped as no_fix."""
    ev = [("/gps/fix", FIX, _fix(T0 + k * 100 * MS, k * 1e-5, 0.0), T0 + k * 100 * MS + MS) for k in range(6)]
    ev[3][2].update(status={"status": -1, "service": 1}, latitude=12.0)
    path = _write_mcap(tmp_path / "gps.mcap", ev)
    out = _read(path, _cfg(wheels="/gps/fix"))
    step = 6378137.0 * (1 - (1 / 298.257223563) * (2 - 1 / 298.257223563)) * math.radians(1e-5)
    assert out["travel"]["t_ns"].tolist() == [T0 + k * 100 * MS for k in (0, 1, 2, 4, 5)]
    np.testing.assert_allclose(out["travel"]["s_m"], [0, step, 2 * step, 4 * step, 5 * step], rtol=1e-6)
    assert out["signal_checks"] == {"/gps/fix": {"no_fix": 1}}


# --------------------------------------------------------------------------------------
# pressure and valves


def test_multiarray_valves_and_a_psi_pressure(tmp_path):
    """UInt8MultiArray, one 0/1 entry per nozzle, no header (log time); Float32 pressure in psi
    (1 psi = 0.45359237 kg x 9.80665 m/s^2 / 0.0254^2 m^2 = 6894.757293168 Pa)."""
    states = [[1, 0, 0, 1], [1, 1, 0, 1], [0, 0, 0, 0]]
    ev = [("/sprayer/valves", "std_msgs/msg/UInt8MultiArray", _multiarray(s), T0 + k * 300 * MS)
          for k, s in enumerate(states)]
    ev += [("/odom", ODOM, _odom(T0 + k * 100 * MS, 0.1 * k, 0.0), T0 + k * 100 * MS) for k in range(10)]
    psi = [20.0, 20.5, 19.75]
    ev += [("/boom/psi", "std_msgs/msg/Float32", {"data": p}, T0 + k * 10 * MS + 7) for k, p in enumerate(psi)]
    path = _write_mcap(tmp_path / "va.mcap", ev)
    cfg = _cfg(wheels="/odom", valves={"topic": "/sprayer/valves", "encoding": "per_nozzle"},
               pressure={"topic": "/boom/psi", "type": "std_msgs/msg/Float32", "unit": "psi"})
    out = _read(path, cfg)
    v = out["valves"]
    assert v["t_ns"].tolist() == v["log_time_ns"].tolist() == [T0, T0 + 300 * MS, T0 + 600 * MS]
    assert v[[f"open_{i}" for i in range(4)]].to_numpy().astype(int).tolist() == states
    assert out["pressure"]["pressure_pa"].tolist() == pytest.approx([p * 0.45359237 * 9.80665 / 0.0254 ** 2 for p in psi],
                                                                    rel=1e-15)
    assert out["pressure"]["pressure_pa"].iloc[0] == pytest.approx(20 * 6894.757293168, rel=1e-12)
    assert out["recorded_intervals"].values.tolist() == [[0, T0, T0 + 600 * MS], [1, T0 + 300 * MS, T0 + 600 * MS],
                                                          [3, T0, T0 + 600 * MS]]


def _ros2_bag(path: Path, events) -> Path:
    from rosbags.rosbag2 import Writer

    ts = typestore(2)
    with Writer(path, version=9) as w:
        conns = {}
        for topic, msgtype, msg, t in sorted(events, key=lambda e: e[3]):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], t, ts.serialize_cdr(to_rosbags(ts, msgtype, msg), msgtype))
    return path


def test_ros2_bag_twist_bar_pressure_and_one_bool_topic_per_nozzle(tmp_path):
    """TwistStamped (plain topic: speed twist.linear.x), Float32 pressure in bar, and one
    std_msgs Bool per nozzle (on change only; nozzle 1 never publishes) merged into one table:
    the other nozzles hold their state, all closed before their first message."""
    ev = [("/cmd_vel", TWIST, _twist(T0 + k * 100 * MS, 0.5 + 0.1 * k), T0 + k * 100 * MS + MS) for k in range(11)]
    bars = [2.5, 3.0, 2.75, 3.25]
    ev += [("/p", "std_msgs/msg/Float32", {"data": b}, T0 + k * 20 * MS + 3) for k, b in enumerate(bars)]
    bools = [(0, True, 100), (2, True, 250), (0, False, 400), (3, True, 400), (3, False, 700)]
    ev += [(f"/nozzle{i}/open", "std_msgs/msg/Bool", {"data": s}, T0 + ms * MS) for i, s, ms in bools]
    ev += [("/nozzle1/open", "std_msgs/msg/Bool", {"data": False}, T0 + 950 * MS)]
    path = _ros2_bag(tmp_path / "bag2", ev)
    cfg = _cfg(wheels="/cmd_vel", pressure={"topic": "/p", "unit": "bar"},
               valves={"topics": [f"/nozzle{i}/open" for i in range(4)], "encoding": "per_topic"})
    out = _read(path, cfg)
    v = [0.5 + 0.1 * k for k in range(11)]
    s = [0.0]
    for a, b in zip(v, v[1:]):
        s.append(s[-1] + (a + b) / 2 * 0.1)
    np.testing.assert_allclose(out["travel"]["s_m"], s, rtol=1e-12)
    assert out["pressure"]["pressure_pa"].tolist() == [b * 1e5 for b in bars]
    valves = out["valves"]
    assert valves["t_ns"].tolist() == [T0 + ms * MS for ms in (100, 250, 400, 700, 950)]
    assert valves[[f"open_{i}" for i in range(4)]].to_numpy().astype(int).tolist() == \
        [[1, 0, 0, 0], [1, 0, 1, 0], [0, 0, 1, 1], [0, 0, 1, 0], [0, 0, 1, 0]]
    assert out["roles_found"]["valves"] and out["signal_checks"] == {}


WHEEL_SPEED_MSG = "std_msgs/Header header\nfloat64 speed_kmh\nuint8 gear\n"


def test_ros1_bag_bitmask_valves_and_a_custom_type_known_only_from_the_bag(tmp_path):
    """A ROS 1 bag: UInt32 bitmask valves (bit i = nozzle i) and travel from a custom
    my_robot_msgs/WheelSpeed that fieldeval's type stores do not know (its definition lives in
    the bag's connection record)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    custom = "my_robot_msgs/msg/WheelSpeed"
    assert custom not in typestore(1).fielddefs and custom not in typestore(2).fielddefs
    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg(WHEEL_SPEED_MSG, custom))
    masks = [0b0000, 0b0101, 0b1111, 0b1000]
    speeds = [3.6, 7.2, 7.2, 18.0]        # km/h: 1, 2, 2, 5 m/s
    ev = [("/valve_mask", "std_msgs/msg/UInt32", {"data": m}, T0 + k * 250 * MS) for k, m in enumerate(masks)]
    ev += [("/wheel_speed", custom, {"header": header(T0 + k * 500 * MS), "speed_kmh": v, "gear": 1},
            T0 + k * 500 * MS + MS) for k, v in enumerate(speeds)]
    path = tmp_path / "r1.bag"
    with Writer(path) as w:
        conns = {}
        for i, (topic, msgtype, msg, t) in enumerate(sorted(ev, key=lambda e: e[3])):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], t, ts.serialize_ros1(to_rosbags(ts, msgtype, msg, seq=i), msgtype))
    cfg = _cfg(wheels={"topic": "/wheel_speed", "type": custom, "field": "speed_kmh", "quantity": "speed", "unit": "km/h"},
               valves={"topic": "/valve_mask", "type": "std_msgs/msg/UInt32", "encoding": "bitmask"})
    out = _read(path, cfg)
    assert out["travel"]["t_ns"].tolist() == [T0 + k * 500 * MS for k in range(4)]
    np.testing.assert_allclose(out["travel"]["s_m"], [0.0, 0.75, 1.75, 1.75 + 1.75], rtol=1e-12)
    got = out["valves"][[f"open_{i}" for i in range(4)]].to_numpy().astype(int).tolist()
    assert got == [[(m >> i) & 1 for i in range(4)] for m in masks]
    with pytest.raises(FieldevalError) as exc:
        _read(path, _cfg(wheels={"topic": "/wheel_speed", "field": "speed_mph", "quantity": "speed", "unit": "km/h"}))
    assert "my_robot_msgs/msg/WheelSpeed has no field 'speed_mph' (its fields: header, speed_kmh, gear)" in _one_line(exc)


def test_valve_command_and_jointstate_keep_their_readers(tmp_path):
    """A plain ValveCommand / JointState binding still reads as before (the batch paths)."""
    ev = [("/w", JOINTS, _joints(T0 + k * 20 * MS, pos=(0.1 * k, 0.3 * k)), T0 + k * 20 * MS) for k in range(5)]
    ev += [("/valves/command", "fieldeval_msgs/msg/ValveCommand", {"header": header(T0 + 5), "open": [True, False] * 2},
            T0 + 10)]
    path = _write_mcap(tmp_path / "js.mcap", ev)
    out = _read(path, _cfg(wheels="/w"))
    np.testing.assert_allclose(out["travel"]["s_m"], [(0.1 * k + 0.3 * k) / 2 * 0.30 for k in range(5)], rtol=1e-12)
    assert out["valves"][["open_0", "open_1", "open_2", "open_3"]].to_numpy().tolist() == [[True, False, True, False]]


# --------------------------------------------------------------------------------------
# bindings that do not fit: one line naming log, role, topic, field and what was expected


@pytest.fixture(scope="module")
def mixed_log(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("bad")
    ev = [("/odom", ODOM, _odom(T0 + k * 100 * MS, 0.1 * k, 0.0), T0 + k * 100 * MS) for k in range(5)]
    ev += [("/sprayer/valves", "std_msgs/msg/UInt8MultiArray", _multiarray([1, 0, 1]), T0 + 50 * MS)]
    ev += [("/boom/raw", "std_msgs/msg/Float32", {"data": 2.0}, T0 + 60 * MS)]
    ev += [("/mask8", "std_msgs/msg/UInt8", {"data": 3}, T0 + 70 * MS)]
    return _write_mcap(tmp / "mixed.mcap", ev)


BAD = [
    ({"wheels": {"topic": "/nope"}}, "/nope", None, "no topic '/nope' in the log; topics in the log: "),
    ({"wheels": {"topic": "/odom", "type": TWIST, "field": "twist.linear.x"}}, "/odom", "twist.linear.x",
     f"the binding expects type {TWIST}, the log carries {ODOM}"),
    ({"wheels": {"topic": "/odom", "field": "twist.twist.linear.q", "quantity": "speed"}}, "/odom",
     "twist.twist.linear.q", "geometry_msgs/msg/Vector3 has no field 'q' (its fields: x, y, z)"),
    ({"wheels": {"topic": "/odom", "field": "pose.covariance[36]", "quantity": "speed"}}, "/odom",
     "pose.covariance[36]", "pose.covariance is float64[36]: no [36]"),
    ({"wheels": {"topic": "/odom", "field": "pose.pose", "quantity": "speed"}}, "/odom", "pose.pose",
     "is geometry_msgs/msg/Pose; expected a number (the speed)"),
    ({"wheels": {"topic": "/odom", "field": "twist.twist.linear.x", "quantity": "speed", "unit": "m"}}, "/odom",
     "twist.twist.linear.x", "unit 'm' does not fit; expected one of m/s, km/h"),
    ({"valves": {"topic": "/sprayer/valves", "encoding": "per_nozzle"}}, "/sprayer/valves", "data",
     "expected 4 valve states (one per nozzle of the pipeline's [rig].nozzle_x_m), got 3"),
    ({"pressure": {"topic": "/boom/raw", "type": "std_msgs/msg/Float32"}}, "/boom/raw", "data",
     "has no unit of its own and none is declared; expected unit = one of Pa, kPa, bar, psi"),
    ({"wheels": {"topic": "/boom/raw"}}, "/boom/raw", None, "no default travel adapter for std_msgs/msg/Float32 and no unit"),
    ({"pressure": {"topic": "/odom", "unit": "bar"}}, "/odom", None, "has no default field in nav_msgs/msg/Odometry"),
]


@pytest.mark.parametrize("topics, topic, field, expected", BAD)
def test_every_bad_binding_is_one_line_before_any_stage(mixed_log, tmp_path, topics, topic, field, expected):
    role = next(iter(topics))
    base = {"wheels": "/odom"}
    cfg = _cfg(**{**base, **topics})
    with open_log(mixed_log) as log, pytest.raises(FieldevalError) as exc:
        check_bindings(log, cfg.topics.to_dict(), cfg.rig.n_nozzles)
    line = _one_line(exc)
    assert str(mixed_log) in line and f"[topics].{role}" in line and topic in line and expected in line
    if field:
        assert f"field {field!r}" in line
    # through run_log: the same line, before any stage runs (no progress reported)
    stages: list[str] = []
    with pytest.raises(FieldevalError) as exc2:
        run_log(mixed_log, tmp_path / "out", pipeline=str(_pipeline_file(tmp_path / "p.toml", {**base, **topics})),
                progress=lambda s, what: stages.append(s))
    assert _one_line(exc2) == line and stages == []


def _pipeline_file(path: Path, topics: dict) -> Path:
    """zhou2021.toml with its [topics] replaced by ``topics`` (TOML written here)."""
    head, rest = ZHOU.read_text().split("[topics]\n", 1)
    tail = rest.split("[rig]\n", 1)[1]
    lines = "\n".join(f"{role} = {_toml(v)}" for role, v in topics.items())
    path.write_text(f"{head}[topics]\n{lines}\n\n[rig]\n{tail}")
    return path


def _toml(value) -> str:
    if isinstance(value, str):
        return f'"{value}"'
    return "{ " + ", ".join(f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {list(v)!r}".replace("'", '"')
                            for k, v in value.items()) + " }"


def test_more_bad_bindings(mixed_log):
    with open_log(mixed_log) as log:
        with pytest.raises(FieldevalError) as exc:
            resolve(log, {"topic": "/mask8", "encoding": "bitmask"}, "valves", n_nozzles=10)
        assert "topic /mask8 (std_msgs/msg/UInt8), field 'data': a uint8 holds 8 bits; expected at least 10" in _one_line(exc)
        with pytest.raises(FieldevalError) as exc:
            resolve(log, {"topics": ["/mask8", "/mask8"], "encoding": "per_topic"}, "valves", n_nozzles=4)
        assert "2 topics; expected 4, one per nozzle" in _one_line(exc)
        with pytest.raises(FieldevalError) as exc:
            resolve(log, {"topic": "/odom", "quantity": "wheel_angle"}, "wheels")
        assert "quantity 'wheel_angle' reads sensor_msgs/msg/JointState wheel joints" in _one_line(exc)
        assert resolve(log, "/sprayer/valves", "valves").adapter == "per_nozzle"
        assert resolve(log, "/mask8", "valves", n_nozzles=4).adapter == "bitmask"


def test_a_binding_enters_the_read_stage_cache_key():
    from fieldeval.pipeline import stage_key
    from fieldeval.stages import STAGES

    s = next(s for s in STAGES if s.name == "read")
    keys = {stage_key(s, _cfg(wheels=w), {"log": "x"}) for w in
            ("/odom", {"topic": "/odom"}, {"topic": "/odom", "quantity": "speed"},
             {"topic": "/odom", "quantity": "speed", "unit": "km/h"})}
    assert len(keys) == 4


BOOM_STATE_MSG = "std_msgs/Header header\nfloat32 pressure_kpa\nuint16 valve_bits\n"


def test_mcap_custom_type_known_only_from_its_schema(tmp_path):
    """An MCAP channel whose custom acme_msgs/msg/BoomState exists only as the log's ros2msg
    schema: pressure in kPa and a uint16 bitmask from fields of the one message."""
    custom = "acme_msgs/msg/BoomState"
    text = BOOM_STATE_MSG + "=" * 80 + "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n" + \
        "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
    kpa, bits = [250.0, 312.5, 0.0], [0b0011, 0b1001, 0]
    path = tmp_path / "acme.mcap"
    with McapLogWriter(path) as w:
        w._schemas[custom] = w._writer.register_msgdef(custom, text)
        for k in range(5):
            w.write("/odom", ODOM, _odom(T0 + k * 100 * MS, 0.1 * k, 0.0), T0 + k * 100 * MS)
        for k, (p, b) in enumerate(zip(kpa, bits)):
            w.write("/boom/state", custom, {"header": header(T0 + k * 100 * MS + 5), "pressure_kpa": p, "valve_bits": b},
                    T0 + k * 100 * MS + 9)
    cfg = _cfg(wheels="/odom", pressure={"topic": "/boom/state", "field": "pressure_kpa", "unit": "kPa"},
               valves={"topic": "/boom/state", "field": "valve_bits", "encoding": "bitmask"})
    out = _read(path, cfg)
    assert out["pressure"]["t_ns"].tolist() == [T0 + k * 100 * MS + 5 for k in range(3)]
    assert out["pressure"]["pressure_pa"].tolist() == [p * 1000.0 for p in kpa]
    assert out["valves"][[f"open_{i}" for i in range(4)]].to_numpy().astype(int).tolist() == \
        [[(b >> i) & 1 for i in range(4)] for b in bits]
    with open_log(path) as log, pytest.raises(FieldevalError) as exc:
        resolve(log, {"topic": "/boom/state", "field": "pressure_psi", "unit": "psi"}, "pressure")
    assert "field 'pressure_psi': acme_msgs/msg/BoomState has no field 'pressure_psi'" in _one_line(exc)


def test_a_schema_that_leaves_out_a_standard_type_gets_it_from_the_store():
    """MCAP's ros2msg schemas carry every type they use; one that only names a standard type
    (std_msgs/Header here) still resolves it, from rosbags' store, and its own types win."""
    from mcap.records import Schema

    from fieldeval.logs.msgdefs import schema_field_definitions

    text = b"std_msgs/Header header\nfloat64 x\n" + b"=" * 80 + b"\nMSG: std_msgs/ColorRGBA\nfloat32 r\n"
    typestore.cache_clear()
    defs = schema_field_definitions(Schema(id=1, name="pkg/msg/Foo", encoding="ros2msg", data=text), "test")
    assert [name for name, _ in defs["pkg/msg/Foo"][1]] == ["header", "x"]
    assert typestore.cache_info().currsize == 0                               # the store is built only when needed
    assert "std_msgs/msg/Header" in defs and [n for n, _ in defs["std_msgs/msg/Header"][1]] == ["stamp", "frame_id"]
    assert [n for n, _ in defs["std_msgs/msg/ColorRGBA"][1]] == ["r"]          # the schema's, not the store's r, g, b, a
    assert "pkg/msg/Missing" not in defs
