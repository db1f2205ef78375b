"""Every signal checked at the read stage (fieldeval issue 10, item 3): bad samples are dropped
and counted per topic and reason (``read.signal_checks``, metrics ``data_quality.signal_checks``),
or, where dropping cannot save the signal, the run stops with one line.

Truth: the tiny logs' tables come from logfactory (computed from the written values, not
through fieldeval's readers); hostile logs are the same messages plus or with mutated bad
samples, so the expected table is the clean one without them. End to end, a hostile copy of
zhou2021_E1 (bad samples inserted message by message) must give the same metrics as E1.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
import struct
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from logfactory import ALL_ROLES, Event, make_tiny_log, write_mcap

from fieldeval.config import load_pipeline
from fieldeval.errors import FieldevalError
from fieldeval.frames import workers
from fieldeval.logs import images
from fieldeval.logs.reader import open_log
from fieldeval.logs.roles import DEFAULT_TOPICS
from fieldeval.logs.signals import increasing_run
from fieldeval.logs.writer import header
from fieldeval.run import run_log
from fieldeval.stages.camera import camera
from fieldeval.stages.detect import detect
from fieldeval.stages.read import read

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ROOT / "sample_logs"
NS = 1_000_000_000
YEAR_NS = 365 * 86400 * NS
CFG = load_pipeline(ROOT / "pipelines" / "zhou2021.toml")
WHEELS, PRESSURE, VALVES, POSE, PUMP, FRAMES = (DEFAULT_TOPICS[r] for r in
                                                ("wheels", "pressure", "valves", "gt_pose", "pump", "frames"))


# --------------------------------------------------------------------------------------
# the monotonic filter against a brute-force search


def _brute_force_run(t: list[int]) -> np.ndarray:
    """Longest strictly increasing subsequence, lexicographically smallest indices, by
    trying every index subset (largest first)."""
    n = len(t)
    for size in range(n, 0, -1):
        for idx in itertools.combinations(range(n), size):   # lexicographic order
            if all(t[a] < t[b] for a, b in zip(idx, idx[1:])):
                mask = np.zeros(n, bool)
                mask[list(idx)] = True
                return mask
    return np.zeros(n, bool)


def test_increasing_run_equals_brute_force():
    rng = np.random.default_rng(7)
    for _ in range(400):
        n = int(rng.integers(0, 10))
        t = rng.integers(0, 6, n).astype(np.int64)
        assert increasing_run(t).tolist() == _brute_force_run(t.tolist()).tolist(), t


def test_increasing_run_on_jumps():
    # a jump back: the samples after it that are earlier than the last kept stamp go
    t = np.array(list(range(10)) + list(range(5, 21)))
    assert np.flatnonzero(~increasing_run(t)).tolist() == [10, 11, 12, 13, 14]
    # a single stamp ahead loses only itself, not the samples after it
    t = np.array([0, 1, 2, 50, 3, 4, 5, 6])
    assert np.flatnonzero(~increasing_run(t)).tolist() == [3]
    # repeats keep the first
    assert increasing_run(np.array([0, 1, 1, 1, 2])).tolist() == [True, True, False, False, True]


# --------------------------------------------------------------------------------------
# tiny logs: exact tables and counts


def _of(tiny, topic: str) -> list[Event]:
    return [e for e in tiny.events if e.topic == topic]


def _stamp_of(e: Event) -> int:
    s = e.msg["header"]["stamp"]
    return s["sec"] * NS + s["nanosec"]


def _restamp(e: Event, t_ns: int) -> None:
    e.msg["header"] = header(t_ns, e.msg["header"]["frame_id"])


def _insert(tiny, e: Event) -> None:
    tiny.events.append(e)
    tiny.events.sort(key=lambda x: x.log_time_ns)      # stable: an insert at the same time goes last


def _copy(e: Event, dt_log_ns: int = 1) -> Event:
    return Event(e.topic, e.msgtype, copy.deepcopy(e.msg), e.log_time_ns + dt_log_ns)


def _read(tiny, path: Path, cfg: dict = CFG) -> dict:
    write_mcap(path, tiny)
    with open_log(path) as log:
        return read.func(log, cfg)


def _camera(tiny, path: Path) -> dict:
    write_mcap(path, tiny)
    with open_log(path) as log:
        return camera.func(log, CFG)


def _without(df: pd.DataFrame, rows) -> pd.DataFrame:
    return df.drop(index=list(rows)).reset_index(drop=True)


def _travel(wheels: pd.DataFrame) -> pd.DataFrame:
    """The read stage's travel for written wheel angles (docs/conventions.md, odometry frame):
    (mean of left and right - its first value) x [rig].wheel_radius_m."""
    angle = (wheels["left_rad"].to_numpy() + wheels["right_rad"].to_numpy()) / 2
    return pd.DataFrame({"t_ns": wheels["t_ns"].to_numpy(np.int64), "s_m": (angle - angle[0]) * CFG.rig.wheel_radius_m})


def test_clean_tiny_log_drops_nothing(tmp_path):
    tiny = make_tiny_log(20)
    out = _read(tiny, tmp_path / "t.mcap")
    assert out["signal_checks"] == {}
    for role in ("pressure", "pump", "valves", "gt_pose"):
        pd.testing.assert_frame_equal(out[role], tiny.tables[role])
    pd.testing.assert_frame_equal(out["travel"], _travel(tiny.tables["wheels"]))


def test_wheel_stamp_back_one_second_epoch_zero_and_nan(tmp_path):
    tiny = make_tiny_log(20)
    truth = tiny.tables["wheels"]
    ev = _of(tiny, WHEELS)
    _restamp(ev[40], _stamp_of(ev[40]) - NS)            # jumps back 1 s
    _restamp(ev[60], 0)                                 # epoch 0
    ev[70].msg["position"][ev[70].msg["name"].index("wheel_left_joint")] = math.nan
    ahead = _copy(ev[80])
    _restamp(ahead, _stamp_of(ev[80]) + 5 * NS)         # 5 s ahead, inside the log span's tolerance
    _insert(tiny, ahead)
    out = _read(tiny, tmp_path / "w.mcap")
    assert out["signal_checks"] == {WHEELS: {"non_finite": 1, "stamp_jumped_ahead": 1,
                                             "stamp_outside_log": 1, "stamp_went_back": 1}}
    pd.testing.assert_frame_equal(out["travel"], _travel(_without(truth, [40, 60, 70])))


def test_sixty_repeated_wheel_stamps_keep_the_first(tmp_path):
    tiny = make_tiny_log(20)
    ev = _of(tiny, WHEELS)
    for e in ev[21:81]:
        _restamp(e, _stamp_of(ev[20]))
    out = _read(tiny, tmp_path / "r.mcap")
    assert out["signal_checks"] == {WHEELS: {"stamp_repeated": 60}}
    pd.testing.assert_frame_equal(out["travel"], _travel(_without(tiny.tables["wheels"], range(21, 81))))


def test_wheel_clock_jumping_back_for_good(tmp_path):
    """From sample k on every stamp is 1 s early (50 samples at 50 Hz): the 50 after the jump
    that are not later than the last kept stamp are dropped, the rest kept as stamped."""
    tiny = make_tiny_log(40)
    truth = tiny.tables["wheels"].copy()
    k = 100
    for e in _of(tiny, WHEELS)[k:]:
        _restamp(e, _stamp_of(e) - NS)
    out = _read(tiny, tmp_path / "j.mcap")
    assert out["signal_checks"] == {WHEELS: {"stamp_repeated": 1, "stamp_went_back": 49}}
    truth.loc[k:, "t_ns"] -= NS
    pd.testing.assert_frame_equal(out["travel"], _travel(_without(truth, range(k, k + 50))))


def test_bad_pressure_samples_are_dropped_and_counted(tmp_path):
    tiny = make_tiny_log(20)
    ev = _of(tiny, PRESSURE)
    for i, value in zip((10, 20, 30, 40, 50), (math.nan, math.inf, -math.inf, 5.0e7, -2.0e5)):
        bad = _copy(ev[i])
        bad.msg["fluid_pressure"] = value
        _insert(tiny, bad)
    for i, shift in ((60, YEAR_NS), (70, -YEAR_NS)):
        bad = _copy(ev[i])
        _restamp(bad, _stamp_of(ev[i]) + shift)
        _insert(tiny, bad)
    out = _read(tiny, tmp_path / "p.mcap")
    assert out["signal_checks"] == {PRESSURE: {"non_finite": 3, "out_of_range": 2, "stamp_outside_log": 2}}
    pd.testing.assert_frame_equal(out["pressure"], tiny.tables["pressure"])


def test_bad_pump_pose_and_valve_samples_are_dropped(tmp_path):
    tiny = make_tiny_log(20)
    for i, value in ((5, math.nan), (6, 300.0), (7, -1.0)):
        bad = _copy(_of(tiny, PUMP)[i])
        bad.msg["data"] = value
        _insert(tiny, bad)
    pose = _copy(_of(tiny, POSE)[30])
    pose.msg["pose"]["position"]["y"] = math.nan
    _insert(tiny, pose)
    valve = _copy(_of(tiny, VALVES)[3])
    _restamp(valve, _stamp_of(valve) + YEAR_NS)
    _insert(tiny, valve)
    out = _read(tiny, tmp_path / "o.mcap")
    assert out["signal_checks"] == {PUMP: {"non_finite": 1, "out_of_range": 2}, POSE: {"non_finite": 1},
                                    VALVES: {"stamp_outside_log": 1}}
    for role in ("pump", "gt_pose", "valves"):
        pd.testing.assert_frame_equal(out[role], tiny.tables[role])
    clean = _read(make_tiny_log(20), tmp_path / "clean.mcap")
    pd.testing.assert_frame_equal(out["recorded_intervals"], clean["recorded_intervals"])


def _one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


def test_all_wheel_positions_nan_is_one_line(tmp_path):
    tiny = make_tiny_log(10)
    ev = _of(tiny, WHEELS)
    for e in ev[1:]:
        e.msg["position"] = [math.nan] * len(e.msg["position"])
    path = tmp_path / "n.mcap"
    with pytest.raises(FieldevalError) as exc:
        _read(tiny, path)
    line = _one_line(exc)
    assert str(path) in line and WHEELS in line and f"at log time {ev[1].log_time_ns}" in line
    assert "only 1 of 50 wheel samples usable, need at least 2" in line and "49 non finite" in line


def test_every_pressure_sample_nan_is_one_line(tmp_path):
    tiny = make_tiny_log(10)
    ev = _of(tiny, PRESSURE)
    for e in ev:
        e.msg["fluid_pressure"] = math.nan
    with pytest.raises(FieldevalError) as exc:
        _read(tiny, tmp_path / "p.mcap")
    line = _one_line(exc)
    assert PRESSURE in line and f"at log time {ev[0].log_time_ns}" in line and "only 0 of 100" in line


def test_stamps_from_another_clock_say_so(tmp_path):
    tiny = make_tiny_log(10)
    for e in _of(tiny, WHEELS):
        _restamp(e, _stamp_of(e) - tiny.start_ns + 5 * NS)      # simulation time: 5 s, 5.02 s, ...
    with pytest.raises(FieldevalError, match="another clock than the recorder's"):
        _read(tiny, tmp_path / "s.mcap")


@pytest.mark.parametrize("n_states", [3, 6])
def test_valve_state_count_must_match_the_pipeline(tmp_path, n_states):
    tiny = make_tiny_log(10)
    ev = _of(tiny, VALVES)
    for e in ev:
        e.msg["open"] = (e.msg["open"] + [False] * 6)[:n_states]
    with pytest.raises(FieldevalError) as exc:
        _read(tiny, tmp_path / "v.mcap")
    line = _one_line(exc)
    assert VALVES in line and f"at log time {ev[0].log_time_ns}" in line
    assert f"expected 4 valve states (one per nozzle of the pipeline's [rig].nozzle_x_m), got {n_states}" in line


def test_three_nozzle_pipeline_on_a_four_valve_log(tmp_path):
    cfg = dataclasses.replace(CFG, rig=dataclasses.replace(CFG.rig, nozzle_x_m=(-0.25, 0.0, 0.25)))
    with pytest.raises(FieldevalError, match="expected 3 valve states .* got 4"):
        _read(make_tiny_log(10), tmp_path / "v.mcap", cfg)


@pytest.mark.parametrize("index, value, expect", [
    (4, math.nan, "fy = nan, expected a finite focal length > 0 px"),
    (0, 0.0, "fx = 0.0, expected a finite focal length > 0 px"),
    (0, -80.0, "fx = -80.0"),
    (2, math.inf, "cx = inf, expected a finite principal point"),
])
def test_unusable_camera_info_is_one_line(tmp_path, index, value, expect):
    tiny = make_tiny_log(5)
    e = _of(tiny, DEFAULT_TOPICS["camera_info"])[0]
    e.msg["k"][index] = value
    with pytest.raises(FieldevalError) as exc:
        _camera(tiny, tmp_path / "c.mcap")
    line = _one_line(exc)
    assert DEFAULT_TOPICS["camera_info"] in line and f"at log time {e.log_time_ns}" in line and expect in line


def test_camera_info_without_an_image_size(tmp_path):
    tiny = make_tiny_log(5)
    _of(tiny, DEFAULT_TOPICS["camera_info"])[0].msg["width"] = 0
    with pytest.raises(FieldevalError, match="width = 0, expected an image size > 0 px"):
        _camera(tiny, tmp_path / "c.mcap")


def test_swapped_frame_stamps(tmp_path):
    tiny = make_tiny_log(20)
    ev = _of(tiny, FRAMES)
    a, b = _stamp_of(ev[5]), _stamp_of(ev[6])
    _restamp(ev[5], b)
    _restamp(ev[6], a)
    out = _read(tiny, tmp_path / "f.mcap")
    assert out["signal_checks"] == {}                  # the frames' stamps are detect's
    with open_log(tmp_path / "f.mcap") as log:
        assert images.frame_stamp_problems(log) == {6: "stamp_went_back"}
        frames = list(images.iter_frames(log, check_stamps=True))
        assert [f.index for f in frames if f.stamp_problem] == [6]
        assert all(f.stamp_problem is None for f in images.iter_frames(log))   # off by default
        # detect checks the stamps after its one pass: the frame is skipped all the same
        cam = camera.func(log, CFG)
        det = detect.func(cam, log, CFG)
    frames = det["frames"].set_index("frame_index")
    assert frames.loc[6, "status"] == "stamp_went_back" and frames.loc[6, "n_detections"] == 0
    assert (frames.loc[6, "width_px"], frames.loc[6, "height_px"]) == (0, 0)
    assert 6 not in set(det["detections"]["frame_index"]) and (frames.drop(index=6)["status"] == "ok").all()
    assert frames["n_detections"].sum() == len(det["detections"]) > 0
    assert det["signal_checks"] == {FRAMES: {"stamp_went_back": 1}}


def test_sample_logs_drop_nothing():
    for path in sorted(SAMPLES.glob("*.mcap")):
        with open_log(path) as log:
            name = log.metadata()["fieldeval"]["pipeline"]
            out = read.func(log, load_pipeline(ROOT / "pipelines" / name))
        assert out["signal_checks"] == {}, path.name


# --------------------------------------------------------------------------------------
# end to end: a hostile copy of zhou2021_E1


def _cdr_stamp(data: bytes, t_ns: int) -> bytes:
    """A little-endian CDR message with header.stamp replaced (it follows the 4-byte encapsulation)."""
    assert data[:2] == b"\x00\x01"
    buf = bytearray(data)
    struct.pack_into("<iI", buf, 4, t_ns // NS, t_ns % NS)
    return bytes(buf)


def _cdr_stamp_of(data: bytes) -> int:
    sec, nsec = struct.unpack_from("<iI", data, 4)
    return sec * NS + nsec


def _after_header_f64(data: bytes) -> int:
    """Offset of the first float64 after a std_msgs/Header (FluidPressure.fluid_pressure,
    PoseStamped.pose.position.x): past the frame_id string, aligned to 8 from the CDR origin."""
    (n,) = struct.unpack_from("<I", data, 12)
    o = 16 + n
    return 4 + ((o - 4 + 7) & ~7)


def _cdr_f64(data: bytes, offset: int, value: float) -> bytes:
    buf = bytearray(data)
    struct.pack_into("<d", buf, offset, value)
    return bytes(buf)


def rewrite_mcap(src: Path, dst: Path, extra) -> None:
    """``src`` copied message by message with the mcap library, plus ``extra(messages)`` =
    further ``(topic, log_time_ns, data)`` built from the list of ``(topic, log_time_ns, data)``."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as f:
        reader = make_reader(f)
        head = reader.get_header()
        msgs, channels, schemas = [], {}, {}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            schemas[schema.id] = schema
            channels[channel.topic] = channel
            msgs.append((channel.topic, message.log_time, bytes(message.data)))
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
    msgs += extra(msgs)
    msgs.sort(key=lambda m: m[1])
    with open(dst, "wb") as g:
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start(profile=head.profile, library=head.library)
        sid = {k: w.register_schema(s.name, s.encoding, s.data) for k, s in sorted(schemas.items())}
        cid = {t: w.register_channel(t, c.message_encoding, sid[c.schema_id], dict(c.metadata))
               for t, c in sorted(channels.items())}
        for topic, t, data in msgs:
            w.add_message(cid[topic], log_time=t, data=data, publish_time=t)
        for name, meta in metadata:
            w.add_metadata(name, meta)
        w.finish()


