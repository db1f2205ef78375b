"""Evaluation metrics against hand-computed values, analytic results and second
implementations (scipy, pycocotools, brute force)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import scipy.stats

from fieldeval.errors import FieldevalError
from fieldeval.evaluation import (
    bootstrap_mean_ci,
    box_iou,
    chemical_saving,
    command_agreement,
    correct_spray,
    cumulative_volume_l,
    detection_prf,
    deviation_summary,
    match_detections,
    match_intervals,
    plant_deviations,
    spray_deviation_metrics,
    stray_bands,
    wilson_interval,
)
from fieldeval.evaluation import stats as stats_mod
from fieldeval.evaluation.deviation import overlap_pairs

# ---------------------------------------------------------------- helpers

def plants_df(rows):
    """rows: (plant_id, row, y_min_m, y_max_m)"""
    return pd.DataFrame({
        "plant_id": [r[0] for r in rows], "row": [r[1] for r in rows],
        "x_min_m": [-0.1] * len(rows), "x_max_m": [0.1] * len(rows),
        "y_min_m": [r[2] for r in rows], "y_max_m": [r[3] for r in rows],
    })


def bands_df(rows):
    """rows: (nozzle, y_start_m, y_end_m)"""
    return pd.DataFrame({
        "nozzle": np.array([r[0] for r in rows], np.int64),
        "t_on_ns": np.arange(len(rows), dtype=np.int64) * 10**9,
        "t_off_ns": np.arange(len(rows), dtype=np.int64) * 10**9 + 5 * 10**8,
        "y_start_m": np.array([r[1] for r in rows], float),
        "y_end_m": np.array([r[2] for r in rows], float),
    })


def boxes_df(rows, with_score=True):
    """rows: (frame_index, x0, y0, x1, y1, score_or_plant_id[, truncated])"""
    df = pd.DataFrame({
        "frame_index": np.array([r[0] for r in rows], np.int64),
        "x_min_px": [float(r[1]) for r in rows], "y_min_px": [float(r[2]) for r in rows],
        "x_max_px": [float(r[3]) for r in rows], "y_max_px": [float(r[4]) for r in rows],
    })
    if with_score:
        df["score"] = [float(r[5]) for r in rows]
    else:
        df["plant_id"] = np.array([r[5] for r in rows], np.int64)
        df["truncated"] = [bool(r[6]) if len(r) > 6 else False for r in rows]
    return df


# ---------------------------------------------------------------- deviation (Zhou Fig 4)

def test_band_beyond_both_edges_gives_positive_deviation():
    d = plant_deviations(plants_df([(7, 2, 1.0, 1.2)]), bands_df([(2, 0.985, 1.215)]))
    r = d.iloc[0]
    assert list(d.columns) == ["plant_id", "row", "sprayed", "n_bands", "y_start_m", "y_end_m",
                               "d_l_mm", "d_u_mm", "full_coverage"]
    assert r.plant_id == 7 and r.row == 2 and bool(r.sprayed) and r.n_bands == 1
    assert r.d_l_mm == 15.0 and r.d_u_mm == 15.0  # 1000*(1.0-0.985), 1000*(1.215-1.2)
    assert bool(r.full_coverage)


def test_band_over_part_of_plant_gives_negative_deviation():
    d = plant_deviations(plants_df([(0, 0, 1.0, 1.2)]), bands_df([(0, 1.05, 1.25)]))
    r = d.iloc[0]
    assert r.d_l_mm == pytest.approx(-50.0) and r.d_u_mm == pytest.approx(50.0)
    assert bool(r.sprayed) and not bool(r.full_coverage)


def test_two_bands_with_gap_are_not_full_coverage_but_touching_bands_are():
    p = plants_df([(0, 0, 1.0, 1.2)])
    gap = plant_deviations(p, bands_df([(0, 0.99, 1.08), (0, 1.12, 1.21)])).iloc[0]
    assert gap.n_bands == 2 and bool(gap.sprayed) and not bool(gap.full_coverage)
    assert gap.y_start_m == 0.99 and gap.y_end_m == 1.21  # hull of the union
    assert gap.d_l_mm == pytest.approx(10.0) and gap.d_u_mm == pytest.approx(10.0)
    touch = plant_deviations(p, bands_df([(0, 1.1, 1.21), (0, 0.99, 1.1)])).iloc[0]
    assert touch.n_bands == 2 and bool(touch.full_coverage)


def test_wrong_nozzle_is_not_sprayed_and_is_a_stray_band():
    p = plants_df([(0, 1, 1.0, 1.2)])
    b = bands_df([(2, 0.98, 1.22)])
    r = plant_deviations(p, b).iloc[0]
    assert not bool(r.sprayed) and r.n_bands == 0 and not bool(r.full_coverage)
    assert math.isnan(r.d_l_mm) and math.isnan(r.d_u_mm) and math.isnan(r.y_start_m)
    s = stray_bands(p, b)
    assert s["band_index"].tolist() == [0] and s["nozzle"].tolist() == [2]


def test_band_touching_plant_edge_does_not_overlap():
    p = plants_df([(0, 0, 1.0, 1.2)])
    b = bands_df([(0, 0.8, 1.0), (0, 1.2, 1.4)])
    assert not bool(plant_deviations(p, b).iloc[0].sprayed)
    assert stray_bands(p, b)["band_index"].tolist() == [0, 1]


def test_stray_bands_keeps_band_columns_and_skips_hits():
    p = plants_df([(0, 0, 1.0, 1.2), (1, 1, 2.0, 2.2)])
    b = bands_df([(0, 0.99, 1.21), (0, 3.0, 3.2), (1, 1.0, 1.2), (1, 2.1, 2.3)])
    s = stray_bands(p, b)
    assert s["band_index"].tolist() == [1, 2]
    assert list(s.columns) == ["band_index", "nozzle", "t_on_ns", "t_off_ns", "y_start_m", "y_end_m"]
    assert s["y_start_m"].tolist() == [3.0, 1.0]


def test_band_over_two_plants_counts_for_both():
    p = plants_df([(0, 0, 1.0, 1.2), (1, 0, 1.4, 1.6)])
    d = plant_deviations(p, bands_df([(0, 0.99, 1.61)]))
    assert d["sprayed"].tolist() == [True, True]
    assert d["d_l_mm"].tolist() == pytest.approx([10.0, 410.0])
    assert d["d_u_mm"].tolist() == pytest.approx([410.0, 10.0])


def test_bad_inputs_raise_fieldeval_error():
    p = plants_df([(0, 0, 1.0, 1.2)])
    with pytest.raises(FieldevalError, match="y_end_m"):
        plant_deviations(p, bands_df([(0, 0.99, 1.21)]).drop(columns="y_end_m"))
    with pytest.raises(FieldevalError, match="row 0.*y_start_m < y_end_m"):
        plant_deviations(p, bands_df([(0, 1.3, 1.1)]))
    with pytest.raises(FieldevalError, match="plants"):
        stray_bands(p.drop(columns="row"), bands_df([(0, 0.99, 1.21)]))


def _brute_deviation(plant, bands):
    """Second implementation: loops, coverage by measure of the merged union."""
    own = [b for b in bands if b[0] == plant[1] and min(b[2], plant[3]) > max(b[1], plant[2])]
    if not own:
        return dict(sprayed=False, n=0, d_l=math.nan, d_u=math.nan, full=False)
    lo, hi = min(b[1] for b in own), max(b[2] for b in own)
    merged = []
    for s, e in sorted((b[1], b[2]) for b in own):
        if merged and s <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], e)
        else:
            merged.append([s, e])
    covered = sum(max(0.0, min(e, plant[3]) - max(s, plant[2])) for s, e in merged)
    full = abs(covered - (plant[3] - plant[2])) < 1e-12
    return dict(sprayed=True, n=len(own), d_l=1000 * (plant[2] - lo), d_u=1000 * (hi - plant[3]), full=full)


def test_random_fields_match_brute_force():
    rng = np.random.default_rng(42)
    plants, bands = [], []
    for pid in range(60):
        y0 = rng.uniform(0, 20)
        plants.append((pid, int(rng.integers(0, 3)), y0, y0 + rng.uniform(0.05, 0.3)))
    for _ in range(90):
        y0 = rng.uniform(-0.2, 20.2)
        bands.append((int(rng.integers(0, 4)), y0, y0 + rng.uniform(0.02, 0.4)))
    d = plant_deviations(plants_df(plants), bands_df(bands))
    for plant, row in zip(plants, d.itertuples()):
        ref = _brute_deviation(plant, bands)
        assert row.sprayed == ref["sprayed"] and row.n_bands == ref["n"] and row.full_coverage == ref["full"]
        if ref["sprayed"]:
            assert row.d_l_mm == pytest.approx(ref["d_l"], abs=1e-6)
            assert row.d_u_mm == pytest.approx(ref["d_u"], abs=1e-6)
    assert d["sprayed"].any() and (~d["sprayed"]).any() and (d["n_bands"] > 1).any()
    hit_any = [any(p[1] == b[0] and min(b[2], p[3]) > max(b[1], p[2]) for p in plants) for b in bands]
    assert stray_bands(plants_df(plants), bands_df(bands))["band_index"].tolist() == \
        [i for i, h in enumerate(hit_any) if not h]


@pytest.mark.parametrize("dtype", [np.int64, float])
def test_overlap_pairs_match_all_pairs(dtype):
    rng = np.random.default_rng(1)
    a_lo = rng.integers(0, 100, 200)
    a_hi = a_lo + rng.integers(0, 6, 200)       # zero-length intervals included
    b_lo = rng.integers(0, 100, 150)
    b_hi = b_lo + rng.integers(0, 8, 150)
    b_hi[3] = b_lo[3] + 90                      # one long interval spoils the running maximum
    ia, jb = overlap_pairs(a_lo.astype(dtype), a_hi.astype(dtype), b_lo.astype(dtype), b_hi.astype(dtype))
    ref = {(i, j) for i in range(200) for j in range(150) if min(a_hi[i], b_hi[j]) > max(a_lo[i], b_lo[j])}
    assert set(zip(ia.tolist(), jb.tolist())) == ref and len(ia) == len(ref)
    assert np.all(np.diff(ia) >= 0)


# ---------------------------------------------------------------- Table 1 statistics

def test_deviation_summary_hand_computed():
    s = deviation_summary([10.0, -20.0, np.nan, 30.0, 40.0], seed=1)
    assert s["n"] == 4
    assert s["AE"] == pytest.approx(25.0)             # (10+20+30+40)/4
    assert s["ME"] == pytest.approx(40.0)
    assert s["RMSE"] == pytest.approx(math.sqrt(750.0))  # (100+400+900+1600)/4
    assert s["mean"] == pytest.approx(15.0)
    assert s["sd"] == pytest.approx(math.sqrt(700.0))    # (25+1225+225+625)/3
    # linear interpolation on sorted [-20, 10, 30, 40], position p*(n-1)
    assert s["ci80"] == pytest.approx([-11.0, 37.0])      # pos 0.3 and 2.7
    assert s["ci95"] == pytest.approx([-17.75, 39.25])    # pos 0.075 and 2.925
    lo, hi = s["mean_ci95"]
    assert -20.0 <= lo < 15.0 < hi <= 40.0


def test_deviation_summary_empty_and_single():
    e = deviation_summary([np.nan], seed=0)
    assert e["n"] == 0
    for k in ("AE", "ME", "RMSE", "mean", "sd"):
        assert math.isnan(e[k])
    for k in ("ci80", "ci95", "mean_ci95"):
        assert len(e[k]) == 2 and all(math.isnan(v) for v in e[k])
    one = deviation_summary([-7.0], seed=0)
    assert one["n"] == 1 and one["AE"] == 7.0 and one["mean"] == -7.0 and math.isnan(one["sd"])
    assert one["mean_ci95"] == [-7.0, -7.0] and one["ci80"] == [-7.0, -7.0]


def test_bootstrap_matches_scipy_percentile_bootstrap():
    x = np.random.default_rng(3).normal(15.0, 5.0, 60)
    ours = bootstrap_mean_ci(x, seed=11, n_boot=4000)
    ref = scipy.stats.bootstrap((x,), np.mean, method="percentile", n_resamples=4000, confidence_level=0.95,
                                rng=np.random.default_rng(12)).confidence_interval
    # Monte Carlo error of each endpoint is ~0.03 mm here; 0.2 mm is several of them.
    assert ours[0] == pytest.approx(ref.low, abs=0.2) and ours[1] == pytest.approx(ref.high, abs=0.2)
    se = x.std(ddof=1) / math.sqrt(x.size)
    assert ours[0] == pytest.approx(x.mean() - 1.96 * se, abs=0.3)
    assert ours[1] == pytest.approx(x.mean() + 1.96 * se, abs=0.3)


def test_bootstrap_is_seeded_and_independent_of_block_size(monkeypatch):
    x = np.random.default_rng(5).normal(0.0, 1.0, 37)
    a = bootstrap_mean_ci(x, seed=9, n_boot=500)
    assert bootstrap_mean_ci(x, seed=9, n_boot=500) == a
    assert bootstrap_mean_ci(x, seed=10, n_boot=500) != a
    monkeypatch.setattr(stats_mod, "_BOOT_BLOCK_ELEMENTS", 37 * 7)  # 7 resamples per block
    assert bootstrap_mean_ci(x, seed=9, n_boot=500) == a


def test_spray_deviation_metrics_pools_d_u_and_d_l():
    d = pd.DataFrame({"d_u_mm": [10.0, 20.0, np.nan], "d_l_mm": [-5.0, 15.0, np.nan]})
    m = spray_deviation_metrics(d, seed=0, n_boot=200)
    assert m["d_u_mm"]["n"] == 2 and m["d_u_mm"]["AE"] == pytest.approx(15.0)
    assert m["d_l_mm"]["AE"] == pytest.approx(10.0) and m["d_l_mm"]["ME"] == 15.0
    assert m["pooled_mm"]["n"] == 4 and m["pooled_mm"]["AE"] == pytest.approx(12.5)
    assert m["pooled_mm"]["mean"] == pytest.approx(10.0) and m["pooled_mm"]["ME"] == 20.0


@pytest.mark.parametrize("k,n,conf", [(525, 530, 0.95), (0, 12, 0.95), (12, 12, 0.95), (3, 10, 0.8), (1, 1, 0.95)])
def test_wilson_matches_scipy(k, n, conf):
    lo, hi = wilson_interval(k, n, conf)
    ref = scipy.stats.binomtest(k, n).proportion_ci(confidence_level=conf, method="wilson")
    assert lo == pytest.approx(ref.low, abs=1e-12) and hi == pytest.approx(ref.high, abs=1e-12)


def test_wilson_edge_cases():
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    with pytest.raises(FieldevalError, match="k=5, n=4"):
        wilson_interval(5, 4)


def test_correct_spray_zhou_525_of_530():
    sprayed = np.array([True] * 525 + [False] * 5)
    full = sprayed.copy()
    full[:10] = False
    d = pd.DataFrame({"sprayed": sprayed, "full_coverage": full})
    c = correct_spray(d, stray=pd.DataFrame({"band_index": [3, 4]}))
    assert c["n_targets"] == 530 and c["n_correct"] == 525
    assert round(c["rate"], 4) == 0.9906  # Zhou: "525/530 with 99.1 %"
    ref = scipy.stats.binomtest(525, 530).proportion_ci(method="wilson")
    assert c["rate_ci95"] == pytest.approx([ref.low, ref.high], abs=1e-12)
    assert c["rate_ci95"][0] < c["rate"] < c["rate_ci95"][1]
    assert c["n_full_coverage"] == 515 and c["full_coverage_rate"] == pytest.approx(515 / 530)
    assert c["n_stray_sprays"] == 2
    assert correct_spray(d)["n_stray_sprays"] is None


def test_chemical_saving():
    s = chemical_saving(53.2, 100.0)
    assert s == {"target_l": 53.2, "broadcast_l": 100.0, "saving": pytest.approx(0.468)}  # Zhou: 46.8 %
    assert math.isnan(chemical_saving(0.0, 0.0)["saving"])
    with pytest.raises(FieldevalError, match="target_l"):
        chemical_saving(-1.0, 10.0)


def test_cumulative_volume_is_exact_for_linear_flow():
    t = np.linspace(0.0, 60.0, 601)
    v = cumulative_volume_l(t, np.full_like(t, 1.2))
    assert v[0] == 0.0 and v[-1] == pytest.approx(1.2)  # 1.2 L/min for one minute
    ramp = cumulative_volume_l(t, t)                       # q = t L/min: V = t^2 / 120 L
    assert ramp == pytest.approx(t**2 / 120.0)
    with pytest.raises(FieldevalError, match="increasing"):
        cumulative_volume_l([0.0, 0.0], [1.0, 1.0])


# ---------------------------------------------------------------- detection (Nasir Eq 12-14)

GT = boxes_df([(0, 10, 10, 30, 30, 1), (0, 50, 50, 80, 70, 2), (1, 0, 0, 40, 40, 3)], with_score=False)


def test_perfect_detections():
    dets = GT.drop(columns=["plant_id", "truncated"]).assign(score=[0.9, 0.8, 0.7])
    r = detection_prf(dets, GT)
    assert (r["precision"], r["recall"], r["f1"]) == (1.0, 1.0, 1.0)
    assert (r["tp"], r["fp"], r["fn"], r["n_frames"]) == (3, 0, 0, 2)
    m = match_detections(dets, GT)
    assert m["outcome"].tolist() == ["tp"] * 3 and m["plant_id"].tolist() == [1, 2, 3]
    assert m["iou"].tolist() == [1.0, 1.0, 1.0]


def test_shift_below_iou_half_is_one_fp_and_one_fn_and_half_is_a_match():
    gt = boxes_df([(0, 0, 0, 12, 10, 1)], with_score=False)
    shifted = boxes_df([(0, 6, 0, 18, 10, 0.9)])      # inter 60, union 180: IoU 1/3
    r = detection_prf(shifted, gt)
    assert (r["tp"], r["fp"], r["fn"]) == (0, 1, 1) and r["precision"] == 0.0 and r["f1"] == 0.0
    half = boxes_df([(0, 4, 0, 16, 10, 0.9)])         # inter 80, union 160: IoU exactly 0.5
    assert box_iou(half[["x_min_px", "y_min_px", "x_max_px", "y_max_px"]].to_numpy(),
                   gt[["x_min_px", "y_min_px", "x_max_px", "y_max_px"]].to_numpy())[0, 0] == 0.5
    assert detection_prf(half, gt)["tp"] == 1  # IoU >= threshold matches, as COCOeval


def test_duplicates_are_false_positives_and_best_score_wins():
    gt = boxes_df([(0, 0, 0, 10, 10, 5)], with_score=False)
    dets = boxes_df([(0, 0, 0, 10, 9, 0.6), (0, 0, 0, 10, 10, 0.3), (0, 1, 0, 10, 10, 0.9)])
    m = match_detections(dets, gt)
    assert m["det_index"].tolist() == [2, 0, 1]                 # descending score
    assert m["outcome"].tolist() == ["tp", "fp", "fp"]          # the 0.9 one took the GT
    r = detection_prf(dets, gt)
    assert (r["tp"], r["fp"], r["fn"]) == (1, 2, 0)
    assert r["precision"] == pytest.approx(1 / 3) and r["recall"] == 1.0 and r["f1"] == pytest.approx(0.5)


def test_empty_frames():
    gt = boxes_df([(3, 0, 0, 10, 10, 1)], with_score=False)
    dets = boxes_df([(4, 0, 0, 10, 10, 0.5)])
    r = detection_prf(dets, gt, frame_indices=[3, 4, 5, 6])
    assert (r["tp"], r["fp"], r["fn"], r["n_frames"]) == (0, 1, 1, 4)
    none = detection_prf(dets.iloc[:0], gt.iloc[:0], frame_indices=[0])
    assert none["tp"] == none["fp"] == none["fn"] == 0 and none["n_frames"] == 1
    assert math.isnan(none["precision"]) and math.isnan(none["recall"]) and math.isnan(none["f1"])
    only_gt = detection_prf(dets.iloc[:0], gt)
    assert only_gt["recall"] == 0.0 and math.isnan(only_gt["precision"])


def test_ignore_truncated_counts_neither_way():
    gt = boxes_df([(0, 0, 0, 10, 10, 1, True), (0, 30, 0, 40, 10, 2, False), (0, 60, 0, 70, 10, 3, True)],
                  with_score=False)
    dets = boxes_df([(0, 0, 0, 10, 10, 0.9), (0, 30, 0, 40, 10, 0.8)])
    plain = detection_prf(dets, gt)
    assert (plain["tp"], plain["fp"], plain["fn"]) == (2, 0, 1)
    ign = detection_prf(dets, gt, ignore_truncated=True)
    assert (ign["tp"], ign["fp"], ign["fn"]) == (1, 0, 0)
    assert (ign["n_ignored_gt"], ign["n_ignored_det"]) == (2, 1)
    assert ign["precision"] == ign["recall"] == 1.0


def test_ignore_prefers_regular_box_as_cocoeval():
    # the detection overlaps a truncated box better (IoU 1) and a regular box enough (0.6)
    gt = boxes_df([(0, 0, 0, 10, 10, 1, True), (0, 2.5, 0, 12.5, 10, 2, False)], with_score=False)
    dets = boxes_df([(0, 0, 0, 10, 10, 0.9)])
    m = match_detections(dets, gt, ignore_truncated=True)
    assert m.loc[m["det_index"] == 0, "plant_id"].item() == 2
    assert m["outcome"].tolist() == ["tp", "ignored"]
    assert match_detections(dets, gt).loc[0, "plant_id"] == 1  # without ignoring: best IoU


def _coco_counts(dets, gts, ignore_truncated):
    """TP/FP/FN and {det row: matched GT row or -1} from pycocotools' COCOeval at IoU 0.5
    (ignored GT = area outside the area range)."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    frames = sorted(set(gts.frame_index) | set(dets.frame_index))
    anns = []
    for i, g in enumerate(gts.itertuples()):
        w, h = g.x_max_px - g.x_min_px, g.y_max_px - g.y_min_px
        ignored = ignore_truncated and g.truncated
        anns.append({"id": i + 1, "image_id": int(g.frame_index), "category_id": 1,
                     "bbox": [g.x_min_px, g.y_min_px, w, h], "area": -1.0 if ignored else w * h, "iscrowd": 0})
    coco_gt = COCO()
    coco_gt.dataset = {"images": [{"id": int(f)} for f in frames], "annotations": anns, "categories": [{"id": 1}]}
    coco_gt.createIndex()
    coco_dt = coco_gt.loadRes([{"image_id": int(d.frame_index), "category_id": 1, "score": d.score,
                                "bbox": [d.x_min_px, d.y_min_px, d.x_max_px - d.x_min_px, d.y_max_px - d.y_min_px]}
                               for d in dets.itertuples()])
    ev = COCOeval(coco_gt, coco_dt, "bbox")
    ev.params.iouThrs = np.array([0.5])
    ev.params.maxDets = [10_000]
    ev.params.areaRng = [[0.0, 1e12]]
    ev.params.areaRngLbl = ["all"]
    ev.evaluate()
    tp = fp = fn = 0
    pairs = {}
    for e in ev.evalImgs:
        if e is None:
            continue
        dtm, dti = e["dtMatches"][0], e["dtIgnore"][0].astype(bool)
        pairs.update({int(d) - 1: int(g) - 1 for d, g in zip(e["dtIds"], dtm)})  # ids are rows + 1
        tp += int(((dtm > 0) & ~dti).sum())
        fp += int(((dtm == 0) & ~dti).sum())
        fn += int(((e["gtMatches"][0] == 0) & (e["gtIgnore"] == 0)).sum())
    return (tp, fp, fn), pairs


