"""fieldeval.sim: the simulated logs against independent truth.

Truth used here: the pinhole projection of geometry.py under the *nominal* pose (vibration
bounded by the scenario's peak amplitudes), the conventions' spray physics recomputed by
hand from the recorded commands and the GT boom pose, Zhou's delay/action derivation
worked out by hand for the E1 numbers, the pump law solved by hand for the hydraulics
equilibrium, the rendered pixels themselves (ExG) and byte-for-byte determinism.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from numeric import log_differences

import fieldeval
from fieldeval.commands import sim as sim_cli
from fieldeval.errors import FieldevalError
from fieldeval.geometry import camera_rotation, ground_to_pixel, intrinsic_matrix
from fieldeval.sim import SCENARIOS, simulate
from fieldeval.sim.onboard import detect

REPO = Path(fieldeval.__file__).resolve().parent.parent
T0_NS = 1_700_000_000 * 10**9


def _pipeline(name: str) -> dict:
    with open(REPO / "pipelines" / SCENARIOS[name].pipeline, "rb") as f:
        return tomllib.load(f)


def _read(path: Path) -> dict:
    """Every message decoded, per topic: list of (log_time_ns, msg); plus schemas and metadata."""
    topics: dict = collections.defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        types = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        for _schema, channel, message, msg in reader.iter_decoded_messages(log_time_order=True):
            topics[channel.topic].append((message.log_time, msg))
    return {"topics": topics, "types": types, "meta": meta, "path": path}


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _gt(log: dict, topic: str) -> dict:
    return json.loads(log["topics"][topic][0][1].data)


def _pose(log: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rows = [(_stamp(m), m.pose.position.y, m.pose.position.z) for _, m in log["topics"]["/ground_truth/boom_pose"]]
    a = np.array(rows, dtype=float)
    return (a[:, 0] - T0_NS) / 1e9, a[:, 1], a[:, 2]


def _commands(log: dict) -> list[tuple[float, list[bool]]]:
    return [((_stamp(m) - T0_NS) / 1e9, list(m.open)) for _, m in log["topics"]["/valves/command"]]


def _pairs(cmds: list[tuple[float, list[bool]]], nozzle: int) -> list[tuple[float, float]]:
    out, since = [], None
    for t, st in cmds:
        if st[nozzle] and since is None:
            since = t
        elif not st[nozzle] and since is not None:
            out.append((since, t))
            since = None
    return out


def _frames(log: dict, every: int = 1):
    imgs = log["topics"]["/camera/image/compressed"]
    boxes = log["topics"]["/ground_truth/boxes"]
    for k in range(0, len(imgs), every):
        img = cv2.imdecode(np.frombuffer(imgs[k][1].data, np.uint8), cv2.IMREAD_COLOR)
        yield k, img, json.loads(boxes[k][1].data)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    out = {}
    for name, lf in (("zhou2021_E1", 0.3), ("zhou2021_E3", 0.4), ("nasir2023_tobacco", 0.3)):
        summary = simulate(name, d / f"{name}.mcap", length_factor=lf)
        out[name] = {**_read(d / f"{name}.mcap"), "summary": summary}
    return out


# ---------------------------------------------------------------- errors and CLI

def test_unknown_scenario_lists_known_ones(tmp_path):
    with pytest.raises(FieldevalError) as exc:
        simulate("zhou2021_E9", tmp_path / "x.mcap")
    for name in SCENARIOS:
        assert name in str(exc.value)
    assert not (tmp_path / "x.mcap").exists()


def test_bad_length_factor(tmp_path):
    with pytest.raises(FieldevalError, match="length_factor"):
        simulate("zhou2021_E1", tmp_path / "x.mcap", length_factor=0.0)


def test_cli_list_and_simulate(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    sim_cli.add_subcommands(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["simulate", "--list"])
    assert args.func(args) == 0
    listed = capsys.readouterr().out.splitlines()
    from fieldeval.sim import table4_bench, valve_bench

    benches = [valve_bench.BENCH_SCENARIO, table4_bench.BENCH_SCENARIO]
    assert sorted(line.split()[0] for line in listed) == sorted([*SCENARIOS, *benches])
    out = tmp_path / "cli.mcap"
    args = parser.parse_args(["simulate", "--scenario", "zhou2021_E2", "--out", str(out), "--length-factor", "0.1",
                              "--seed", "5"])
    assert args.func(args) == 0
    assert out.is_file() and not Path(str(out) + ".tmp").exists()
    assert _read(out)["meta"]["fieldeval"]["seed"] == "5"
    with pytest.raises(FieldevalError, match="--out"):
        args = parser.parse_args(["simulate", "--scenario", "zhou2021_E2"])
        args.func(args)


# ---------------------------------------------------------------- log structure

EXPECTED_TYPES = {
    "/camera/image/compressed": "sensor_msgs/msg/CompressedImage",
    "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
    "/wheel/joint_states": "sensor_msgs/msg/JointState",
    "/boom/pressure": "sensor_msgs/msg/FluidPressure",
    "/pump/command": "std_msgs/msg/Float32",
    "/valves/command": "fieldeval_msgs/msg/ValveCommand",
    "/ground_truth/plants": "std_msgs/msg/String",
    "/ground_truth/boxes": "std_msgs/msg/String",
    "/ground_truth/boom_pose": "geometry_msgs/msg/PoseStamped",
    "/ground_truth/stains": "std_msgs/msg/String",
}


@pytest.mark.parametrize("name", ["zhou2021_E1", "nasir2023_tobacco"])
def test_log_structure(logs, name):
    log = logs[name]
    t = log["topics"]
    assert log["types"] == EXPECTED_TYPES
    meta = log["meta"]["fieldeval"]
    assert meta["pipeline"] == SCENARIOS[name].pipeline and meta["scenario"] == name
    assert meta["seed"] == str(SCENARIOS[name].seed) and meta["fieldeval_version"] == fieldeval.__version__
    # sample rates from the header stamps
    for topic, hz in (("/boom/pressure", 200), ("/wheel/joint_states", 50), ("/ground_truth/boom_pose", 100)):
        st = np.array([_stamp(m) for _, m in t[topic]])
        assert np.allclose(np.diff(st), 1e9 / hz)
        assert st[0] == T0_NS
    pump_t = np.array([lt for lt, _ in t["/pump/command"]])
    assert np.allclose(np.diff(pump_t), 1e9 / 50)
    # every topic in log-time order, header stamp never after the log time
    for topic, msgs in t.items():
        lts = [lt for lt, _ in msgs]
        assert lts == sorted(lts), topic
        if hasattr(msgs[0][1], "header"):
            assert all(_stamp(m) <= lt < _stamp(m) + 20_000_000 for lt, m in msgs), topic
    # one GT box list per frame, same log time, stamped with the frame's capture time
    frames, boxes = t["/camera/image/compressed"], t["/ground_truth/boxes"]
    assert len(frames) == len(boxes) == log["summary"]["n_frames"]
    assert _stamp(frames[0][1]) == T0_NS
    for (lf, f), (lb, b) in zip(frames, boxes):
        assert lf == lb and json.loads(b.data)["frame_stamp_ns"] == _stamp(f)
        assert f.format == "jpeg" and f.header.frame_id == "camera"
    # camera info: the scenario's intrinsics, zero plumb-bob distortion
    cam = SCENARIOS[name].camera
    info = t["/camera/camera_info"]
    assert len(info) >= math.floor(log["summary"]["duration_s"])
    k = info[0][1].k
    assert list(k) == [cam.fx_px, 0, cam.cx_px, 0, cam.fy_px, cam.cy_px, 0, 0, 1]
    assert info[0][1].distortion_model == "plumb_bob" and list(info[0][1].d) == [0.0] * 5
    assert (info[0][1].width, info[0][1].height) == (cam.width_px, cam.height_px)
    # valve commands: an all-closed start, then only changes
    n_noz = len(_pipeline(name)["rig"]["nozzle_x_m"])
    cmds = _commands(log)
    assert cmds[0] == (0.0, [False] * n_noz)
    assert all(len(s) == n_noz for _, s in cmds)
    assert all(a[1] != b[1] for a, b in zip(cmds, cmds[1:]))
    # single messages at the start and the end
    assert len(t["/ground_truth/plants"]) == 1 and len(t["/ground_truth/stains"]) == 1
    assert t["/ground_truth/stains"][0][0] >= max(lt for msgs in t.values() for lt, _ in msgs)


@pytest.mark.parametrize("name", ["zhou2021_E1", "zhou2021_E3", "nasir2023_tobacco"])
def test_ground_truth_json(logs, name):
    log = logs[name]
    rig = _pipeline(name)["rig"]
    nozzles = np.array(rig["nozzle_x_m"])
    plants = _gt(log, "/ground_truth/plants")
    assert plants["schema"] == "fieldeval/ground_truth_plants/1"
    ids = [p["id"] for p in plants["plants"]]
    assert ids == list(range(len(ids))) and len(ids) == log["summary"]["n_plants"]
    for p in plants["plants"]:
        assert p["x_min_m"] < p["x_max_m"] and p["y_min_m"] < p["y_max_m"]
        assert p["row"] == int(np.argmin(np.abs(nozzles - 0.5 * (p["x_min_m"] + p["x_max_m"]))))
        assert 0.10 < p["y_max_m"] - p["y_min_m"] < 0.30  # leafy crops 15-25 cm, as drawn
    stains = _gt(log, "/ground_truth/stains")
    assert stains["schema"] == "fieldeval/ground_truth_stains/1"
    assert all(set(s) == {"nozzle", "y_start_m", "y_end_m"} and s["y_start_m"] < s["y_end_m"] for s in stains["stains"])
    W, H = SCENARIOS[name].camera.width_px, SCENARIOS[name].camera.height_px
    flags = []
    for _, b in log["topics"]["/ground_truth/boxes"]:
        for q in json.loads(b.data)["boxes"]:
            assert -0.5 <= q["x_min_px"] < q["x_max_px"] <= W - 0.5
            assert -0.5 <= q["y_min_px"] < q["y_max_px"] <= H - 0.5
            at_border = q["x_min_px"] == -0.5 or q["y_min_px"] == -0.5 or q["x_max_px"] == W - 0.5 or q["y_max_px"] == H - 0.5
            if q["truncated"]:  # clipped boxes end on the image border
                assert at_border
            flags.append(q["truncated"])
    assert any(flags) and not all(flags)


# ---------------------------------------------------------------- images

@pytest.mark.parametrize("name", ["zhou2021_E1", "zhou2021_E3", "nasir2023_tobacco"])
def test_frames_decode_and_plants_are_green(logs, name):
    cam = SCENARIOS[name].camera
    inside, outside = [], []
    for _, img, boxes in _frames(logs[name], every=4):
        assert img.shape == (cam.height_px, cam.width_px, 3)
        b, g, r = (img[..., i].astype(float) for i in range(3))
        exg = 2 * g - r - b  # Zhou Eq 1
        free = np.ones(exg.shape, bool)
        for q in boxes["boxes"]:
            sl = (slice(int(math.ceil(q["y_min_px"])), int(math.floor(q["y_max_px"])) + 1),
                  slice(int(math.ceil(q["x_min_px"])), int(math.floor(q["x_max_px"])) + 1))
            inside.append(exg[sl].mean())
            free[sl] = False
        outside.append(exg[free].mean())
    assert len(inside) > 10
    assert np.mean(inside) > 40 and np.mean(inside) > np.mean(outside) + 30


def test_boxes_match_rendered_canopy(logs):
    """E1 (belt, no weeds): the ExG mask of each plant fills its GT box to about a pixel.
    The threshold sits halfway between the belt (ExG ~ 0) and the plants' darker rim (~ 150):
    blur and JPEG chroma subsampling smear the edge over ~2 px around that crossing."""
    log = logs["zhou2021_E1"]
    errs = []
    for _, img, boxes in _frames(log, every=3):
        b, g, r = (img[..., i].astype(float) for i in range(3))
        mask = (2 * g - r - b) > 100
        for q in boxes["boxes"]:
            if q["truncated"]:
                continue
            x0, y0 = int(math.floor(q["x_min_px"])) - 5, int(math.floor(q["y_min_px"])) - 5
            x1, y1 = int(math.ceil(q["x_max_px"])) + 6, int(math.ceil(q["y_max_px"])) + 6
            if x0 < 0 or y0 < 0 or x1 > img.shape[1] or y1 > img.shape[0]:
                continue
            rows, cols = np.nonzero(mask[y0:y1, x0:x1])
            found = np.array([cols.min() + x0 - 0.5, rows.min() + y0 - 0.5, cols.max() + x0 + 0.5, rows.max() + y0 + 0.5])
            errs.append(found - [q["x_min_px"], q["y_min_px"], q["x_max_px"], q["y_max_px"]])
    errs = np.array(errs)
    assert len(errs) > 20
    assert np.abs(errs).max() <= 2.0 and np.abs(errs).mean() < 0.7
    assert np.all(np.abs(errs.mean(axis=0)) < 0.5)  # no edge biased


# ---------------------------------------------------------------- geometry of the boxes

def _nominal_boxes(log: dict, name: str, k: int) -> dict[int, np.ndarray]:
    """Boxes from projecting each plant's ground extent (4 corners) with the nominal pose at
    the GT boom position, clipped like the GT boxes."""
    rig = _pipeline(name)["rig"]
    cam = SCENARIOS[name].camera
    K = intrinsic_matrix(cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px)
    t_pose, y_pose, _ = _pose(log)
    frame = log["topics"]["/camera/image/compressed"][k][1]
    b = np.interp((_stamp(frame) - T0_NS) / 1e9, t_pose, y_pose)
    R = camera_rotation(math.radians(rig["camera_tilt_deg"]))
    C = np.array([rig["camera_x_m"], b + rig["camera_y_m"], rig["camera_height_m"]])
    out = {}
    for p in _gt(log, "/ground_truth/plants")["plants"]:
        u, v = ground_to_pixel(np.array([p["x_min_m"], p["x_max_m"], p["x_max_m"], p["x_min_m"]]),
                               np.array([p["y_min_m"], p["y_min_m"], p["y_max_m"], p["y_max_m"]]), K, R, C)
        box = np.array([u.min(), v.min(), u.max(), v.max()])
        out[p["id"]] = np.clip(box, -0.5, [cam.width_px - 0.5, cam.height_px - 0.5] * 2)
    return out


def _vibration_bound_px(name: str) -> float:
    """Largest image shift the scenario's vibration can cause (first order, 10 % slack): pitch
    and roll move a point at radius r_max by f * angle * (1 + r_max^2 / f^2); a height change
    dz scales about the principal point; boom sway moves the reference b(t) along track."""
    cam, vib = SCENARIOS[name].camera, SCENARIOS[name].vibration
    rig = _pipeline(name)["rig"]
    f = cam.fx_px
    r_max = math.hypot(cam.width_px / 2, cam.height_px / 2)
    h_min = rig["camera_height_m"] - vib.cam_height_m
    rot = f * (vib.cam_pitch_rad + vib.cam_roll_rad) * (1 + (r_max / f) ** 2)
    return 1.1 * (rot + r_max * vib.cam_height_m / h_min + f * vib.boom_sway_m / h_min)


def test_gt_boxes_equal_nominal_projection_without_vibration(logs):
    log = logs["zhou2021_E1"]
    n = 0
    for k, (_, b) in enumerate(log["topics"]["/ground_truth/boxes"]):
        nominal = _nominal_boxes(log, "zhou2021_E1", k)
        for q in json.loads(b.data)["boxes"]:
            gt = np.array([q["x_min_px"], q["y_min_px"], q["x_max_px"], q["y_max_px"]])
            assert np.abs(gt - nominal[q["plant_id"]]).max() < 2e-3
            n += 1
    assert n > 100


def test_gt_boxes_within_vibration_bound(logs):
    """Zhou E3 (downward camera): every edge within the bound, and the vibration is visible.
    Nasir (tilted): the canopy's box lies inside the projected ground box, up to the bound."""
    log = logs["zhou2021_E3"]
    bound = _vibration_bound_px("zhou2021_E3")
    diffs = []
    for k, (_, b) in enumerate(log["topics"]["/ground_truth/boxes"]):
        nominal = _nominal_boxes(log, "zhou2021_E3", k)
        for q in json.loads(b.data)["boxes"]:
            gt = np.array([q["x_min_px"], q["y_min_px"], q["x_max_px"], q["y_max_px"]])
            diffs.append(np.abs(gt - nominal[q["plant_id"]]).max())
    assert max(diffs) <= bound and max(diffs) > 2.0
    log = logs["nasir2023_tobacco"]
    bound = _vibration_bound_px("nasir2023_tobacco")
    n = 0
    for k, (_, b) in enumerate(log["topics"]["/ground_truth/boxes"]):
        nominal = _nominal_boxes(log, "nasir2023_tobacco", k)
        for q in json.loads(b.data)["boxes"]:
            nb = nominal[q["plant_id"]]
            assert q["x_min_px"] >= nb[0] - bound and q["x_max_px"] <= nb[2] + bound
            # rows of a camera tilted about x only are lines of constant y: v edges agree
            assert abs(q["y_min_px"] - nb[1]) <= bound and abs(q["y_max_px"] - nb[3]) <= bound
            n += 1
    assert n > 50