def _hostile_extras(msgs):
    by = {}
    for topic, t, data in msgs:
        by.setdefault(topic, []).append((t, data))
    out = []
    t, d = by[WHEELS][300]
    out.append((WHEELS, t + 1, _cdr_stamp(d, _cdr_stamp_of(d) - NS)))              # 1 s back
    t, d = by[WHEELS][500]
    out += [(WHEELS, t + 1 + k, d) for k in range(60)]                              # 60 repeats
    t, d = by[WHEELS][700]
    out.append((WHEELS, t + 1, _cdr_stamp(d, 0)))                                   # epoch 0
    for i, value in ((1000, math.nan), (1500, math.inf), (2000, -5.0e5)):
        t, d = by[PRESSURE][i]
        out.append((PRESSURE, t + 1, _cdr_f64(d, _after_header_f64(d), value)))
    t, d = by[PRESSURE][2500]
    out.append((PRESSURE, t + 1, _cdr_stamp(d, _cdr_stamp_of(d) + YEAR_NS)))        # a year ahead
    t, d = by[VALVES][50]
    out.append((VALVES, t + 1, _cdr_stamp(d, _cdr_stamp_of(d) + YEAR_NS)))
    t, d = by[POSE][900]
    out.append((POSE, t + 1, _cdr_f64(d, _after_header_f64(d) + 8, math.nan)))      # position.y
    return out


