"""The survey's along-track origin estimated from the registered plants (issue 20 point 3):
fieldeval/evaluation/survey_offset.py on synthetic plants with a known offset, and end to end on
sample_logs/zhou2021_E1.mcap with its ground truth handed over as a survey whose origin is off
by a known distance."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from foreign_log import write_foreign_log

from fieldeval.evaluation.survey_offset import disagreement, estimate_offset, survey_offset

ROOT = Path(__file__).resolve().parent.parent
ZHOU = ROOT / "pipelines" / "zhou2021.toml"
E1 = ROOT / "sample_logs" / "zhou2021_E1.mcap"
GATE_M = 0.1
NOISE_M = 0.002


def field(seed: int, n_rows: int = 4, length_m: float = 20.0) -> tuple[np.ndarray, np.ndarray]:
    """Surveyed plant centres and rows: gaps of 0.3..0.7 m along each row, 0.2 m plants."""
    rng = np.random.default_rng(seed)
    c, r = [], []
    for row in range(n_rows):
        y = np.cumsum(rng.uniform(0.3, 0.7, int(length_m / 0.3)))
        y = y[y < length_m]
        c.append(y)
        r.append(np.full(len(y), row))
    return np.concatenate(c), np.concatenate(r)


def seen(sv_c: np.ndarray, sv_r: np.ndarray, offset_m: float, seed: int, missed: float = 0.0,
         n_extra: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """What a replay registers: each surveyed plant at ``c - offset`` plus Gaussian noise
    (NOISE_M), a fraction ``missed`` not at all, and ``n_extra`` weeds placed more than the gate
    away from every surveyed plant of their row."""
    rng = np.random.default_rng(seed)
    keep = rng.uniform(size=len(sv_c)) >= missed
    c = sv_c[keep] - offset_m + rng.normal(0, NOISE_M, keep.sum())
    r = sv_r[keep]
    extra_c, extra_r = [], []
    while len(extra_c) < n_extra:
        y, row = rng.uniform(0, sv_c.max()), int(rng.integers(0, sv_r.max() + 1))
        if np.abs(sv_c[sv_r == row] - offset_m - y).min() > 2 * GATE_M:
            extra_c.append(y)
            extra_r.append(row)
    return np.r_[c, extra_c], np.r_[r, extra_r].astype(np.int64)


def test_a_known_offset_is_recovered_despite_noise_missed_plants_and_weeds():
    sv_c, sv_r = field(1)
    reg_c, reg_r = seen(sv_c, sv_r, 0.237, seed=2, missed=0.2, n_extra=15)
    n_seen = len(reg_c) - 15
    got = estimate_offset(reg_c, reg_r, sv_c, sv_r, gate_m=GATE_M)
    assert got["available"] and got["n_matched"] == n_seen          # every seen plant, no weed
    # the median of n_seen ~ 130 N(0, 2 mm) differences: standard error ~ 1.25 * 2 / sqrt(130) = 0.2 mm;
    # 1 mm is 5 of them
    assert got["offset_m"] == pytest.approx(0.237, abs=0.001)
    # the residual is the noise's RMS about the median: 2 mm within 20 % (a chi-square of ~130 values)
    assert got["residual_mm"] == pytest.approx(NOISE_M * 1000, rel=0.2)
    assert abs(got["trend_mm_per_m"]) < 0.1                         # no scale error was put in


def test_regular_rows_do_not_lock_onto_the_neighbouring_plant():
    """Plants every 0.5 m inside a +-1 m window: shifting by one gap matches all but the last
    plant of each row, the true offset all of them."""
    sv_c = np.tile(np.arange(1.0, 11.0, 0.5), 3)
    sv_r = np.repeat(np.arange(3), 20)
    got = estimate_offset(sv_c - 0.3, sv_r, sv_c, sv_r, gate_m=GATE_M)
    assert got["offset_m"] == pytest.approx(0.3, abs=1e-12) and got["n_matched"] == 60 and got["residual_mm"] < 1e-9


def test_a_scale_error_shows_as_a_trend_not_as_an_offset():
    """Odometry that reads 1 % long (slip): the registered plants are at 1.01 c, so the
    difference c - 1.01 c = -10 mm per m of true travel, i.e. -10 / 1.01 mm per m of the
    odometry's travel (the trend is against the registered position), and no constant offset."""
    sv_c, sv_r = field(3, length_m=8.0)
    got = estimate_offset(sv_c * 1.01, sv_r, sv_c, sv_r, gate_m=GATE_M)
    assert got["trend_mm_per_m"] == pytest.approx(-10.0 / 1.01, rel=1e-9)   # exact: the differences are linear in c
    assert got["n_matched"] == len(sv_c)                              # 8 m x 1 % = 80 mm < the gate