# ---------------------------------------------------------------- encoders

def _wheels(log: dict, name: str) -> tuple[np.ndarray, np.ndarray, float, float]:
    rig = _pipeline(name)["rig"]
    msgs = [m for _, m in log["topics"]["/wheel/joint_states"]]
    assert all(list(m.name) == ["wheel_left_joint", "wheel_right_joint"] for m in msgs)
    t = (np.array([_stamp(m) for m in msgs]) - T0_NS) / 1e9
    pos = np.array([m.position for m in msgs])
    tick = 2 * math.pi / rig["encoder_ticks_per_rev"]
    return t, pos, tick, rig["wheel_radius_m"]


def test_encoders_quantized_and_equal_gt_travel_without_slip(logs):
    log = logs["zhou2021_E1"]
    t, pos, tick, radius = _wheels(log, "zhou2021_E1")
    counts = pos / tick
    assert np.abs(counts - np.round(counts)).max() < 1e-6
    s = (pos - pos[0]).mean(axis=1) * radius          # conventions: odometry distance
    t_pose, y_pose, _ = _pose(log)
    travel = np.interp(t, t_pose, y_pose) - np.interp(t[0], t_pose, y_pose)
    assert np.abs(s - travel).max() <= tick * radius
    assert travel[-1] > 2.0