@pytest.mark.parametrize("ignore_truncated", [False, True])
def test_random_case_matches_pycocotools(ignore_truncated, capsys):
    rng = np.random.default_rng(7)
    g_rows, d_rows = [], []
    pid = 0
    for f in range(30):
        for _ in range(int(rng.integers(0, 4))):  # clusters of overlapping plants: competing matches
            x, y = rng.uniform(0, 500, 2)
            w, h = rng.uniform(20, 120, 2)
            for _ in range(int(rng.integers(1, 4))):
                # own size per plant: equal boxes give IoU ties, which COCOeval breaks the other way
                gx, gy = x + rng.normal(0, 0.15) * w, y + rng.normal(0, 0.15) * h
                gw, gh = w * rng.uniform(0.85, 1.15), h * rng.uniform(0.85, 1.15)
                g_rows.append((f, gx, gy, gx + gw, gy + gh, pid, bool(rng.random() < 0.3)))
                pid += 1
                for _ in range(int(rng.integers(0, 3))):  # 0-2 detections per plant, some poor
                    j = rng.normal(0, 0.2, 4) * np.array([gw, gh, gw, gh])
                    d_rows.append((f, gx + j[0], gy + j[1], gx + gw + j[2], gy + gh + j[3], rng.random()))
        for _ in range(int(rng.integers(0, 2))):  # clutter
            x, y = rng.uniform(0, 500, 2)
            d_rows.append((f, x, y, x + 40, y + 40, rng.random()))
    gts, dets = boxes_df(g_rows, with_score=False), boxes_df(d_rows)
    d_arr = dets[["x_min_px", "y_min_px", "x_max_px", "y_max_px"]].to_numpy()
    d_rows_ok = (d_arr[:, 2] > d_arr[:, 0]) & (d_arr[:, 3] > d_arr[:, 1])
    dets = dets[d_rows_ok].reset_index(drop=True)
    r = detection_prf(dets, gts, ignore_truncated=ignore_truncated)
    ref, ref_pairs = _coco_counts(dets, gts, ignore_truncated)
    capsys.readouterr()
    assert (r["tp"], r["fp"], r["fn"]) == ref
    m = match_detections(dets, gts, ignore_truncated=ignore_truncated)
    ours = m[m["det_index"] >= 0]
    assert dict(zip(ours["det_index"].tolist(), ours["gt_index"].tolist())) == ref_pairs
    assert r["tp"] > 10 and r["fp"] > 5 and r["fn"] > 3  # the case exercises every outcome