def _plain_scores(reg_c, reg_row, sv_c, sv_row, cand, gate_m):
    """The vote by brute force: every candidate against every registered plant of every row."""
    score = np.zeros(len(cand), np.int64)
    for k, c in enumerate(cand):
        for x, r in zip(reg_c, reg_row):
            cs = sv_c[sv_row == r]
            score[k] += bool(len(cs)) and bool(np.min(np.abs(cs - (x + c))) <= gate_m)
    return score


@pytest.mark.parametrize("seed", range(6))
def test_the_vote_by_binary_search_equals_brute_force(seed):
    """Issue 22: the candidate vote grew with (registered x surveyed plants) per row (+20 MiB
    on the 16x benchmark log); the pair search must give the brute-force scores exactly."""
    from fieldeval.evaluation import survey_offset as so

    rng = np.random.default_rng(seed)
    sv_c = np.sort(rng.uniform(0, 12, 60))
    sv_row = rng.integers(0, 3, 60)
    keep = rng.random(60) > 0.15                                  # missed plants
    reg_c = np.r_[sv_c[keep] - 0.13 + rng.normal(0, 0.004, keep.sum()), rng.uniform(0, 12, 6)]   # + weeds
    reg_row = np.r_[sv_row[keep], rng.integers(0, 4, 6)]           # a row the survey lacks
    gate = 0.05
    sv = {int(r): np.sort(sv_c[sv_row == r]) for r in np.unique(sv_row)}
    reg_of, d = so._pairs_within(reg_c, reg_row, sv, so.WINDOW_M + gate)
    cand = np.unique(d[np.abs(d) <= so.WINDOW_M])
    assert len(cand) > 50
    np.testing.assert_array_equal(so._scores(reg_of, d, cand, gate), _plain_scores(reg_c, reg_row, sv_c, sv_row, cand, gate))
    assert estimate_offset(reg_c, reg_row, sv_c, sv_row, gate_m=gate)["offset_m"] == pytest.approx(0.13, abs=0.003)


def test_the_vote_at_its_edges_nan_centre_single_plant_and_no_pair_in_reach():
    """A NaN registered centre finds no partner (as in the brute force); one plant each side
    still gives its offset; a survey out of reach of every registered plant gives none."""
    from fieldeval.evaluation import survey_offset as so

    reg, row = np.array([np.nan, 2.0, 5.0]), np.array([0, 0, 0])
    sv_c, sv_row = np.array([2.1, 5.1]), np.array([0, 0])
    sv = {0: np.sort(sv_c)}
    reg_of, d = so._pairs_within(reg, row, sv, so.WINDOW_M + 0.05)
    assert 0 not in reg_of
    cand = np.unique(d[np.abs(d) <= so.WINDOW_M])
    np.testing.assert_array_equal(so._scores(reg_of, d, cand, 0.05), _plain_scores(reg, row, sv_c, sv_row, cand, 0.05))
    one = estimate_offset(np.array([3.0]), np.array([1]), np.array([3.2]), np.array([1]), gate_m=0.05)
    assert one["offset_m"] == pytest.approx(0.2) and one["n_matched"] == 1
    far = estimate_offset(np.array([3.0]), np.array([1]), np.array([9.0]), np.array([1]), gate_m=0.05)
    assert far["available"] is False and "within" in far["reason"]