def test_encoders_overcount_by_the_slip(logs):
    name = "zhou2021_E3"
    m = SCENARIOS[name].motion
    t, pos, tick, radius = _wheels(logs[name], name)
    s = (pos - pos[0]).mean(axis=1) * radius
    t_pose, y_pose, _ = _pose(logs[name])
    travel = np.interp(t, t_pose, y_pose) - np.interp(t[0], t_pose, y_pose)
    ratio = s[-1] / travel[-1] - 1.0
    sway = SCENARIOS[name].vibration.boom_sway_m
    slack = 2 * sway / travel[-1] + 2 * tick * radius / travel[-1]
    assert m.slip_mean - m.slip_amp - slack <= ratio <= m.slip_mean + m.slip_amp + slack
    assert ratio > 0.005


# ---------------------------------------------------------------- spray physics

@pytest.mark.parametrize("name", ["zhou2021_E3", "nasir2023_tobacco"])
def test_stains_recomputed_by_hand(logs, name):
    """conventions.md: band = [b(t_c + t_e + Y1 + h/v_d) - p/2, b(t_c' + t_e + Y2 + h/v_d) + p/2]."""
    log = logs[name]
    mach = SCENARIOS[name].machine
    p = _pipeline(name)["rig"]["pattern_length_m"]
    t_pose, y_pose, z_pose = _pose(log)
    cmds = _commands(log)
    n_noz = len(cmds[0][1])
    mine = []
    for nz in range(n_noz):
        for t_c, t_c2 in _pairs(cmds, nz):
            t_on = t_c + mach.command_latency_s + mach.valve_open_s
            t_off = t_c2 + mach.command_latency_s + mach.valve_close_s
            land_on = t_on + np.interp(t_on, t_pose, z_pose) / mach.droplet_speed_m_s
            land_off = t_off + np.interp(t_off, t_pose, z_pose) / mach.droplet_speed_m_s
            mine.append((nz, np.interp(land_on, t_pose, y_pose) - p / 2, np.interp(land_off, t_pose, y_pose) + p / 2))
    logged = [(s["nozzle"], s["y_start_m"], s["y_end_m"]) for s in _gt(log, "/ground_truth/stains")["stains"]]
    mine.sort()
    assert len(mine) == len(logged) > 10
    for a, b in zip(mine, logged):
        assert a[0] == b[0]
        assert abs(a[1] - b[1]) < 2e-4 and abs(a[2] - b[2]) < 2e-4
    # and the first one step by step
    nz, (t_c, t_c2) = next((nz, pr[0]) for nz in range(n_noz) if (pr := _pairs(cmds, nz)))
    first = next(s for s in _gt(log, "/ground_truth/stains")["stains"] if s["nozzle"] == nz)
    t_full = t_c + mach.command_latency_s + mach.valve_open_s            # full flow
    t_land = t_full + np.interp(t_full, t_pose, z_pose) / mach.droplet_speed_m_s
    assert first["y_start_m"] == pytest.approx(np.interp(t_land, t_pose, y_pose) - p / 2, abs=2e-4)


