"""End to end in another dialect (issue 20): the native sample log rewritten the way a typical
ROS 2 sprayer records a field run (tests/foreign_log.py: Odometry travel, UInt8MultiArray valves
without a header, Float32 pressure in bar, other topic names, no ground truth and no metadata
in the log), drafted with ``fieldeval inspect --draft-pipeline``, its pressure unit added by
hand, run with the survey as CSV files: the same headline metrics as the native log's run.

The native run is the one a field team can compare with: without the per-frame boxes and the
true boom pose, which the foreign log does not have either (so both place the bands on the
odometry and neither reports detection scores).

Tolerances, per figure, and why they are not all zero:
- spray_deviation (Table 1 statistics), correct_spray, coverage, command_agreement and the
  hydraulic chemical volumes: equal to 1e-9 (relative). The Odometry positions are float64
  copies of mean(left, right) x radius, so the along-track distance is the native one up to
  the rounding of a path-length sum (~1e-15 m); the valve samples keep their times exactly;
  the survey CSV holds the JSON's numbers with repr(), exact; the hydraulic model does not
  read the recorded pressure.
- chemical.orifice (the orifice law at the recorded pressure) and the recorded pressure's
  control indices: 1e-6 relative. The pressure went through float32 bar: each sample rounds
  by at most 2^-24 ~ 6e-8 relative (the orifice flow, ~ sqrt(P), half of that); the indices
  integrate the error against the set point, and where that error is near zero (an index of
  1e-7 psi^2 s) its relative change is larger, so they are compared where they are summed over
  the run (overall, mean pressure, SNR), not event by event.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from foreign_log import FOREIGN_TOPICS, write_foreign_log

ROOT = Path(__file__).resolve().parent.parent
ZHOU = ROOT / "pipelines" / "zhou2021.toml"
E1 = ROOT / "sample_logs" / "zhou2021_E1.mcap"
EXACT = 1e-9
FLOAT32_BAR = 1e-6


def fieldeval(*args: str) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "fieldeval.cli", *args], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return proc


def close(a, b, rel: float, where: str = "") -> None:
    """Every number of ``a`` and ``b`` (nested dicts / lists) equal within ``rel``; the rest equal."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (where, sorted(a), sorted(b) if isinstance(b, dict) else b)
        for k in a:
            close(a[k], b[k], rel, f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            close(x, y, rel, f"{where}[{i}]")
    elif isinstance(a, float) and not isinstance(b, bool):
        assert b == pytest.approx(a, rel=rel, abs=1e-12), where
    else:
        assert a == b, where


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("dialect")
    f = write_foreign_log(E1, d)            # plants CSV without rows: the reader takes the nearest nozzle
    draft = d / "draft.toml"
    fieldeval("inspect", str(f.path), "--draft-pipeline", str(draft), "--like", str(ZHOU))
    text = draft.read_text()
    ready = (f'# pressure = {{ topic = "{FOREIGN_TOPICS["pressure"]}", type = "std_msgs/msg/Float32", '
             'field = "data", unit = "?" }')
    assert ready in text.splitlines()
    draft.write_text(text.replace(ready, ready[2:].replace('unit = "?"', 'unit = "bar"')))   # what the user does
    fieldeval("run", str(f.path), "--pipeline", str(draft), "--truth", str(f.plants_csv),
              "--truth", str(f.stains_csv), "--out", str(d / "foreign"), "-q")
    native = d / "native.toml"   # the native log as a field team has it: no per-frame boxes, no true pose
    native.write_text(ZHOU.read_text().replace('gt_boxes = "/ground_truth/boxes"', 'gt_boxes = "/not/recorded/boxes"')
                      .replace('gt_pose = "/ground_truth/boom_pose"', 'gt_pose = "/not/recorded/pose"'))
    fieldeval("run", str(E1), "--pipeline", str(native), "--out", str(d / "native"), "-q")
    load = lambda p: json.loads((p / "metrics.json").read_text())   # noqa: E731
    return f, d / "foreign", d / "native", load(d / "foreign"), load(d / "native")


def test_headline_metrics_equal_the_native_logs(runs):
    _, _, _, got, want = runs
    assert want["spray_deviation"]["pooled_mm"]["n"] > 50 and want["correct_spray"]["n_targets"] > 20  # a real test
    for key in ("spray_deviation", "correct_spray", "coverage", "command_agreement"):
        close(want[key], got[key], EXACT, key)
    close({k: v for k, v in want["chemical"].items() if k != "orifice"},
          {k: v for k, v in got["chemical"].items() if k != "orifice"}, EXACT, "chemical")
    close(want["chemical"]["orifice"], got["chemical"]["orifice"], FLOAT32_BAR, "chemical.orifice")
    rec_w, rec_g = want["control"]["recorded"], got["control"]["recorded"]
    close(rec_w["overall"], rec_g["overall"], FLOAT32_BAR, "control.recorded.overall")
    for k in ("mean_pressure_psi", "snr_db"):
        close(rec_w[k], rec_g[k], FLOAT32_BAR, f"control.recorded.{k}")
    assert rec_w["n_events"] == rec_g["n_events"] > 0 and "events" not in rec_w   # the rows: control.events
    assert got["spray_deviation"]["pose_source"] == want["spray_deviation"]["pose_source"]
    assert got["detection"] == want["detection"]         # unavailable in both: no per-frame boxes


def test_the_tables_read_from_the_foreign_log_are_the_written_values(runs):
    f, foreign, native, _, _ = runs

    def table(run: Path, name: str) -> pd.DataFrame:
        return pd.read_parquet(run / "tables" / f"{name}.parquet")

    odo = table(foreign, "localize.odometry")
    np.testing.assert_array_equal(odo["t_ns"].to_numpy(), f.odometry["t_ns"].to_numpy())       # the wheel stamps
    np.testing.assert_allclose(odo["s_m"].to_numpy(), f.odometry["s_m"].to_numpy(), rtol=0, atol=1e-12)
    assert odo["s_m"].iloc[0] == 0.0                                                       # first sample: origin
    p = table(foreign, "read.pressure")
    np.testing.assert_array_equal(p["t_ns"].to_numpy(), f.pressure_pa["t_ns"].to_numpy())
    np.testing.assert_allclose(p["pressure_pa"].to_numpy(), f.pressure_pa["pressure_pa"].to_numpy(), rtol=1e-15)
    pd.testing.assert_frame_equal(table(foreign, "read.recorded_intervals"), table(native, "read.recorded_intervals"))
    plants = table(foreign, "read.gt_plants")
    pd.testing.assert_frame_equal(plants, f.plants)             # rows from the nearest nozzle = the simulator's rows
    pd.testing.assert_frame_equal(table(foreign, "read.gt_stains"), f.stains)


def test_a_foreign_log_cut_in_the_middle_salvages_with_its_bindings(runs, tmp_path):
    """The edge a field log meets most: recording stopped mid-write. The cut rewrite salvages
    with the same bindings and survey; plants past the cut are counted as not passed by the
    boom, and a plant judged in both runs has the same d_u / d_l unless its band or speed
    window touches the cut (the last second of travel is left out of the comparison)."""
    f, foreign, _, full, _ = runs
    cut = tmp_path / "cut.mcap"
    data = f.path.read_bytes()
    cut.write_bytes(data[: len(data) * 6 // 10])
    draft = foreign.parent / "draft.toml"
    proc = subprocess.run([sys.executable, "-m", "fieldeval.cli", "run", str(cut), "--pipeline", str(draft), "--truth",
                           str(f.plants_csv), "--truth", str(f.stains_csv), "--out", str(tmp_path / "o"), "-q"],
                          capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 2 and "rerun with --salvage" in proc.stderr and "Traceback" not in proc.stderr
    fieldeval("run", str(cut), "--pipeline", str(draft), "--truth", str(f.plants_csv), "--truth", str(f.stains_csv),
              "--out", str(tmp_path / "o"), "-q", "--salvage")
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    cov = m["coverage"]
    assert m["data_quality"]["damage"]["damaged"] is True
    assert cov["n_targets"] == full["coverage"]["n_targets"]                       # the survey is whole
    assert 0 < cov["n_evaluated"] < full["coverage"]["n_evaluated"]
    assert cov["n_targets"] - cov["n_evaluated"] == sum(cov["not_evaluated"].values())
    odo = pd.read_parquet(tmp_path / "o" / "tables" / "localize.odometry.parquet")
    s_end = float(odo["s_m"].iloc[-1])
    assert s_end < float(pd.read_parquet(foreign / "tables" / "localize.odometry.parquet")["s_m"].iloc[-1])
    a = pd.read_parquet(tmp_path / "o" / "tables" / "evaluate.plant_deviations.parquet").set_index("plant_id")
    b = pd.read_parquet(foreign / "tables" / "evaluate.plant_deviations.parquet").set_index("plant_id")
    a = a[a["evaluated"]]
    assert len(a) == cov["n_evaluated"]
    plants = pd.read_parquet(tmp_path / "o" / "tables" / "read.gt_plants.parquet").set_index("plant_id")
    assert (plants.loc[a.index, "y_max_m"] < s_end).all()                       # nothing judged past the travel
    early = a.index[a["y_end_m"] < s_end - 1.0]
    assert len(early) >= 5
    for col in ("d_u_mm", "d_l_mm"):
        np.testing.assert_allclose(a.loc[early, col].to_numpy(float), b.loc[early, col].to_numpy(float), rtol=0, atol=1e-9)