HOSTILE_CHECKS = {
    WHEELS: {"stamp_outside_log": 1, "stamp_repeated": 60, "stamp_went_back": 1},
    PRESSURE: {"non_finite": 2, "out_of_range": 1, "stamp_outside_log": 1},
    VALVES: {"stamp_outside_log": 1},
    POSE: {"non_finite": 1},
}


@pytest.fixture(scope="module")
def e1_pair(tmp_path_factory):
    from fieldeval.run import run_log

    d = tmp_path_factory.mktemp("hostile")
    bad = d / "zhou2021_E1_hostile.mcap"
    rewrite_mcap(SAMPLES / "zhou2021_E1.mcap", bad, _hostile_extras)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")                   # a clean log: no warning line
        clean = run_log(SAMPLES / "zhou2021_E1.mcap", d / "clean").metrics
    # one line, each topic's drops with their reasons (HOSTILE_CHECKS below)
    with pytest.warns(UserWarning, match=rf"{PRESSURE}: 4 samples dropped \(2 non_finite, 1 out_of_range, "
                                         rf"1 stamp_outside_log\); .*{WHEELS}: 62 samples dropped .*data_quality"):
        bad = run_log(bad, d / "bad").metrics
    return clean, bad


def test_hostile_e1_gives_the_metrics_of_e1(e1_pair):
    clean, bad = e1_pair
    assert clean["data_quality"]["signal_checks"] == {}
    assert bad["data_quality"]["signal_checks"] == HOSTILE_CHECKS
    skip = {"log", "performance", "data_quality"}
    assert {k: v for k, v in bad.items() if k not in skip} == {k: v for k, v in clean.items() if k not in skip}
    assert bad["chemical"] == clean["chemical"]