def _deviations(log: dict) -> tuple[np.ndarray, np.ndarray, int]:
    plants = _gt(log, "/ground_truth/plants")["plants"]
    stains = _gt(log, "/ground_truth/stains")["stains"]
    dl, du, missed = [], [], 0
    for pl in plants:
        hit = [s for s in stains if s["nozzle"] == pl["row"] and s["y_start_m"] <= pl["y_max_m"] and s["y_end_m"] >= pl["y_min_m"]]
        if not hit:
            missed += 1
            continue
        dl.append(1000 * (pl["y_min_m"] - hit[0]["y_start_m"]))
        du.append(1000 * (hit[0]["y_end_m"] - pl["y_max_m"]))
    return np.array(dl), np.array(du), missed


def test_zhou_e1_deviation_matches_delay_action_derivation(logs):
    """E1: constant speed, no vibration, no slip. The scheduler aims the nozzle line m beyond
    each plant edge with nominal latencies; the pattern adds p/2; the true machine differs by
    dt_p (processing), dlat_open = d(t_e + Y1 + h/v_d) and dlat_close = d(t_e + Y2 + h/v_d):
        d_l = m + p/2 - v (dt_p + dlat_open),   d_u = m + p/2 + v (dt_p + dlat_close)."""
    name = "zhou2021_E1"
    sc, cfg = SCENARIOS[name], _pipeline(name)
    nom, mach, h = cfg["schedule"], sc.machine, cfg["rig"]["nozzle_height_m"]
    v = sc.motion.speed_m_s
    base = 1000 * (nom["margin_m"] + cfg["rig"]["pattern_length_m"] / 2)          # 15 mm
    dt_p = mach.processing_time_s - nom["processing_time_s"]
    d_open = (mach.command_latency_s - nom["command_latency_s"] + mach.valve_open_s - nom["valve_open_s"]
              + h / mach.droplet_speed_m_s - h / nom["droplet_speed_m_s"])
    d_close = (mach.command_latency_s - nom["command_latency_s"] + mach.valve_close_s - nom["valve_close_s"]
               + h / mach.droplet_speed_m_s - h / nom["droplet_speed_m_s"])
    dl, du, missed = _deviations(logs[name])
    assert missed == 0
    assert dl.mean() == pytest.approx(base - 1000 * v * (dt_p + d_open), abs=1.5)
    assert du.mean() == pytest.approx(base + 1000 * v * (dt_p + d_close), abs=1.5)
    assert dl.std() < 4 and du.std() < 4