def test_detection_input_errors():
    with pytest.raises(FieldevalError, match="score"):
        detection_prf(GT.drop(columns=["plant_id", "truncated"]), GT)
    with pytest.raises(FieldevalError, match="truncated"):
        detection_prf(boxes_df([(0, 0, 0, 1, 1, 0.5)]), GT.drop(columns="truncated"), ignore_truncated=True)
    with pytest.raises(FieldevalError, match="iou_threshold"):
        detection_prf(boxes_df([(0, 0, 0, 1, 1, 0.5)]), GT, iou_threshold=0.0)
    with pytest.raises(FieldevalError, match="row 0"):
        detection_prf(boxes_df([(0, 5, 0, 1, 1, 0.5)]), GT)


# ---------------------------------------------------------------- command agreement

def intervals(rows):
    """rows: (nozzle, open_ms, close_ms)"""
    return pd.DataFrame({"nozzle": np.array([r[0] for r in rows], np.int64),
                         "t_open_ns": np.array([r[1] for r in rows], np.int64) * 1_000_000,
                         "t_close_ns": np.array([r[2] for r in rows], np.int64) * 1_000_000})


def test_identical_commands_agree():
    rec = intervals([(0, 0, 100), (0, 300, 400), (1, 50, 150)])
    a = command_agreement(rec, rec.copy())
    assert (a["n_recorded"], a["n_replayed"], a["n_matched"], a["n_within_tolerance"]) == (3, 3, 3, 3)
    assert a["open_error_ms"] == {"mean": 0.0, "mean_abs": 0.0, "max_abs": 0.0}
    assert a["unmatched_recorded"] == a["unmatched_replayed"] == 0