# --------------------------------------------------------------------------------------
# allocations sized by a time span are bounded


def test_replay_grids_are_bounded_whatever_the_stamps():
    """A stamp a year ahead that reaches the hydraulics directly (not through the readers)
    is one line, not an allocation of gigabytes."""
    from fieldeval.hydraulics import boom, replay

    t0 = 1_700_000_000 * NS
    pressure = pd.DataFrame({"t_ns": np.r_[t0 + np.arange(20) * 1_000_000, t0 + YEAR_NS],
                             "pressure_pa": np.full(21, 3.0e5)})
    with pytest.raises(FieldevalError, match="more than the 10000000 a replay grid may have"):
        replay.evaluate_pressure(pressure, None, 3.0e5)
    valves = pd.DataFrame({"t_ns": [t0, t0 + YEAR_NS], "open_0": [True, False]})
    params = boom.params_for_rig(1, 0.8, 3.0e5)
    with pytest.raises(FieldevalError, match=r"resimulate: 3.1536e\+07 s at steps of 0.001 s"):
        replay.resimulate(valves, "cascaded", 3.0e5, params)
    with pytest.raises(FieldevalError, match="dt_s must be a positive number"):
        replay.resimulate(valves, "cascaded", 3.0e5, params, dt_s=float("nan"))