def test_nasir_distance_trigger(logs):
    """Nasir Eq 6-7: open when the boom reaches the plant's near edge (centre - L/2) by the
    encoders, stay open L/v. Errors: localization with the nominal camera under vibration
    (+-3 cm) and the encoders, which overcount by the slip (2.5 %) over the ~1 m from the
    detection zone to the boom: the valve opens ~2.5 cm early on average."""
    name = "nasir2023_tobacco"
    log = logs[name]
    t_pose, y_pose, _ = _pose(log)
    cmds = _commands(log)
    plants = _gt(log, "/ground_truth/plants")["plants"]
    errs_open, errs_len = [], []
    for nz in range(len(cmds[0][1])):
        for t_c, t_c2 in _pairs(cmds, nz):
            b_open = np.interp(t_c, t_pose, y_pose)
            pl = min((p for p in plants if p["row"] == nz), key=lambda p: abs(p["y_min_m"] - b_open))
            errs_open.append(b_open - pl["y_min_m"])
            v = (np.interp(t_c2, t_pose, y_pose) - b_open) / (t_c2 - t_c)
            errs_len.append(v * (t_c2 - t_c) - (pl["y_max_m"] - pl["y_min_m"]))
    errs_open, errs_len = np.array(errs_open), np.array(errs_len)
    assert len(errs_open) == len(plants)
    assert np.abs(errs_open).max() < 0.07
    assert -0.04 < errs_open.mean() < -0.005
    assert np.abs(errs_len).max() < 0.045 and abs(errs_len.mean()) < 0.01


