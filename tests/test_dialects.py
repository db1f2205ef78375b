"""End to end in three other dialects (issue 20, "Tests"): a native sample log rewritten by
tests/foreign_log.py (rosbags' type stores and writers, fieldeval's MCAP writer; not the
simulator), its pipeline drafted with ``fieldeval inspect --draft-pipeline --like zhou2021``,
completed by hand where the draft cannot bind a role (the draft's own commented lines where
it has them), run with the survey as CSV files: Table 1, correct spray, coverage, chemical
saving and command agreement against the native log's run.

Dialects: ``ros2`` (ROS 2 bag, sqlite3: TwistStamped travel, Float32 bar, one Bool per
nozzle), ``ros1`` (ROS 1 bag: custom WheelTicks / BoomPressure types only the bag defines,
a UInt8 valve bitmask), ``mcap`` (dialect 1, tests/test_foreign_log.py tests it on E1; here
on E2). The native run is the native log without the per-frame boxes and the true boom pose
(what a field team has), so both place the bands on the travel.

Tolerances, per figure, and why they are not zero:

- ``ros1`` and ``mcap``: every figure to 1e-9 relative (EXACT). The travel is mean(left,
  right) x radius in float64 (distance_m, Odometry x): the native travel up to the rounding
  of one subtraction (~1e-16 m); the valve states keep their stamps exactly; the survey CSV
  holds the JSON's numbers with repr(). Only what reads the recorded pressure, float32 kPa /
  bar (each sample rounded by <= 2^-24 ~ 6e-8 relative), is compared to 1e-6 (FLOAT32):
  ``chemical.orifice`` and the recorded control indices summed over the run.
- ``ros2``: the speed is the central difference of the distance at the wheel stamps and the
  reader integrates it by the trapezoidal rule, which gives the distance plus a quarter of
  its second difference (test_the_integrated_speed_leaves_a_quarter_of_the_second_difference):
  at most a quarter of an encoder tick, 0.23 mm here, never accumulating. It moves the
  scheduler's windowed speed by up to 2 x 0.23 mm / speed_window_s, so each band edge by
  a few mm (``edge_bound_mm``: measured 2.4 mm on E1, 1.6 mm on E2; bound 5.4 and 2.6 mm). Hence: counts, rates
  and coverage exactly (they did not change; 1 % of n < 100 is less than one);
  AE, RMSE and mean within 1 % relative (REL_1PC; measured <= 0.4 %), and with them every
  Table 1 figure within the bound that its definition gives from the per-plant changes
  delta_i of d (mean |delta| for AE and the mean, rms for RMSE and sd, max |delta| for ME
  and the percentiles ci80 / ci95: order statistics move by at most max |delta|). ME and the
  percentiles are NOT within 1 % on E1 (ME 19.27 -> 17.12 mm): a maximum of 56 plants with
  an sd of 1.6 mm moves with one plant by 2 mm. Chemical volumes and saving within 1 %
  (measured 5e-5: the sprayed stretch and the bands move by the travel error). The Bool
  topics carry no header: their sample time is their log time, the original command's log
  time, 0.2 ms after its stamp; so the recorded intervals are the native ones shifted by
  exactly that, and the command-agreement error statistics move by at most that plus the
  largest change of a replayed command time.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from foreign_log import (
    BOOM_PRESSURE,
    NOZZLE_TOPIC,
    ROS1_TOPICS,
    ROS2_TOPICS,
    WHEEL_TICKS,
    ForeignLog,
    along_track_speed,
    read_native,
    trapezoid_m,
    write_foreign_log,
    write_ros1_dialect,
    write_ros2_dialect,
)
from numeric import assert_close

from fieldeval.config import load_pipeline
from fieldeval.logs.msgdefs import typestore

ROOT = Path(__file__).resolve().parent.parent
ZHOU = ROOT / "pipelines" / "zhou2021.toml"
LOGS = {"E1": ROOT / "sample_logs" / "zhou2021_E1.mcap", "E2": ROOT / "sample_logs" / "zhou2021_E2.mcap"}
WRITERS = {"ros2": write_ros2_dialect, "ros1": write_ros1_dialect, "mcap": write_foreign_log}
CASES = [("ros2", "E1"), ("ros1", "E1"), ("ros2", "E2"), ("ros1", "E2"), ("mcap", "E2")]
#: Roles the draft cannot bind but proposes a commented line for (the user uncomments it,
#: setting a unit where it says "?"); the other bound-by-hand roles get a line of their own.
READY = {"ros2": {"pressure", "valves"}, "ros1": {"valves"}, "mcap": {"pressure"}}
DRAFTED = {"ros2": {"frames": ROS2_TOPICS["frames"], "camera_info": ROS2_TOPICS["camera_info"]},
           "ros1": {"frames": ROS1_TOPICS["frames"], "camera_info": ROS1_TOPICS["camera_info"]},
           "mcap": {"frames": "/front_camera/image/compressed", "camera_info": "/front_camera/camera_info"}}
EXACT = 1e-9
FLOAT32 = 1e-6
REL_1PC = 0.01
STAT_KEYS = ("d_u_mm", "d_l_mm", "pooled_mm")


def fieldeval(*args: str) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "fieldeval.cli", *args], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return proc


def toml_line(role: str, binding: dict) -> str:
    """``role = { k = "v", topics = ["a", "b"] }`` as a user writes it."""
    parts = [f"{k} = " + ("[" + ", ".join(f'"{x}"' for x in v) + "]" if isinstance(v, list) else f'"{v}"')
             for k, v in binding.items()]
    return f"{role} = {{ {', '.join(parts)} }}"


def complete_draft(text: str, f: ForeignLog, dialect: str) -> str:
    """What the user does to the draft: uncomment its ready line (unit "?" -> the unit) or,
    where it has none, add the binding under the role's NOT BOUND comment."""
    lines = text.splitlines()
    for role, binding in f.bindings.items():
        line = toml_line(role, binding)
        ready = "# " + (line.replace(f'unit = "{binding["unit"]}"', 'unit = "?"') if role == "pressure" else line)
        if role in READY[dialect]:
            assert ready in lines, (role, ready)
            lines[lines.index(ready)] = line
        else:
            assert ready not in lines
            at = next(i for i, ln in enumerate(lines) if ln.startswith(f"# {role}: NOT BOUND"))
            lines.insert(at + 1, line)
    return "\n".join(lines) + "\n"