def test_camera_stage_without_camera_info_and_the_run_says_so_in_one_line(tmp_path):
    """No CameraInfo topic: the camera stage gives nothing, and a run whose pipeline sets no
    [rig].camera_matrix stops with one line naming both ways to give the intrinsics."""
    roles = [r for r in ALL_ROLES if r != "camera_info"]
    path = tmp_path / "no_info.mcap"
    write_mcap(path, make_tiny_log(5, roles=roles))
    with open_log(path) as log:
        assert camera.func(log, CFG) == {}
    with pytest.raises(FieldevalError) as exc:
        run_log(path, tmp_path / "out")
    line = _one_line(exc)
    assert "no camera intrinsics" in line and "[topics].camera_info" in line and "[rig].camera_matrix" in line


@pytest.mark.parametrize("jobs", [1, 2])
def test_unusable_stamps_on_the_first_and_last_frame_are_skipped_after_the_pass(tmp_path, jobs):
    """The first frame stamped an hour ahead (outside the log), the last one repeating the
    stamp before it: detect, which checks the stamps after its one pass (with -j 2 in frame
    workers too), skips exactly the frames that the separate header pass names."""
    tiny = make_tiny_log(12)
    ev = _of(tiny, FRAMES)
    _restamp(ev[0], _stamp_of(ev[0]) + 3600 * NS)
    _restamp(ev[-1], _stamp_of(ev[-2]))
    path = tmp_path / "edges.mcap"
    write_mcap(path, tiny)
    with open_log(path) as log, workers.frame_workers(jobs):
        expected = images.frame_stamp_problems(log)
        det = detect.func(camera.func(log, CFG), log, CFG)
    last = len(ev) - 1
    assert expected == {0: "stamp_outside_log", last: "stamp_repeated"}
    frames = det["frames"].set_index("frame_index")
    for k, reason in expected.items():
        assert frames.loc[k, "status"] == reason and frames.loc[k, "n_detections"] == 0
        assert k not in set(det["detections"]["frame_index"])
    assert (frames.drop(index=list(expected))["status"] == "ok").all()
    assert det["signal_checks"] == {FRAMES: {"stamp_outside_log": 1, "stamp_repeated": 1}}
    assert len(det["detections"]) > 0
    assert_detections_are_the_frames_boxes(path, det, CFG, skipped=set(expected))


