"""Edge-case field logs drawn here (no photos needed; fieldeval issue 9, item 6).

A ground strip is drawn with OpenCV (mottled brown soil, green filled ellipses as plants at
known places) and written by tests/realfield.py, independently of fieldeval's simulator:

(a) plants already in view at the first encoder sample (camera and encoders start together):
    no command outside the log, none before the first wheel stamp, the plants of frame 0 either
    timed right (speed from the encoder samples that follow) or counted as skipped, and the
    chemical stretch no longer than the log;
(b) the same kind of log cut at 55 % of its bytes: ``fieldeval run`` refuses it with one line
    pointing at ``--salvage``; with ``--salvage`` it records the damage and judges only the
    plants the recovered part of the log passed.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import realfield
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from fieldeval.run import run_log

NS = 1_000_000_000
REPO = Path(__file__).resolve().parents[1]
FIELDEVAL = REPO / ".venv" / "bin" / "fieldeval"
GROUND_LEN_M = 4.0
CUT_FRACTION = 0.55
#: A command of a frame-0 plant counts as timed right when the spray edge it places is within
#: this distance of where the scheduler's own model (true geometry, true speed) puts it.
TIMING_TOLERANCE_M = 0.015
SOIL_BROWN_BGR = (62.0, 88.0, 124.0)
PLANT_GREEN_BGR = (48.0, 150.0, 62.0)

#: Plants: (lateral centre x m, along-track centre from the strip's start m, semi-axes x, y m).
#: The first frame sees [0, 0.36] m of the strip: plants 0 and 1 whole, plant 2 cut by its top.
PLANTS = [
    (-0.125, 0.12, 0.050, 0.040),
    (0.130, 0.22, 0.060, 0.050),
    (-0.100, 0.36, 0.045, 0.045),
    (0.120, 0.70, 0.040, 0.035),
    (-0.130, 0.98, 0.055, 0.045),
    (0.110, 1.30, 0.050, 0.050),
    (-0.120, 1.62, 0.035, 0.030),
    (0.135, 1.92, 0.060, 0.040),
    (-0.110, 2.25, 0.050, 0.055),
    (0.125, 2.55, 0.045, 0.035),
    (-0.135, 2.85, 0.055, 0.045),
    (0.115, 3.15, 0.040, 0.040),
    (-0.125, 3.45, 0.050, 0.035),
    (0.130, 3.75, 0.045, 0.050),
]


def draw_ground(seed: int = 3) -> tuple[np.ndarray, list[realfield.Box]]:
    """The strip (640 px wide, 0.75 mm/px, top = far end) and each plant's box, taken from the
    pixels actually painted (edge-origin pixel coordinates)."""
    rng = np.random.default_rng(seed)
    h = round(GROUND_LEN_M / realfield.GROUND_PX_M)
    w = 640
    img = realfield.soil(h, w, rng, SOIL_BROWN_BGR)
    boxes = []
    shift = 4
    for x_m, y_m, ax_m, ay_m in PLANTS:
        cx, cy = w / 2 + x_m / realfield.GROUND_PX_M, h - y_m / realfield.GROUND_PX_M
        axes = (ax_m / realfield.GROUND_PX_M, ay_m / realfield.GROUND_PX_M)
        mask = np.zeros((h, w), np.uint8)
        # pixel centres at integer + 0.5 in edge coordinates: cv2 draws at pixel-centre coordinates
        cv2.ellipse(mask, (round((cx - 0.5) * 2**shift), round((cy - 0.5) * 2**shift)),
                    (round(axes[0] * 2**shift), round(axes[1] * 2**shift)), 0, 0, 360, 255, -1, cv2.LINE_8, shift)
        rows, cols = np.nonzero(mask)
        boxes.append((float(cols.min()), float(rows.min()), float(cols.max() + 1), float(rows.max() + 1)))
        leaf = np.asarray(PLANT_GREEN_BGR, np.float32) + rng.normal(0.0, 6.0, (rows.size, 1)).astype(np.float32)
        img[rows, cols] = np.clip(leaf, 0, 255).astype(np.uint8)
    return img, boxes


@pytest.fixture(scope="module")
def pipe() -> dict:
    return tomllib.loads(realfield.PIPELINE_FILE.read_text())


@pytest.fixture(scope="module")
def drawn(tmp_path_factory):
    """The drawn log replayed once: (FieldLog, metrics, tables)."""
    d = tmp_path_factory.mktemp("edge_start")
    ground, boxes = draw_ground()
    log = realfield.write_field_log(d / "drawn_start.mcap", [ground], [boxes], chunk_size=64 * 1024)
    metrics = run_log(log.path, d / "out").metrics
    tables = {p.name.removesuffix(".parquet"): pd.read_parquet(p) for p in (d / "out" / "tables").glob("*.parquet")}
    return log, metrics, tables


# --------------------------------------------------------------------------------------
# the drawn log itself


def test_drawn_log_has_plants_in_view_at_the_first_sample(drawn):
    log, _, _ = drawn
    f0 = log.boxes[log.boxes["frame_index"] == 0]
    assert log.frame_stamps_ns[0] == log.wheel_stamps_ns[0]
    assert set(f0.loc[~f0["truncated"], "plant_id"]) == {0, 1}
    assert set(f0.loc[f0["truncated"], "plant_id"]) == {2}
    assert len(log.plants) == len(PLANTS)
    # the boom passes every plant before the log ends
    assert log.boom_y_m(log.end_ns) > log.plants["y_max_m"].max() + 0.05


def test_writer_is_deterministic(tmp_path):
    """Same ground, same arguments: byte-identical logs (short strip, to stay quick)."""
    ground, boxes = draw_ground()
    part = ground[-700:]
    keep = [b for b in boxes if b[1] >= ground.shape[0] - 700]
    part_boxes = [(x0, y0 - (ground.shape[0] - 700), x1, y1 - (ground.shape[0] - 700)) for x0, y0, x1, y1 in keep]
    a = realfield.write_field_log(tmp_path / "a.mcap", [part], [part_boxes], lead_out_m=0.3)
    b = realfield.write_field_log(tmp_path / "b.mcap", [part], [part_boxes], lead_out_m=0.3)
    assert a.path.read_bytes() == b.path.read_bytes()
    assert a.plants.equals(b.plants) and len(a.plants) == len(keep) >= 2


# --------------------------------------------------------------------------------------
# (a) plants in view at the first encoder sample


def test_no_command_outside_the_log(drawn):
    log, _, tables = drawn
    for name in ("schedule.commands", "schedule.intervals"):
        t = tables[name]
        assert (t["t_open_ns"] >= log.start_ns).all(), f"{name}: a command opens before the first wheel stamp"
        assert (t["t_close_ns"] <= log.end_ns).all(), (
            f"{name}: a command closes {(t['t_close_ns'].max() - log.end_ns) / NS:.1f} s after the last wheel stamp")
        assert (t["t_open_ns"] <= t["t_close_ns"]).all()


def _ideal_times_ns(p, log: realfield.FieldLog, sched: dict, nozzle_height_m: float) -> tuple[float, float]:
    """Zhou Eq 6-7 with the scheduler's own latencies, the true plant extent and the true
    speed: open so the spray lands from margin before the near edge, close so it stops margin
    beyond the far edge (docs/conventions.md physics; b(t0) = 0)."""
    v = log.speed_m_s
    lag_open = sched["valve_open_s"] + nozzle_height_m / sched["droplet_speed_m_s"] + sched["command_latency_s"]
    lag_close = sched["valve_close_s"] + nozzle_height_m / sched["droplet_speed_m_s"] + sched["command_latency_s"]
    t_open = log.t0_ns + ((p.y_min_m - sched["margin_m"]) / v - lag_open) * NS
    t_close = log.t0_ns + ((p.y_max_m + sched["margin_m"]) / v - lag_close) * NS
    return t_open, t_close


def test_frame0_plants_are_timed_right_or_counted_as_skipped(drawn, pipe):
    log, metrics, tables = drawn
    sched = pipe["schedule"]
    reg = tables["register.plants"]
    cmds = tables["schedule.commands"]
    f0 = set(log.boxes.loc[log.boxes["frame_index"] == 0, "plant_id"].tolist())
    untimed = []
    for p in log.plants[log.plants["plant_id"].isin(f0)].itertuples():
        # registered plants overlapping the true one (odometry frame = field frame here: s(t0) = b(t0) = 0)
        over = reg[(np.minimum(reg["s_far_m"], p.y_max_m) > np.maximum(reg["s_near_m"], p.y_min_m))
                   & (np.minimum(reg["x_max_m"], p.x_max_m) > np.maximum(reg["x_min_m"], p.x_min_m))]
        mine = cmds[cmds["plant_key"].isin(over["plant_key"]) & (cmds["nozzle"] == p.row)]
        if len(mine) == 0:
            untimed.append(int(p.plant_id))
            continue
        t_open, t_close = _ideal_times_ns(p, log, sched, pipe["rig"]["nozzle_height_m"])
        for c in mine.itertuples():
            err_open_m = abs(c.t_open_ns - t_open) / NS * log.speed_m_s
            err_close_m = abs(c.t_close_ns - t_close) / NS * log.speed_m_s
            assert err_open_m <= TIMING_TOLERANCE_M and err_close_m <= TIMING_TOLERANCE_M, (
                f"plant {p.plant_id} (in view at the first sample): open {(c.t_open_ns - t_open) / 1e6:+.0f} ms, "
                f"close {(c.t_close_ns - t_close) / 1e6:+.0f} ms from the ideal times")
    skipped = metrics["data_quality"]["commands"]["n_skipped_unknown_speed"]
    assert len(untimed) <= skipped, (
        f"plants {untimed} of frame 0 got no command, but only {skipped} are counted as skipped")


def test_chemical_stretch_within_the_log(drawn):
    log, metrics, _ = drawn
    chem = metrics["chemical"]
    stretch_s = chem.get("stretch_s", chem.get("orifice", {}).get("stretch_s"))
    assert stretch_s is not None, chem
    assert 0.0 < stretch_s <= log.duration_s + 1e-9
    assert 0.0 <= chem["saving"] <= 1.0


# --------------------------------------------------------------------------------------
# (b) a log cut in the middle


def recovered_log_times(path: Path) -> dict[str, int]:
    """Last log time per topic among the messages that mcap's own stream reader gets out of a
    cut file before it runs into the cut."""
    last: dict[str, int] = {}
    topics: dict[int, str] = {}
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    t = topics[rec.channel_id]
                    last[t] = max(last.get(t, 0), rec.log_time)
        except Exception:  # the cut: whatever mcap raises there, what came before stands
            pass
    return last


@pytest.fixture(scope="module")
def cut(tmp_path_factory):
    """The drawn log truncated at 55 % of its bytes: (FieldLog of the whole log, cut path)."""
    d = tmp_path_factory.mktemp("edge_cut")
    ground, boxes = draw_ground()
    log = realfield.write_field_log(d / "whole.mcap", [ground], [boxes], chunk_size=64 * 1024)
    data = log.path.read_bytes()
    path = d / "cut.mcap"
    path.write_bytes(data[: int(len(data) * CUT_FRACTION)])
    return log, path


def _fieldeval(*args: str) -> subprocess.CompletedProcess:
    exe = [str(FIELDEVAL)] if FIELDEVAL.exists() else [sys.executable, "-m", "fieldeval.cli"]
    return subprocess.run([*exe, *args], capture_output=True, text=True, timeout=300, cwd=REPO)


def test_cut_log_without_salvage_is_refused_in_one_line(cut, tmp_path):
    _, path = cut
    res = _fieldeval("run", str(path), "--out", str(tmp_path / "out"))
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if "error" in ln]
    assert len(errors) == 1, res.stderr
    assert "--salvage" in errors[0], errors[0]
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_cut_log_with_salvage_judges_only_the_recovered_span(cut, pipe, tmp_path):
    log, path = cut
    out = tmp_path / "out"
    res = _fieldeval("run", str(path), "--out", str(out), "--salvage")
    assert res.returncode == 0, res.stderr
    metrics = json.loads((out / "metrics.json").read_text())

    damage = metrics["data_quality"]["damage"]
    assert damage["damaged"] is True
    assert damage["bytes_lost"] > 0
    assert isinstance(damage["messages_lost_total"], int) and damage["messages_lost_total"] >= 0

    # the recovered span, read back independently with mcap's stream reader
    last = recovered_log_times(path)
    wheel_end = last[realfield.TOPICS["wheels"]]
    pose_end = last.get(realfield.TOPICS["gt_pose"], wheel_end)
    assert wheel_end < log.end_ns, "the cut should lose the end of the log"
    margin = pipe["schedule"]["margin_m"]
    p = log.plants

    def judged(end_ns: int) -> int:
        seen = set(log.boxes.loc[(~log.boxes["truncated"]) & (log.boxes["frame_stamp_ns"] <= end_ns), "plant_id"])
        ok = (p["y_min_m"] - margin >= log.boom_y_m(log.start_ns)) & (p["y_max_m"] + margin <= log.boom_y_m(end_ns))
        return int((ok & p["plant_id"].isin(seen)).sum())

    lo, hi = judged(min(wheel_end, pose_end)), judged(max(wheel_end, pose_end))
    cov = metrics["coverage"]
    assert cov["n_targets"] == len(p)
    assert lo <= cov["n_evaluated"] <= hi, (cov, lo, hi)
    assert 0 < cov["n_evaluated"] < len(p)
    assert sum(cov["not_evaluated"].values()) == cov["n_targets"] - cov["n_evaluated"]
    # the spray figures count the judged plants only
    assert metrics["correct_spray"]["n_targets"] == cov["n_evaluated"]
    # and nothing in the replay points past the recovered part
    tables = out / "tables"
    cmds = pd.read_parquet(tables / "schedule.commands.parquet")
    assert (cmds["t_close_ns"] <= max(wheel_end, pose_end)).all()
    stretch_s = metrics["chemical"].get("stretch_s", metrics["chemical"].get("orifice", {}).get("stretch_s"))
    if stretch_s is not None:
        assert stretch_s <= (wheel_end - log.start_ns) / NS + 1e-9
    assert math.isfinite(metrics["correct_spray"]["rate"])
