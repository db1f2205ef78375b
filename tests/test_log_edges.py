"""Edges of a log in the stage helpers: speed at the first encoder sample, commands and
events at the end of the pose span, coverage of plants, and plants that share a band.
Every expected value is computed by hand in the test."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from fieldeval.evaluation.coverage import coverage_summary, plant_coverage
from fieldeval.evaluation.deviation import band_groups, shared_band_deviations
from fieldeval.stages.actuate import clip_events_to_span
from fieldeval.stages.localize import speed_at
from fieldeval.stages.schedule import clip_to_span

NS = 1_000_000_000


def odo(speed_m_s: float = 0.4, rate_hz: int = 100, duration_s: float = 2.0) -> pd.DataFrame:
    t = np.arange(int(duration_s * rate_hz) + 1) * (NS // rate_hz)
    return pd.DataFrame({"t_ns": t.astype("int64"), "s_m": speed_m_s * t / NS})


def test_speed_at_the_first_sample_looks_ahead_instead_of_returning_zero():
    o = odo()
    v = speed_at(o, [0, 5 * NS // 100, NS, 2 * NS], window_s=0.2)
    assert v[0] == pytest.approx(0.4)          # no history: the window that follows
    assert v[1] == pytest.approx(0.4)          # 50 ms of history < half a window: look ahead
    assert v[2] == pytest.approx(0.4)          # ordinary causal window
    assert v[3] == pytest.approx(0.4)          # last sample: a full window before it


def test_speed_outside_the_encoder_span_is_unknown():
    o = odo()
    v = speed_at(o, [-NS, 3 * NS], window_s=0.2)
    assert np.isnan(v).all()
    short = odo(duration_s=0.05)               # 50 ms of encoders: no window of 0.1 s anywhere
    assert np.isnan(speed_at(short, [0], window_s=0.2)).all()


def test_commands_are_kept_inside_the_pose_span():
    span = {"start_ns": 0, "end_ns": 10 * NS}
    t_open = np.array([1, 9.5, 9.98, 11]) * NS
    t_close = np.array([2, 10.5, 12, 12]) * NS
    o, c, keep, clipped = clip_to_span(t_open, t_close, span, land_after_close_s=0.1)
    # the last moment a close may be issued so that its spray lands by 10 s is 9.9 s
    assert keep.tolist() == [True, True, False, False]
    assert clipped.tolist() == [False, True, False, False]
    assert c[1] == pytest.approx(9.9 * NS)
    assert o[0] == t_open[0] and c[0] == t_close[0]


def test_events_are_cut_where_their_droplets_would_land_after_the_span():
    ev = pd.DataFrame({"nozzle": [0, 1, 2], "t_on_ns": [1 * NS, 9 * NS, 9_990_000_000],
                       "t_off_ns": [2 * NS, 11 * NS, 10_500_000_000]})
    out, counts = clip_events_to_span(ev, {"start_ns": 0, "end_ns": 10 * NS}, flight_s=0.02)
    assert out["t_off_ns"].tolist() == [2 * NS, 9_980_000_000]
    assert counts == {"n_events_clipped_to_span": 1, "n_events_outside_span": 1}


def plants_table(rows: list[tuple[int, int, float, float]]) -> pd.DataFrame:
    return pd.DataFrame([{"plant_id": i, "row": r, "x_min_m": -0.05, "x_max_m": 0.05, "y_min_m": a, "y_max_m": b}
                         for i, r, a, b in rows])


def bands_table(rows: list[tuple[int, float, float]]) -> pd.DataFrame:
    return pd.DataFrame([{"nozzle": n, "t_on_ns": 0, "t_off_ns": 0, "y_start_m": a, "y_end_m": b} for n, a, b in rows])


def test_neighbours_in_one_band_form_a_group_and_its_outer_edges_are_measured():
    plants = plants_table([(0, 0, 1.00, 1.10), (1, 0, 1.20, 1.30), (2, 0, 1.40, 1.50), (3, 0, 2.0, 2.1),
                           (4, 1, 1.00, 1.10), (5, 0, 3.0, 3.1)])
    # one band over plants 0 and 1, a second joining 1 and 2 (a chain), one own band each for 3 and 4
    bands = bands_table([(0, 0.98, 1.22), (0, 1.25, 1.52), (0, 1.99, 2.12), (1, 0.97, 1.11)])
    g = band_groups(plants, bands)
    assert g["n_plants_in_group"].tolist() == [3, 3, 3, 1, 1, 0]
    assert g["n_bands_in_group"].tolist() == [2, 2, 2, 1, 1, 0]
    assert g["group"].tolist()[:3] == [0, 0, 0] and g["group"].iloc[5] == -1
    shared = shared_band_deviations(plants, bands, g)
    assert len(shared) == 1
    row = shared.iloc[0]
    assert (row["n_plants"], row["n_bands"]) == (3, 2)
    assert row["d_l_mm"] == pytest.approx(20.0) and row["d_u_mm"] == pytest.approx(20.0)


def straight_track(duration_s: float = 10.0, speed: float = 0.5, rate_hz: int = 100):
    t = np.arange(int(duration_s * rate_hz) + 1) * (NS // rate_hz)
    return t.astype("int64"), speed * t / NS, np.zeros(len(t))


#: A downward camera 1 m up, f = 200 px, 200 x 100 image centred over the boom: it sees
#: x in [-0.5, 0.5] m and y in [-0.25, 0.25] m around the boom (v grows backwards).
CAMERA = {"width_px": 200, "height_px": 100,
          "ground_to_image": [[200.0, 0.0, 99.5], [0.0, -200.0, 49.5], [0.0, 0.0, 1.0]],
          "view_m": {"x_min_m": -0.5, "x_max_m": 0.5, "y_near_m": -0.25, "y_far_m": 0.25}}


def test_coverage_excludes_plants_cut_by_the_log_start_end_gaps_and_the_image_border():
    t, y, x = straight_track()                     # boom from 0 to 5 m
    frames = t[::10]                               # 10 fps
    plants = plants_table([(0, 0, -0.05, 0.10),    # the boom starts beside it, past its near edge
                           (1, 0, 1.00, 1.20),     # fine
                           (2, 0, 4.90, 5.10),     # beyond the boom's end
                           (3, 0, 2.00, 2.20),     # its pass falls in a lost stretch
                           (4, 0, 3.00, 3.40)])    # 0.4 m long: whole in view for the boom at 3.15-3.25 m
    plants.loc[5] = {"plant_id": 5, "row": 0, "x_min_m": 0.45, "x_max_m": 0.60,   # beyond the image's side
                     "y_min_m": 3.8, "y_max_m": 3.9}
    lost = [[int(3.9 * NS), int(4.1 * NS)]]        # boom at 1.95-2.05 m
    cov = plant_coverage(plants, t, y, x, {"start_ns": 0, "end_ns": int(t[-1])}, frames, CAMERA, 0.01, lost)
    assert cov["reason"].tolist() == ["not_passed_by_boom", "", "not_passed_by_boom", "damaged_gap", "",
                                      "not_fully_seen"]
    assert coverage_summary(cov) == {"n_targets": 6, "n_evaluated": 2,
                                     "not_evaluated": {"not_passed_by_boom": 2, "damaged_gap": 1,
                                                       "not_fully_seen": 1}}


def test_coverage_needs_a_frame_with_the_whole_plant_in_view():
    t, y, x = straight_track()
    plants = plants_table([(0, 0, 1.0, 1.45)])     # 0.45 m of a 0.5 m view: whole only around b = 1.2
    frames_every_s = t[::100]                      # boom at 0, 0.5, 1.0, 1.5 ...: never b in [1.2, 1.25]
    cov = plant_coverage(plants, t, y, x, {"start_ns": 0, "end_ns": int(t[-1])}, frames_every_s, CAMERA, 0.01)
    assert cov["reason"].tolist() == ["not_fully_seen"]
    frames = t[::2]                                # 1 cm steps: some frame has it whole
    cov = plant_coverage(plants, t, y, x, {"start_ns": 0, "end_ns": int(t[-1])}, frames, CAMERA, 0.01)
    assert cov["evaluated"].tolist() == [True]
