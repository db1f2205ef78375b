"""Unit tests for the register stage's helpers (fieldeval/stages/register.py): frame-by-frame
association of ground detections into plants, the nozzle zones (Nasir et al. 2023, Fig 4) and
the decision observation at Zhou et al. 2021's reference line. ``_plant_record`` is private
(no public name exists); it is tested here all the same."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fieldeval.stages.register import associate, group_median, nozzle_for, plant_records

from .stage_tables import ground_detections


def test_two_plants_keep_their_tracks_in_any_input_order(make_detections):
    gd = make_detections([
        (0, 0.0, 0.1, 0.00, 0.10), (0, 0.5, 0.6, 0.00, 0.10),   # A, B
        (1, 0.5, 0.6, 0.01, 0.11), (1, 0.0, 0.1, 0.01, 0.11),   # B, A (swapped in the input)
        (2, 0.0, 0.1, 0.02, 0.12), (2, 1.0, 1.1, 0.50, 0.60),   # A, and a new plant C
    ])
    assert associate(gd, match_distance_m=0.05).tolist() == [0, 1, 1, 0, 0, 2]


def test_border_cut_box_joins_by_overlap_over_the_smaller_area(make_detections):
    # the cut box lies inside the whole one: overlap / smaller area = 1 (IoU would be 0.2)
    gd = make_detections([(0, 0.0, 0.1, 0.00, 0.10), (1, 0.0, 0.1, 0.08, 0.10)])
    assert associate(gd, match_distance_m=0.01).tolist() == [0, 0]


def test_distance_fallback(make_detections):
    # no overlap; centres (0.05, 0.05) and (0.05, 0.15): 0.10 m apart
    gd = make_detections([(0, 0.0, 0.1, 0.00, 0.10), (1, 0.0, 0.1, 0.10001, 0.20)])
    assert associate(gd, match_distance_m=0.11).tolist() == [0, 0]
    assert associate(gd, match_distance_m=0.09).tolist() == [0, 1]
    # the same across track: boxes 5 mm apart, centres 0.105 m apart
    gd = make_detections([(0, 0.0, 0.1, 0.00, 0.10), (1, 0.105, 0.205, 0.00, 0.10)])
    assert associate(gd, match_distance_m=0.11).tolist() == [0, 0]
    assert associate(gd, match_distance_m=0.1).tolist() == [0, 1]


def test_one_detection_per_track_best_overlap_wins(make_detections):
    # frame 1: the first detection overlaps A by 0.5, the second by 1.0: the second joins A
    gd = make_detections([(0, 0.0, 0.1, 0.00, 0.10), (1, 0.0, 0.1, 0.05, 0.15), (1, 0.0, 0.1, 0.00, 0.10)])
    assert associate(gd, match_distance_m=0.05).tolist() == [0, 1, 0]


def test_a_box_outside_the_odometry_is_a_track_of_its_own(make_detections):
    # frame 1: a box with no position along track (NaN: before the encoder's first stamp) and an
    # infinite one neither join the plant of frame 0 nor take its place; frame 2 joins it again
    gd = make_detections([(0, 0.0, 0.1, 0.00, 0.10), (1, 0.0, 0.1, np.nan, np.nan), (1, 0.0, 0.1, 0.0, np.inf),
                          (2, 0.0, 0.1, 0.01, 0.11), (3, 0.0, 0.1, np.nan, 0.11)])
    assert associate(gd, match_distance_m=0.05).tolist() == [0, 1, 2, 0, 3]


def test_ties_go_to_the_first_detection_in_input_order(make_detections):
    gd = make_detections([(0, 0.0, 0.1, 0.0, 0.1), (1, 0.0, 0.1, 0.0, 0.1), (1, 0.0, 0.1, 0.0, 0.1)])
    assert associate(gd, match_distance_m=0.05).tolist() == [0, 0, 1]


boxes = st.lists(st.tuples(st.integers(0, 5), st.floats(0, 1), st.floats(0.01, 0.2),
                           st.floats(0, 1), st.floats(0.01, 0.2)), max_size=30)


@settings(max_examples=150, deadline=None)
@given(boxes, st.floats(0.01, 0.5))
def test_association_properties(rows, match_distance_m):
    gd = ground_detections([(f, x, x + w, s, s + h) for f, x, w, s, h in rows])
    track = associate(gd, match_distance_m)
    assert len(track) == len(gd) and (track >= 0).all()
    for f in gd["frame_index"].unique():  # one detection per track per frame
        t = track[(gd["frame_index"] == f).to_numpy()]
        assert len(set(t)) == len(t)
    # ids are 0..n-1, numbered in order of first sight (frame, then input order)
    order = gd.assign(track=track).reset_index().sort_values(["frame_index", "index"])["track"]
    first_seen = list(dict.fromkeys(order))
    assert first_seen == list(range(len(first_seen)))


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(-0.01, 0.01), st.floats(-0.01, 0.01)), min_size=1, max_size=12))
def test_a_still_plant_is_one_track(jitter):
    """A plant does not move in the odometry frame: jittered boxes of it stay one track."""
    gd = ground_detections([(k, 0.3 + dx, 0.4 + dx, 1.0 + ds, 1.1 + ds) for k, (dx, ds) in enumerate(jitter)])
    assert set(associate(gd, match_distance_m=0.05).tolist()) == {0}


def test_nozzle_for_nearest_zone():
    # zone boundaries halfway between nozzles (Nasir Fig 4); an exact tie goes to the lower index
    assert nozzle_for(np.array([-0.3, 0.2, 0.3, 1.0, -0.25]), [-0.5, 0.0, 0.5]).tolist() == [0, 1, 2, 2, 0]


def test_plant_record_trigger_and_causal_extent():
    obs = pd.DataFrame({
        "frame_index": [0, 1, 2, 3], "truncated": [True, False, False, False],
        "y_max_px": [300.0, 100.0, 250.0, 400.0], "stamp_ns": [10, 20, 30, 40], "speed_m_s": [0.4, 0.5, 0.6, 0.7],
        "x_min_m": [0.0, 0.10, 0.12, 0.50], "x_max_m": [0.1, 0.20, 0.24, 0.90],
        "s_near_m": [1.0, 1.10, 1.14, 2.00], "s_far_m": [1.2, 1.20, 1.26, 3.00],
    })
    rec = _one_plant(obs)
    # the truncated frame 0 is ignored; frame 2 is the first untruncated one past the line;
    # the extent is the median of the untruncated frames up to it (1 and 2), the "_all" one of 1-3
    assert (rec["trigger_frame"], rec["trigger_stamp_ns"], rec["trigger_speed_m_s"]) == (2, 30, 0.6)
    assert (rec["n_observations"], rec["n_untruncated"], rec["first_frame"], rec["last_frame"]) == (4, 3, 0, 3)
    got = [rec[k] for k in ("x_min_m", "x_max_m", "s_near_m", "s_far_m", "s_near_all_m", "s_far_all_m")]
    assert got == pytest.approx([0.11, 0.22, 1.12, 1.23, 1.14, 1.26], abs=1e-12)


def test_plant_record_never_crossing_uses_the_last_observation():
    obs = pd.DataFrame({"frame_index": [4, 5], "truncated": [False, False], "y_max_px": [10.0, 20.0],
                        "stamp_ns": [1, 2], "speed_m_s": [0.5, 0.5], "x_min_m": [0.0, 0.2], "x_max_m": [0.1, 0.3],
                        "s_near_m": [0.0, 0.2], "s_far_m": [0.1, 0.3]})
    rec = _one_plant(obs)
    assert rec["trigger_frame"] == 5 and rec["x_min_m"] == pytest.approx(0.1)


def _one_plant(obs: pd.DataFrame) -> dict:
    (rec,) = plant_records(obs, np.zeros(len(obs), np.int64), 240.0, 1).to_dict("records")
    return rec


def _reference_record(obs: pd.DataFrame, line_px: float) -> dict:
    """The rule written for one plant, as a loop would: a second implementation."""
    full = ~obs["truncated"].to_numpy(bool)
    u = obs[full] if full.any() else obs
    crossed = np.flatnonzero(u["y_max_px"].to_numpy() >= line_px)
    k = int(crossed[0]) if len(crossed) else len(u) - 1
    upto = u[u["frame_index"] <= u["frame_index"].iloc[k]]
    return {"n_observations": len(obs), "n_untruncated": int(full.sum()), "first_frame": int(obs["frame_index"].min()),
            "last_frame": int(obs["frame_index"].max()), "trigger_frame": int(u["frame_index"].iloc[k]),
            "trigger_stamp_ns": int(u["stamp_ns"].iloc[k]), "trigger_speed_m_s": float(u["speed_m_s"].iloc[k]),
            **{c: float(np.median(upto[c])) for c in ("x_min_m", "x_max_m", "s_near_m", "s_far_m")},
            "s_near_all_m": float(np.median(u["s_near_m"])), "s_far_all_m": float(np.median(u["s_far_m"]))}


@pytest.mark.parametrize("seed", range(5))
def test_plant_records_equal_the_rule_plant_by_plant(seed):
    """Many plants at once (vectorized) against the one-plant rule, bit for bit: odd and even
    counts, plants seen only truncated, never crossing the line, a NaN extent, too few
    observations, tracks given out of order."""
    rng = np.random.default_rng(seed)
    n_tracks, rows = 60, []
    for t in rng.permutation(n_tracks):
        frames = np.sort(rng.choice(500, size=int(rng.integers(1, 9)) + 2 * (not rows), replace=False))
        only_truncated = rng.random() < 0.15
        for f in frames:
            rows.append({"track": t, "frame_index": int(f), "truncated": bool(only_truncated or rng.random() < 0.3),
                         "y_max_px": float(rng.uniform(0, 480)), "stamp_ns": int(f) * 33_000_000,
                         "speed_m_s": float(rng.uniform(0.2, 1.0)), "x_min_m": float(rng.normal()),
                         "x_max_m": float(rng.normal()), "s_near_m": float(rng.normal()),
                         "s_far_m": float(rng.normal())})
    rows[0].update(truncated=False, s_far_m=float("nan"))   # a NaN where the extent over all is taken
    obs = pd.DataFrame(rows).sample(frac=1.0, random_state=seed).reset_index(drop=True)
    track = obs.pop("track").to_numpy()
    got = plant_records(obs, track, 240.0, min_observations=2)
    want = [_reference_record(obs[track == t].sort_values("frame_index"), 240.0) for t in range(n_tracks)
            if (track == t).sum() >= 2]
    assert len(got) == len(want) > 20
    pd.testing.assert_frame_equal(got, pd.DataFrame(want), check_exact=True)
    assert got["s_far_all_m"].isna().any()                   # the NaN case was exercised


def test_group_median_is_numpys():
    rng = np.random.default_rng(3)
    g = rng.integers(0, 40, 400)
    g[:40] = np.arange(40)                                     # no group empty
    v = rng.normal(size=400)
    v[7] = np.nan
    got = group_median(v, g, 40)
    want = [np.median(v[g == k]) for k in range(40)]
    np.testing.assert_array_equal(got, want)