def test_shifted_commands_hand_computed():
    rec = intervals([(0, 0, 100), (0, 300, 400), (1, 50, 150)])
    rep = intervals([(0, 20, 90), (0, 330, 420), (1, 40, 230), (2, 0, 10)])
    a = command_agreement(rec, rep, tolerance_s=0.05)
    assert a["n_matched"] == 3 and a["unmatched_recorded"] == 0 and a["unmatched_replayed"] == 1
    # open errors 20, 30, -10 ms; close errors -10, 20, 80 ms
    assert a["open_error_ms"]["mean"] == pytest.approx(40 / 3)
    assert a["open_error_ms"]["mean_abs"] == pytest.approx(20.0) and a["open_error_ms"]["max_abs"] == 30.0
    assert a["close_error_ms"]["mean"] == pytest.approx(30.0) and a["close_error_ms"]["max_abs"] == 80.0
    assert a["n_within_tolerance"] == 2                      # the 80 ms close is outside 50 ms
    assert command_agreement(rec, rep, tolerance_s=0.025)["n_within_tolerance"] == 1


def test_matching_is_one_to_one_by_largest_overlap():
    rec = intervals([(0, 0, 100), (0, 120, 200)])
    rep = intervals([(0, 60, 190)])                           # overlaps 40 and 70 ms
    p = match_intervals(rec, rep)
    assert p["recorded_index"].tolist() == [1] and p["overlap_ns"].tolist() == [70_000_000]
    a = command_agreement(rec, rep)
    assert a["n_matched"] == 1 and a["unmatched_recorded"] == 1 and a["unmatched_replayed"] == 0
    far = command_agreement(intervals([(0, 0, 10)]), intervals([(0, 20, 30)]))   # no overlap
    assert far["n_matched"] == 0 and math.isnan(far["open_error_ms"]["mean"])


def test_agreement_input_errors():
    with pytest.raises(FieldevalError, match="recorded.*row 0"):
        command_agreement(intervals([(0, 10, 5)]), intervals([(0, 0, 10)]))
    with pytest.raises(FieldevalError, match="replayed.*t_close_ns"):
        command_agreement(intervals([(0, 0, 10)]), intervals([(0, 0, 10)]).drop(columns="t_close_ns"))


def test_stored_normal_quantiles_equal_scipy():
    from scipy.special import ndtri

    from fieldeval.evaluation.stats import Z_OF_CONFIDENCE, wilson_interval

    for c, z in Z_OF_CONFIDENCE.items():
        assert z == float(ndtri(0.5 + c / 2.0))
    assert wilson_interval(7, 9, 0.97) != wilson_interval(7, 9, 0.95)   # other confidences go to scipy