# ---------------------------------------------------------------- on-board detector

def test_detector_drops_under_glare_only():
    from fieldeval.sim.scenarios import PerceptionSpec

    boxes = [[{"plant_id": i, "x_min_px": 10.0, "y_min_px": 10.0, "x_max_px": 50.0, "y_max_px": 60.0,
               "truncated": False} for i in range(5)]] * 200
    err = np.r_[np.zeros(100), np.full(100, 0.5)]
    spec = PerceptionSpec(box_jitter_px=2.0, miss_prob=0.0, miss_prob_glare=1.0, glare_log_gain=0.15)
    dets = detect(boxes, err, 320, 240, spec, np.random.default_rng(0))
    assert all(len(d) == 5 for d in dets[:100]) and all(len(d) == 0 for d in dets[100:])
    jit = np.array([box[0] - 10.0 for d in dets[:100] for _, box in d])
    assert jit.std() == pytest.approx(2.0, rel=0.15) and abs(jit.mean()) < 0.4


# ---------------------------------------------------------------- hydraulics

def test_logged_pressure_follows_the_valves(logs):
    """The pressure topic comes from the calibrated boom under the scenario's controller:
    at the 20 psi set point before spraying starts, disturbed by valve switching, capped by
    the relief valve (1.25 x the set point, plus its flow's pressure rise and sensor noise)."""
    log = logs["nasir2023_tobacco"]
    msgs = log["topics"]["/boom/pressure"]
    t = np.array([_stamp(m) for _, m in msgs]) - T0_NS
    p = np.array([m.fluid_pressure for _, m in msgs])
    first_open = min(_stamp(m) for _, m in log["topics"]["/valves/command"] if any(m.open)) - T0_NS
    before = p[t < first_open]
    assert np.mean(before) == pytest.approx(137895.0, rel=0.06)  # closed boom: the pump creeps above its dead band
    assert p.std() > 3 * before.std()             # valve switching disturbs it
    assert p.max() < 1.45 * 137895.0
    pwm = np.array([m.data for _, m in log["topics"]["/pump/command"]])
    assert pwm.min() >= 0 and pwm.max() <= 255