@dataclass
class Case:
    dialect: str
    log: str
    f: ForeignLog
    run: Path
    native: Path
    got: dict
    want: dict


def _metrics(run: Path) -> dict:
    return json.loads((run / "metrics.json").read_text())


@pytest.fixture(scope="module")
def native_run(tmp_path_factory):
    """The native log's run as a field team has it (no per-frame boxes, no true pose), once per log."""
    d = tmp_path_factory.mktemp("native")
    pipeline = d / "native.toml"
    pipeline.write_text(ZHOU.read_text().replace('gt_boxes = "/ground_truth/boxes"', 'gt_boxes = "/not/recorded/boxes"')
                        .replace('gt_pose = "/ground_truth/boom_pose"', 'gt_pose = "/not/recorded/pose"'))
    runs: dict[str, Path] = {}

    def run(log: str) -> Path:
        if log not in runs:
            fieldeval("run", str(LOGS[log]), "--pipeline", str(pipeline), "--out", str(d / log), "-q")
            runs[log] = d / log
        return runs[log]
    return run


@pytest.fixture(scope="module", params=CASES, ids=[f"{d}-{log}" for d, log in CASES])
def case(request, tmp_path_factory, native_run) -> Case:
    dialect, log = request.param
    d = tmp_path_factory.mktemp(f"{dialect}_{log}")
    f = WRITERS[dialect](LOGS[log], d)
    draft = d / "draft.toml"
    fieldeval("inspect", str(f.path), "--draft-pipeline", str(draft), "--like", str(ZHOU))
    text = draft.read_text()
    for role, topic in DRAFTED[dialect].items():
        assert f'{role} = "{topic}"' in text.splitlines()
    if dialect != "ros1":                                       # TwistStamped, Odometry: bound by the draft
        assert any(ln.startswith("wheels = { topic = ") for ln in text.splitlines())
    draft.write_text(complete_draft(text, f, dialect))
    fieldeval("run", str(f.path), "--pipeline", str(draft), "--truth", str(f.plants_csv), "--truth", str(f.stains_csv),
              "--out", str(d / "run"), "-q")
    native = native_run(log)
    return Case(dialect, log, f, d / "run", native, _metrics(d / "run"), _metrics(native))