def test_edges_no_plants_one_plant_window_edge_other_row():
    one_c, one_r = np.array([2.5]), np.array([1])
    assert estimate_offset([], [], one_c, one_r, gate_m=GATE_M) == {"available": False, "reason": "no registered plants"}
    assert estimate_offset(one_c, one_r, [], [], gate_m=GATE_M) == {"available": False, "reason": "no surveyed plants"}
    got = estimate_offset(np.array([2.5]), one_r, np.array([2.625]), one_r, gate_m=GATE_M)
    assert got == {"available": True, "offset_m": 0.125, "residual_mm": 0.0, "n_matched": 1, "trend_mm_per_m": None}
    # exactly at the window's edge (3.5 - 2.5 = 1.0 in binary too) is inside; just beyond it, outside
    at_edge = estimate_offset(np.array([2.5]), one_r, np.array([3.5]), one_r, gate_m=GATE_M, window_m=1.0)
    assert at_edge["offset_m"] == 1.0 and at_edge["n_matched"] == 1
    beyond = estimate_offset(np.array([2.5]), one_r, np.array([3.5]), one_r, gate_m=GATE_M, window_m=0.999)
    assert beyond == {"available": False, "reason": "no registered plant lies within 0.999 m of a surveyed plant of its row"}
    # a plant of another row is no partner
    assert not estimate_offset(np.array([2.5]), np.array([0]), np.array([2.5]), one_r, gate_m=GATE_M)["available"]


def test_window_edge_with_noise_and_neighbours():
    """An offset of 0.99 m in a +-1 m window, with noisy rows: every candidate of the true
    offset that the noise pushes past 1 m is lost, the others still win."""
    sv_c, sv_r = field(4)
    reg_c, reg_r = seen(sv_c, sv_r, 0.99, seed=5)
    got = estimate_offset(reg_c, reg_r, sv_c, sv_r, gate_m=GATE_M, window_m=1.0)
    assert got["offset_m"] == pytest.approx(0.99, abs=0.001) and got["n_matched"] == len(sv_c)   # as above: 5 SE


def _tables(sv_c: np.ndarray, sv_r: np.ndarray, reg_r: np.ndarray) -> tuple[pd.DataFrame, pd.DataFrame]:
    surveyed = pd.DataFrame({"plant_id": np.arange(len(sv_c)), "row": sv_r, "x_min_m": 0.0, "x_max_m": 0.1,
                             "y_min_m": sv_c - 0.1, "y_max_m": sv_c + 0.1})
    return pd.DataFrame({"nozzle": reg_r}), surveyed


def test_report_declared_estimated_and_tolerance():
    sv_c, sv_r = field(6)
    reg_c, reg_r = seen(sv_c, sv_r, -0.05, seed=7)
    registered, surveyed = _tables(sv_c, sv_r, reg_r)
    r = survey_offset(registered, reg_c, surveyed, declared_m=12.5, margin_m=0.01, truth_source="survey")
    assert r["gate_m"] == pytest.approx(0.1)                  # half the 0.2 m plants' median length
    assert r["estimated_m"] == pytest.approx(12.45, abs=0.001) and r["difference_mm"] == pytest.approx(-50, abs=1)
    assert (r["n_registered"], r["n_surveyed"], r["n_matched"]) == (len(sv_c), len(sv_c), len(sv_c))
    assert r["tolerance_mm"] == 10.0 and r["agrees"] is False
    line = disagreement(r)
    assert "\n" not in line and "[survey].boom_start_y_m = 12.5000 m" in line and "y = 12.45" in line
    assert "not applied" in line
    # a margin of 0 (Nasir's pipeline): the estimate's own noise (2 SE) is the tolerance, not 0
    r0 = survey_offset(registered, reg_c + r["difference_mm"] / 1000, surveyed, 12.5, 0.0, "log")
    assert r0["tolerance_mm"] == pytest.approx(2 * r0["residual_mm"] / np.sqrt(r0["n_matched"]))
    assert abs(r0["difference_mm"]) < r0["tolerance_mm"] and r0["agrees"] and disagreement(r0) is None
    assert survey_offset(registered.iloc[:0], reg_c[:0], surveyed, 0.0, 0.01, "log")["available"] is False