# ---------------------------------------------------------------- overrides and determinism

def test_camera_overrides(tmp_path):
    out = tmp_path / "small.mcap"
    s = simulate("zhou2021_E1", out, length_factor=0.1, width_px=160, height_px=120, fps=5)
    log = _read(out)
    info = log["topics"]["/camera/camera_info"][0][1]
    assert (info.width, info.height) == (160, 120)
    assert info.k[0] == pytest.approx(SCENARIOS["zhou2021_E1"].camera.fx_px / 2)
    assert info.k[2] == pytest.approx(79.5) and info.k[5] == pytest.approx(59.5)
    imgs = log["topics"]["/camera/image/compressed"]
    assert s["n_frames"] == len(imgs) == math.floor(s["duration_s"] * 5) + 1
    img = cv2.imdecode(np.frombuffer(imgs[3][1].data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (120, 160, 3)
    st = np.array([_stamp(m) for _, m in imgs])
    assert np.all(np.diff(st) == 200_000_000)


def test_length_factor_scales_the_field(tmp_path):
    a = simulate("zhou2021_E2", tmp_path / "a.mcap", length_factor=0.15)
    b = simulate("zhou2021_E2", tmp_path / "b.mcap", length_factor=0.3)
    assert b["n_plants"] == 2 * a["n_plants"] and b["duration_s"] > a["duration_s"]


def test_deterministic_bytes(tmp_path):
    a = simulate("zhou2021_E3", tmp_path / "a.mcap", length_factor=0.15)
    b = simulate("zhou2021_E3", tmp_path / "b.mcap", length_factor=0.15)
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()
    assert a == {**b, "path": a["path"]}
    simulate("zhou2021_E3", tmp_path / "c.mcap", seed=7, length_factor=0.15)
    assert (tmp_path / "c.mcap").read_bytes() != (tmp_path / "a.mcap").read_bytes()
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_committed_sample_log_regenerates(tmp_path, name):
    """The same messages as the committed log, as data (tests/numeric.py: numbers to 1e-6,
    stamps to 1 us, frames by their pixels): bit for bit on the machine that wrote it, and
    within those tolerances on another CPU, whose libm and SIMD loops differ in the last bits."""
    committed = REPO / "sample_logs" / f"{name}.mcap"
    if not committed.is_file():
        pytest.skip(f"{committed} is not present")
    simulate(name, tmp_path / f"{name}.mcap")
    diff = log_differences(tmp_path / f"{name}.mcap", committed)
    assert not diff, f"{committed} does not regenerate: " + "; ".join(diff[:5])