def assert_detections_are_the_frames_boxes(path, det: dict, cfg, skipped: set) -> None:
    """The stage's detections table holds, frame after frame, the boxes that FrameDetector
    gives each frame on its own (none for a skipped one), with that frame's index and stamp."""
    from fieldeval.frames.detector import FrameDetector

    dets = det["detections"]
    assert {c: str(t) for c, t in dets.dtypes.items()} == detect.outputs["detections"].columns
    with open_log(path) as log:
        body = FrameDetector(cfg, camera.func(log, cfg).get("camera_info"))
        want = [(f.index, f.stamp_ns, np.zeros((0, 5)) if f.index in skipped else body(f)[1])
                for f in images.iter_frames(log, cfg.topics.frames)]
    rows = [(k, stamp, *b) for k, stamp, boxes in want for b in boxes.tolist()]
    got = list(dets.itertuples(index=False, name=None))
    assert got == rows
    assert det["frames"]["n_detections"].tolist() == [len(b) for _, _, b in want]


def test_frames_without_boxes_give_an_empty_typed_detections_table(tmp_path):
    """No frame gives a box (the area threshold above any plant): the detections table is
    empty with its declared dtypes, and every frame has n_detections 0."""
    path = tmp_path / "no_boxes.mcap"
    write_mcap(path, make_tiny_log(8))
    cfg = load_pipeline(ROOT / "pipelines" / "zhou2021.toml", {"detect.min_area_px": 10 ** 9})
    with open_log(path) as log:
        det = detect.func(camera.func(log, cfg), log, cfg)
    assert len(det["detections"]) == 0 and (det["frames"]["n_detections"] == 0).all()
    assert_detections_are_the_frames_boxes(path, det, cfg, skipped=set())