def table(run: Path, name: str) -> pd.DataFrame:
    return pd.read_parquet(run / "tables" / f"{name}.parquet")


# --------------------------------------------------------------------------------------
# the figures


def _exact_dialect(c: Case) -> None:
    want, got = c.want, c.got
    for key in ("spray_deviation", "correct_spray", "coverage", "command_agreement"):
        assert_close(want[key], got[key], key, rel=EXACT)
    assert_close({k: v for k, v in want["chemical"].items() if k != "orifice"},
                 {k: v for k, v in got["chemical"].items() if k != "orifice"}, "chemical", rel=EXACT)
    assert_close(want["chemical"]["orifice"], got["chemical"]["orifice"], "chemical.orifice", rel=FLOAT32)
    rec_w, rec_g = want["control"]["recorded"], got["control"]["recorded"]
    for k in ("overall", "mean_pressure_psi", "snr_db"):
        assert_close(rec_w[k], rec_g[k], f"control.recorded.{k}", rel=FLOAT32)


def _per_plant_changes_mm(c: Case) -> dict[str, np.ndarray]:
    """delta_i = d_i (dialect) - d_i (native) of the plants Table 1 pools (evaluated, own band)."""
    a, b = (table(r, "evaluate.plant_deviations").set_index("plant_id") for r in (c.native, c.run))
    own = a.index[a["evaluated"] & (a["n_plants_in_group"] == 1)]
    assert list(own) == list(b.index[b["evaluated"] & (b["n_plants_in_group"] == 1)])
    du = b.loc[own, "d_u_mm"].to_numpy() - a.loc[own, "d_u_mm"].to_numpy()
    dl = b.loc[own, "d_l_mm"].to_numpy() - a.loc[own, "d_l_mm"].to_numpy()
    return {"d_u_mm": du, "d_l_mm": dl, "pooled_mm": np.concatenate([du, dl])}


def edge_bound_mm(c: Case) -> float:
    """How far the ros2 travel error can move a band edge: the travel is off by at most E
    (the written data's max |trapezoid - distance|); the windowed speed by 2E / W, so a
    command timed over the distance L from the plant's far edge + margin to the nozzle moves
    the edge by L x 2E / (W v) with v the slowest trigger speed; the plant's position and the
    band's placement add E each. L = camera_y_m + the longest plant + margin."""
    e_m = float(np.abs(c.f.odometry["s_m"].to_numpy() - c.f.distance["s_m"].to_numpy()).max())
    cfg = load_pipeline(ZHOU)                      # the draft keeps BASE's rig and schedule
    window_s, margin_m = cfg.schedule.speed_window_s, cfg.schedule.margin_m
    length_m = cfg.rig.camera_y_m + float((c.f.plants["y_max_m"] - c.f.plants["y_min_m"]).max()) + margin_m
    v = float(table(c.native, "register.plants")["trigger_speed_m_s"].min())
    return 1e3 * (length_m * 2 * e_m / (window_s * v) + 2 * e_m)


