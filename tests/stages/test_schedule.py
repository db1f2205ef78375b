"""Unit tests for the schedule stage's helpers (fieldeval/stages/schedule.py).

Expected values are worked out by hand from Zhou et al. 2021 Eq 6-7 (delay and action time,
with the physics of the module docstring: a command issued at t lands as spray at
t + t_e + Y1 + h/v_d) and Nasir et al. 2023 Eq 6-7 (open at d = L/2 ahead, for T = L/v).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fieldeval.stages.localize import distance_at
from fieldeval.stages.schedule import clip_to_span, delay_action_times, distance_trigger_times, merge_intervals

from .stage_tables import constant_speed_odometry, plants_table, zhou_schedule

NS = 1_000_000_000
H = 0.30  # Zhou's nozzle height h (m)


# --- delay_action_times (Zhou Eq 6-7) -------------------------------------------------------

def test_delay_action_hand_computed(zhou_schedule, odometry_0p5, make_plants):
    # decision at t_c = 0.5 s, boom at s = 0.25 m; plant from 0.45 to 0.55 m: y_n = 0.20, y_f = 0.30
    # flight h/v_d = 0.3/8 = 0.0375 s
    # open  = 0.5 + (0.20 - 0.01)/0.5 - 0.045 - 0.0375 - 0.005 = 0.7925 s
    # close = 0.5 + (0.30 + 0.01)/0.5 - 0.030 - 0.0375 - 0.005 = 1.0475 s
    plants = make_plants([0.5], [0.45], [0.55])
    t_open, t_close, v = delay_action_times(plants, odometry_0p5, zhou_schedule, H)
    assert t_open[0] == pytest.approx(0.7925 * NS, abs=1)
    assert t_close[0] == pytest.approx(1.0475 * NS, abs=1)
    assert v[0] == 0.5
    # Eq 7, action time T_a = (L + 2 margin)/v + Y1 - Y2 = 0.12/0.5 + 0.015 = 0.255 s
    assert (t_close[0] - t_open[0]) / NS == pytest.approx(0.255, abs=1e-9)


def test_delay_action_never_before_processing_ends(zhou_schedule, odometry_0p5, make_plants):
    # near edge only 1 cm ahead: the unclamped open (0.4125 s) is before t_c + t_p = 0.53 s
    # close = 0.5 + (0.11 + 0.01)/0.5 - 0.0725 = 0.6675 s
    plants = make_plants([0.5], [0.26], [0.36])
    t_open, t_close, _ = delay_action_times(plants, odometry_0p5, zhou_schedule, H)
    assert t_open[0] == pytest.approx(0.53 * NS, abs=1)
    assert t_close[0] == pytest.approx(0.6675 * NS, abs=1)


def test_delay_action_min_open(odometry_0p5, make_plants):
    p = zhou_schedule(min_open_s=0.5)
    t_open, t_close, _ = delay_action_times(make_plants([0.5], [0.45], [0.55]), odometry_0p5, p, H)
    assert t_close[0] == pytest.approx((0.7925 + 0.5) * NS, abs=1)


def test_delay_action_unknown_speed_is_not_finite(zhou_schedule, odometry_0p5, make_plants):
    """v = NaN cannot be timed: the times come back non-finite for the caller to skip."""
    plants = make_plants([0.5], [0.45], [0.55], speed_m_s=np.nan)
    t_open, t_close, v = delay_action_times(plants, odometry_0p5, zhou_schedule, H)
    assert np.isnan(v[0]) and not np.isfinite(t_open[0]) and not np.isfinite(t_close[0])


@settings(max_examples=60, deadline=None)
@given(v=st.floats(0.1, 2.0), ahead=st.floats(0.3, 1.5), length=st.floats(0.01, 0.3), t_c=st.floats(0.5, 3.0))
def test_delay_action_spray_lands_on_the_margined_box(v, ahead, length, t_c):
    """Physics (module doc): the spray of the open command lands when the nozzle is ``margin``
    before the near edge, that of the close command ``margin`` after the far edge."""
    p = zhou_schedule()
    odo = constant_speed_odometry(v, t_c + (ahead + length + 0.1) / v + 1.0, 0.01)   # long enough to land the close
    s_boom = v * t_c
    plants = plants_table([t_c], [s_boom + ahead], [s_boom + ahead + length], speed_m_s=v)
    t_open, t_close, _ = delay_action_times(plants, odo, p, H)
    flight = H / 8.0
    land_open = t_open + (0.005 + 0.045 + flight) * NS
    land_close = t_close + (0.005 + 0.03 + flight) * NS
    assert distance_at(odo, land_open)[0] == pytest.approx(s_boom + ahead - 0.01, abs=1e-6)
    assert distance_at(odo, land_close)[0] == pytest.approx(s_boom + ahead + length + 0.01, abs=1e-6)


# --- distance_trigger_times (Nasir Eq 6-7) --------------------------------------------------

def test_distance_trigger_hand_computed(zhou_schedule, odometry_0p5, make_plants):
    # plant 0.44..0.54 m, decided at 0.2 s (ready 0.23 s): the first sample with s >= 0.44 is
    # k = 9 (s = 0.45 m, t = 0.9 s); open for L/v = 0.1/0.5 = 0.2 s (Eq 7).
    # A plant whose near edge has already passed (0.0..0.1 m) opens at the first sample after
    # processing: k = 3, t = 0.3 s.
    plants = make_plants([0.2, 0.2], [0.44, 0.0], [0.54, 0.1])
    t_open, t_close, v = distance_trigger_times(plants, odometry_0p5, zhou_schedule)
    np.testing.assert_allclose(t_open, [0.9 * NS, 0.3 * NS], atol=1)
    np.testing.assert_allclose(t_close, [1.1 * NS, 0.5 * NS], atol=1)
    np.testing.assert_allclose(v, [0.5, 0.5], rtol=1e-12)


def test_distance_trigger_min_open(odometry_0p5, make_plants):
    p = zhou_schedule(min_open_s=0.5)
    t_open, t_close, _ = distance_trigger_times(make_plants([0.2], [0.44], [0.54]), odometry_0p5, p)
    assert t_close[0] - t_open[0] == pytest.approx(0.5 * NS, abs=1)


# --- clip_to_span ---------------------------------------------------------------------------

def test_clip_to_span_hand_computed():
    # span 0..3 s, last droplets land 0.0625 s after the close: a close must be <= 2.9375 s
    span = {"start_ns": 0, "end_ns": 3 * NS}
    t_open = np.array([1.0, 2.9, 2.95, -0.5, -0.2]) * NS
    t_close = np.array([1.5, 3.2, 3.1, -0.1, 0.4]) * NS
    o, c, keep, clipped = clip_to_span(t_open, t_close, span, 0.0625)
    assert keep.tolist() == [True, True, False, False, True]
    assert clipped.tolist() == [False, True, False, False, False]
    np.testing.assert_allclose(o[keep], np.array([1.0, 2.9, 0.0]) * NS)
    np.testing.assert_allclose(c[keep], np.array([1.5, 2.9375, 0.4]) * NS)


# --- merge_intervals ------------------------------------------------------------------------

def test_merge_intervals_hand_made():
    cmds = pd.DataFrame({"nozzle": [1, 0, 0, 0, 1, 0],
                         "t_open_ns": [5, 10, 0, 20, 7, 4],
                         "t_close_ns": [6, 15, 4, 25, 9, 8]})
    got = merge_intervals(cmds)
    # nozzle 0: [0,4] touches [4,8] -> [0,8]; [10,15]; [20,25]. nozzle 1: [5,6], [7,9]
    assert got.to_dict("list") == {"nozzle": [0, 0, 0, 1, 1], "t_open_ns": [0, 10, 20, 5, 7],
                                   "t_close_ns": [8, 15, 25, 6, 9], "n_plants": [2, 1, 1, 1, 1]}
    assert all(str(t) == "int64" for t in got.dtypes)


def test_merge_intervals_empty():
    got = merge_intervals(pd.DataFrame({"nozzle": [], "t_open_ns": [], "t_close_ns": []}))
    assert list(got.columns) == ["nozzle", "t_open_ns", "t_close_ns", "n_plants"] and len(got) == 0


def _points(opens, closes) -> set[int]:
    """Closed integer intervals as points of the doubled grid: [a, b] -> {2a, ..., 2b}, so
    that touching intervals share a point and intervals with a gap do not."""
    return {x for a, b in zip(opens, closes) for x in range(2 * a, 2 * b + 1)}


intervals = st.lists(st.tuples(st.integers(0, 3), st.integers(0, 60), st.integers(0, 12)), max_size=25)


@settings(max_examples=200, deadline=None)
@given(intervals)
def test_merge_intervals_properties(rows):
    cmds = pd.DataFrame([(n, o, o + d) for n, o, d in rows], columns=["nozzle", "t_open_ns", "t_close_ns"])
    got = merge_intervals(cmds.astype("int64"))
    assert got["n_plants"].sum() == len(cmds)
    assert got["nozzle"].is_monotonic_increasing
    for nozzle in range(4):
        g = got[got["nozzle"] == nozzle]
        c = cmds[cmds["nozzle"] == nozzle]
        o, e = g["t_open_ns"].to_numpy(), g["t_close_ns"].to_numpy()
        assert (o <= e).all()
        assert (o[1:] > e[:-1]).all()  # sorted and disjoint: not even touching
        assert _points(o, e) == _points(c["t_open_ns"], c["t_close_ns"])  # exactly the union
        for a, b, n in zip(o, e, g["n_plants"]):  # each merged interval counts the inputs inside it
            assert n == ((c["t_open_ns"] >= a) & (c["t_close_ns"] <= b)).sum()
