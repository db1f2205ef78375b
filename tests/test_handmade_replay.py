"""End to end on a log built by hand: one plant, known geometry, known valve latencies.

The camera looks straight down (1.0 m, fx = fy = 200 px, so 5 mm per pixel) and the vehicle
moves at 0.5 m/s, one frame per 5 mm (100 fps), so every plant edge falls on a pixel edge
and detection is exact. The expected deviations follow from docs/conventions.md by hand:

* the scheduler assumes Y1 = 40 ms, Y2 = 30 ms; the valve really takes Y1 = 50 ms, Y2 = 20 ms;
* it aims the band 10 mm (margin) beyond each plant edge; the pattern adds p/2 = 10 mm;
* the slower opening starts the band 0.5 m/s x 10 ms = 5 mm late, the faster closing ends
  it 5 mm early, so d_l = d_u = 10 + 10 - 5 = 15 mm.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from fieldeval.logs.writer import McapLogWriter, header
from fieldeval.run import run_log

T0 = 1_700_000_000 * 10**9
SPEED = 0.5  # m/s
FPS = 100
W, H, F, CX, CY = 320, 240, 200.0, 159.5, 119.5
CAM_H, CAM_Y = 1.0, 0.5
PLANT = {"id": 7, "row": 0, "x_min_m": -0.05, "x_max_m": 0.05, "y_min_m": 1.0, "y_max_m": 1.15}

PIPELINE = """
[pipeline]
name = "handmade"
seed = 1
[rig]
camera_height_m = 1.0
camera_tilt_deg = 0.0
camera_y_m = 0.5
nozzle_x_m = [0.0]
nozzle_height_m = 0.4
pattern_length_m = 0.02
wheel_radius_m = 0.5
encoder_ticks_per_rev = 100000000
[detect]
merge_distance_m = 0.15
min_area_px = 10
[register]
match_distance_m = 0.05
[schedule]
model = "delay_action"
margin_m = 0.010
trigger_line_frac = 0.5
processing_time_s = 0.02
command_latency_s = 0.005
valve_open_s = 0.040
valve_close_s = 0.030
droplet_speed_m_s = 8.0
[actuate]
valve_open_s = 0.050
valve_close_s = 0.020
command_latency_s = 0.005
nozzle_flow_lpm = 1.0
nominal_pressure_pa = 200000.0
volume_model = "orifice"
"""


def render(b_m: float) -> np.ndarray:
    """The ground under the camera when the boom is at b: brown soil, one green plant."""
    img = np.empty((H, W, 3), np.uint8)
    img[:] = (40, 70, 110)
    y_c = b_m + CAM_Y
    # pixel rows/cols whose centres lie inside the plant (centre convention, 5 mm pixels)
    v = np.arange(H)
    u = np.arange(W)
    y_px = y_c + (CY - v) * CAM_H / F
    x_px = (u - CX) * CAM_H / F
    rows = (y_px > PLANT["y_min_m"]) & (y_px < PLANT["y_max_m"])
    cols = (x_px > PLANT["x_min_m"]) & (x_px < PLANT["x_max_m"])
    img[np.ix_(rows, cols)] = (40, 180, 60)
    return img


def write_log(path: Path) -> None:
    with McapLogWriter(path) as w:
        w.write("/ground_truth/plants", "std_msgs/msg/String",
                {"data": json.dumps({"schema": "fieldeval/ground_truth_plants/1", "plants": [PLANT]})}, T0)
        w.write("/camera/camera_info", "sensor_msgs/msg/CameraInfo", {
            "header": header(T0, "camera"), "height": H, "width": W, "distortion_model": "plumb_bob",
            "d": [0.0] * 5, "k": [F, 0, CX, 0, F, CY, 0, 0, 1], "r": [1, 0, 0, 0, 1, 0, 0, 0, 1],
            "p": [F, 0, CX, 0, 0, F, CY, 0, 0, 0, 1, 0], "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}, T0)
        n = int(2.8 * FPS)
        for k in range(n):
            t = T0 + k * 10**9 // FPS
            b = SPEED * k / FPS
            w.write("/wheel/joint_states", "sensor_msgs/msg/JointState", {
                "header": header(t), "name": ["wheel_left_joint", "wheel_right_joint"],
                "position": [b / 0.5, b / 0.5], "velocity": [], "effort": []}, t)
            w.write("/ground_truth/boom_pose", "geometry_msgs/msg/PoseStamped", {
                "header": header(t, "field"), "pose": {"position": {"x": 0.0, "y": b, "z": 0.4},
                                                       "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}, t)
            w.write("/boom/pressure", "sensor_msgs/msg/FluidPressure",
                    {"header": header(t), "fluid_pressure": 200000.0, "variance": 0.0}, t)
            png = cv2.imencode(".png", render(b))[1].tobytes()
            w.write("/camera/image/compressed", "sensor_msgs/msg/CompressedImage",
                    {"header": header(t, "camera"), "format": "png", "data": png}, t)


@pytest.fixture(scope="module")
def handmade(tmp_path_factory):
    d = tmp_path_factory.mktemp("handmade")
    log, pipe = d / "handmade.mcap", d / "handmade.toml"
    write_log(log)
    pipe.write_text(PIPELINE)
    return log, pipe, d


def test_deviation_matches_hand_computation(handmade):
    log, pipe, d = handmade
    m = run_log(log, d / "out", pipeline=str(pipe)).metrics
    dev = m["spray_deviation"]
    assert dev["d_l_mm"]["n"] == 1 and dev["d_u_mm"]["n"] == 1
    assert dev["d_l_mm"]["mean"] == pytest.approx(15.0, abs=1.0)
    assert dev["d_u_mm"]["mean"] == pytest.approx(15.0, abs=1.0)
    assert m["correct_spray"]["n_correct"] == 1 and m["correct_spray"]["n_targets"] == 1
    assert m["registration"]["n_plants"] == 1  # truncated views at the image border join the same plant
    assert m["detection"] == {"available": False,
                              "reason": "the log has no per-frame ground-truth boxes (role gt_boxes)"}


def test_volume_matches_orifice_flow(handmade):
    """One nozzle at the nominal pressure: volume = 1 l/min x open time; broadcast = the same
    nozzle over the same stretch, so saving = 0 with a single plant and a single nozzle."""
    log, pipe, d = handmade
    m = run_log(log, d / "out2", pipeline=str(pipe)).metrics
    ch = m["chemical"]
    # open time at the nozzle = T_a + Y2 - Y1 (true values), T_a from the assumed ones
    t_a = (0.15 + 0.02) / SPEED + 0.040 - 0.030
    open_s = t_a + 0.020 - 0.050
    assert ch["target_l"] == pytest.approx(open_s / 60.0, rel=1e-3)
    assert ch["saving"] == pytest.approx(0.0, abs=1e-6)


def test_optional_deposition_stage(handmade, tmp_path):
    """[deposition] on: the one spray event is flown over a cabbage scaled to the plant; some
    but not all of the spray lands on it (Zhou Eq 20)."""
    log, pipe, d = handmade
    p = tmp_path / "dep.toml"
    p.write_text(pipe.read_text() + "\n[deposition]\nenabled = true\ndroplets_per_step = 10\n")
    m = run_log(log, tmp_path / "out", pipeline=str(p)).metrics
    dep = m["deposition"]
    assert dep["n_events"] == 1
    assert 0.0 < dep["mean_deposition_rate"] < 1.0