def _ros2_dialect(c: Case) -> None:
    want, got = c.want, c.got
    deltas = _per_plant_changes_mm(c)
    assert np.abs(deltas["pooled_mm"]).max() <= edge_bound_mm(c)
    sd_, sg = want["spray_deviation"], got["spray_deviation"]
    for k in STAT_KEYS:
        w, g, delta = sd_[k], sg[k], deltas[k]
        n = w["n"]
        assert g["n"] == n == delta.size, k
        mean_abs, rms, worst = float(np.abs(delta).mean()), float(np.sqrt((delta ** 2).mean())), float(np.abs(delta).max())
        bounds = {"AE": mean_abs, "mean": mean_abs, "RMSE": rms, "sd": rms * math.sqrt(n / (n - 1)), "ME": worst}
        for stat, bound in bounds.items():
            assert abs(g[stat] - w[stat]) <= bound + 1e-9, (k, stat, w[stat], g[stat], bound)
        for stat in ("ci80", "ci95"):
            for lo_hi in range(2):
                assert abs(g[stat][lo_hi] - w[stat][lo_hi]) <= worst + 1e-9, (k, stat, lo_hi)
        for stat in ("AE", "RMSE", "mean"):
            assert g[stat] == pytest.approx(w[stat], rel=REL_1PC), (k, stat)
    for k in ("n_plants_evaluated", "n_plants_own_band", "n_plants_shared_band"):
        assert sg[k] == sd_[k]
    assert sg["shared_bands"]["n_groups"] == sd_["shared_bands"]["n_groups"]
    assert got["correct_spray"] == want["correct_spray"] and got["coverage"] == want["coverage"]
    for k in ("target_l", "broadcast_l", "saving"):
        assert got["chemical"][k] == pytest.approx(want["chemical"][k], rel=REL_1PC), k
    _ros2_command_agreement(c)


def _ros2_command_agreement(c: Case) -> None:
    """Counts exactly; error statistics within the Bool log-time shift + the largest change
    of a replayed command time (each error = replayed - recorded time, one per matched pair)."""
    w, g = c.want["command_agreement"], c.got["command_agreement"]
    for k, v in w.items():
        if not isinstance(v, dict):
            assert g[k] == v, k
    native = read_native(LOGS[c.log])
    shifts = {t - s for t, _, s, _ in native.valves}
    assert len(shifts) == 1
    shift_ns = shifts.pop()
    rec_w, rec_g = table(c.native, "read.recorded_intervals"), table(c.run, "read.recorded_intervals")
    pd.testing.assert_frame_equal(rec_g, rec_w.assign(t_open_ns=rec_w["t_open_ns"] + shift_ns,
                                                      t_close_ns=rec_w["t_close_ns"] + shift_ns))
    rep_w, rep_g = table(c.native, "schedule.intervals"), table(c.run, "schedule.intervals")
    moved_ns = max(np.abs(rep_g[col].to_numpy() - rep_w[col].to_numpy()).max() for col in ("t_open_ns", "t_close_ns"))
    for side in ("open_error_ms", "close_error_ms"):
        for k in ("mean", "mean_abs", "max_abs"):
            assert abs(g[side][k] - w[side][k]) <= (moved_ns + shift_ns) / 1e6 + 1e-9, (side, k)


def test_headline_figures_equal_the_native_logs(case):
    """Table 1 (n, AE, ME, RMSE, ci80, ci95 of d_u, d_l, pooled), correct spray, coverage,
    chemical saving and command agreement: the module doc's tolerance per dialect and figure."""
    want = case.want
    assert want["spray_deviation"]["pooled_mm"]["n"] > 50 and want["correct_spray"]["n_targets"] > 20   # a real test
    assert case.got["spray_deviation"]["pose_source"] == want["spray_deviation"]["pose_source"] == "encoders"
    assert case.got["detection"] == want["detection"]          # unavailable in both: no per-frame boxes
    if case.dialect == "ros2":
        _ros2_dialect(case)
    else:
        _exact_dialect(case)


# --------------------------------------------------------------------------------------
# the tables read from the dialects are the values written