# ----------------------------------------------------------------------------- end to end

SHIFT_M = 0.15


def _run(tmp_path: Path, name: str, truth: list[Path], survey: str) -> tuple[dict, list[str]]:
    """fieldeval run of E1 without its true pose (the boom track is then the odometry, as a
    field team has it), with the survey files and ``[survey]`` keys given."""
    toml = tmp_path / f"{name}.toml"
    toml.write_text(ZHOU.read_text().replace('gt_pose = "/ground_truth/boom_pose"', 'gt_pose = "/not/recorded/pose"')
                    + ("\n[survey]\n" + survey if survey else ""))
    args = [a for p in truth for a in ("--truth", str(p))]
    proc = subprocess.run([sys.executable, "-m", "fieldeval.cli", "run", str(E1), "--pipeline", str(toml),
                           "--out", str(tmp_path / name), "-q", *args], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    m = json.loads((tmp_path / name / "metrics.json").read_text())
    return m, [ln for ln in proc.stderr.splitlines() if ln.startswith("fieldeval: warning: ") and "survey origin:" in ln]


def test_a_survey_off_by_a_known_distance_is_recovered_and_warned(tmp_path):
    f = write_foreign_log(E1, tmp_path / "survey", survey_origin_m=(0.0, SHIFT_M))   # the team's y = field y + 0.15
    wrong, warned = _run(tmp_path, "wrong", [f.plants_csv, f.stains_csv], "boom_start_y_m = 0.0\n")
    right, quiet = _run(tmp_path, "right", [f.plants_csv, f.stains_csv], f"boom_start_y_m = {SHIFT_M}\n")
    log, _ = _run(tmp_path, "log", [], "")
    w, r, g = wrong["survey_offset"], right["survey_offset"], log["survey_offset"]
    assert wrong["spray_deviation"]["pose_source"] == "encoders"
    assert (w["truth_source"], w["declared_m"], g["truth_source"]) == ("survey", 0.0, "log")
    # The estimate is the registration's own along-track error on E1 (centres from
    # pixel-quantised boxes through the encoder odometry): measured +0.21 mm, residual 0.56 mm
    # over 56 plants. "A few millimetres" (issue 20): 3 mm.
    assert w["estimated_m"] == pytest.approx(SHIFT_M, abs=0.003) and w["n_matched"] == w["n_surveyed"] == 56
    assert abs(r["difference_mm"]) < 3.0 and r["estimated_m"] == pytest.approx(SHIFT_M, abs=0.003)
    assert abs(g["difference_mm"]) < 3.0 and g["declared_m"] == 0.0
    # the same registered plants against the same survey moved by 0.15 m: the same pairs, the
    # difference moves by exactly 150 mm (up to the rounding of the shifted coordinates, ~1e-12 mm)
    assert w["difference_mm"] - r["difference_mm"] == pytest.approx(SHIFT_M * 1000, abs=1e-6)
    assert r["difference_mm"] == pytest.approx(g["difference_mm"], abs=1e-6) and r["residual_mm"] < 2.0
    assert (w["agrees"], r["agrees"], g["agrees"]) == (False, True, True)
    assert len(warned) == 1 and not quiet, warned
    assert "[survey].boom_start_y_m = 0.0000 m" in warned[0] and "+150." in warned[0] and "not applied" in warned[0]
    # reported only: the wrong origin is not corrected. The replay's bands do not depend on the
    # survey and every plant still overlaps its own band, so d_l = y_min - y_start moves by
    # exactly +150 mm (rounding as above)
    assert wrong["spray_deviation"]["d_l_mm"]["n"] == right["spray_deviation"]["d_l_mm"]["n"]
    assert wrong["spray_deviation"]["d_l_mm"]["mean"] == pytest.approx(right["spray_deviation"]["d_l_mm"]["mean"]
                                                                       + SHIFT_M * 1000, abs=1e-6)