def test_the_tables_read_are_the_written_values(case):
    f, run = case.f, case.run
    travel = table(run, "read.travel")
    np.testing.assert_array_equal(travel["t_ns"].to_numpy(), f.odometry["t_ns"].to_numpy())        # the wheel stamps
    np.testing.assert_allclose(travel["s_m"].to_numpy(), f.odometry["s_m"].to_numpy(), rtol=0, atol=1e-12)
    assert travel["s_m"].iloc[0] == 0.0
    p = table(run, "read.pressure")
    np.testing.assert_array_equal(p["t_ns"].to_numpy(), f.pressure_pa["t_ns"].to_numpy())
    np.testing.assert_allclose(p["pressure_pa"].to_numpy(), f.pressure_pa["pressure_pa"].to_numpy(), rtol=1e-15)
    if f.valves is not None:
        v = table(run, "read.valves")
        pd.testing.assert_frame_equal(v[["t_ns", *[f"open_{i}" for i in range(f.n_nozzles)]]].reset_index(drop=True),
                                      f.valves, check_dtype=False)
    if case.dialect != "ros2":
        pd.testing.assert_frame_equal(table(run, "read.recorded_intervals"), table(case.native, "read.recorded_intervals"))
    pd.testing.assert_frame_equal(table(run, "read.gt_plants"), f.plants)      # rows from the nearest nozzle
    pd.testing.assert_frame_equal(table(run, "read.gt_stains"), f.stains)
    assert case.got["data_quality"]["signal_checks"] == {}


def test_the_ros1_custom_types_exist_only_in_the_bag():
    """fieldeval's type stores do not know the ROS 1 dialect's types: its reader takes them
    from the bag's connection records."""
    for custom in (WHEEL_TICKS, BOOM_PRESSURE):
        assert custom not in typestore(1).fielddefs and custom not in typestore(2).fielddefs


@pytest.mark.parametrize("log", sorted(LOGS))
def test_the_integrated_speed_leaves_a_quarter_of_the_second_difference(log):
    """Central differences v_k = (x[k+1] - x[k-1]) / 2dt integrated by the trapezoidal rule:
    s_k = dt/2 v_0 + dt (v_1 + ... + v_{k-1}) + dt/2 v_k = x_k - x_0 + (x[k+1] - 2x[k] + x[k-1]) / 4
    at every inner sample (uniform dt), exactly x_k - x_0 at the first and the last. With the
    mean of two 2048-tick encoders the second difference is at most one tick, 0.92 mm: the
    error is <= 0.23 mm and does not accumulate. Forward differences would leave (x[k+1] -
    x[k] - x[1] + x[0]) / 2: half a step's change of displacement, a time shift of dt/2."""
    native = read_native(LOGS[log])
    t, x = native.distance_m()
    assert len(set(np.diff(t).tolist())) == 1                 # the wheel stamps are uniform (50 Hz)
    s = trapezoid_m(t, along_track_speed(t, x))
    err = s - (x - x[0])
    np.testing.assert_allclose(err[1:-1], (x[2:] - 2 * x[1:-1] + x[:-2]) / 4, rtol=0, atol=1e-12)
    assert abs(err[0]) == 0.0 and abs(err[-1]) < 1e-12
    tick_m = 2 * math.pi / native.rig["encoder_ticks_per_rev"] * native.rig["wheel_radius_m"]
    assert np.abs(err).max() <= tick_m / 4 + 1e-12
    fwd = trapezoid_m(t, along_track_speed(t, x, "forward")) - (x - x[0])
    np.testing.assert_allclose(fwd[:-1], (x[1:] - x[:-1] - x[1] + x[0]) / 2, rtol=0, atol=1e-12)


def test_one_bool_topic_per_nozzle_on_change(tmp_path):
    """The ROS 2 dialect's valves: each nozzle publishes its first state and then each change,
    at the original command's log time; the merged table is the native command stream less
    the commands that changed nothing."""
    f = write_ros2_dialect(LOGS["E1"], tmp_path)
    native = read_native(LOGS["E1"])
    cols = [f"open_{i}" for i in range(f.n_nozzles)]
    stream = pd.DataFrame([s for *_, s in native.valves], columns=cols)
    stream.insert(0, "t_ns", [t for t, *_ in native.valves])
    changed = stream[cols].ne(stream[cols].shift()).any(axis=1)
    pd.testing.assert_frame_equal(f.valves, stream[changed].reset_index(drop=True))
    assert f.topics["valves"] == ",".join(NOZZLE_TOPIC.format(i) for i in range(f.n_nozzles))
