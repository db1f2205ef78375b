"""The vectorized replay code of issue 22 against plain loops written here (the loops the
code had before, or the definitions themselves), on random inputs with ties and edges."""

from __future__ import annotations

import importlib
import math

import numpy as np
import pandas as pd

from fieldeval.evaluation import coverage
from fieldeval.evaluation.detection import box_iou, match_detections
from fieldeval.evaluation.deviation import stain_edge_errors_m
from fieldeval.hydraulics.indices import error_indices, lowpass_segments, settle_time
from fieldeval.hydraulics.replay import evaluate_pressure
from fieldeval.sections import Actuate

register = importlib.import_module("fieldeval.stages.register")
actuate = importlib.import_module("fieldeval.stages.actuate")


def _reference_match(dets: pd.DataFrame, gts: pd.DataFrame, thr: float, ignore_truncated: bool) -> list[tuple]:
    """COCOeval's greedy matching frame by frame: (frame, det, gt, outcome) rows."""
    rows = []
    ign_all = gts["truncated"].to_numpy(bool) if ignore_truncated else np.zeros(len(gts), bool)
    for f in sorted(set(dets["frame_index"]) | set(gts["frame_index"])):
        d = dets.index[dets["frame_index"] == f].to_numpy()
        d = d[np.lexsort((d, -dets.loc[d, "score"].to_numpy()))]
        g = gts.index[gts["frame_index"] == f].to_numpy()
        iou = box_iou(dets.loc[d, ["x_min_px", "y_min_px", "x_max_px", "y_max_px"]].to_numpy(),
                      gts.loc[g, ["x_min_px", "y_min_px", "x_max_px", "y_max_px"]].to_numpy())
        taken = set()
        for k, di in enumerate(d):
            best = None
            for regular in (True, False):
                for m, gi in enumerate(g):
                    if m in taken or iou[k, m] < thr or bool(ign_all[gi]) == regular:
                        continue
                    if best is None or iou[k, m] > iou[k, best]:
                        best = m
                if best is not None:
                    break
            if best is None:
                rows.append((f, di, -1, "fp"))
            else:
                taken.add(best)
                rows.append((f, di, g[best], "ignored" if ign_all[g[best]] else "tp"))
        rows += [(f, -1, gi, "ignored" if ign_all[gi] else "fn") for m, gi in enumerate(g) if m not in taken]
    return rows


def test_match_detections_equals_frame_loop():
    rng = np.random.default_rng(11)
    for _ in range(150):
        nd, ng = int(rng.integers(0, 20)), int(rng.integers(0, 20))

        def boxes(n):   # integer corners: many exact IoU ties
            x, y = rng.integers(0, 40, n).astype(float), rng.integers(0, 40, n).astype(float)
            return {"x_min_px": x, "y_min_px": y, "x_max_px": x + rng.integers(0, 25, n), "y_max_px": y + rng.integers(0, 25, n)}

        dets = pd.DataFrame({"frame_index": rng.integers(0, 6, nd), **boxes(nd), "score": rng.integers(0, 3, nd) / 2})
        gts = pd.DataFrame({"frame_index": rng.integers(0, 6, ng), "plant_id": rng.integers(0, 5, ng), **boxes(ng),
                            "truncated": rng.random(ng) < 0.3})
        for thr, it in ((0.1, True), (0.5, False)):
            m = match_detections(dets, gts, thr, ignore_truncated=it)
            got = list(zip(m["frame_index"], m["det_index"], m["gt_index"], m["outcome"]))
            assert got == _reference_match(dets, gts, thr, it)


def test_stain_edge_errors_hand_computed():
    bands = pd.DataFrame({"nozzle": [1, 0, 1, 1], "y_start_m": [1.0, 0.0, 2.0, 2.1], "y_end_m": [1.5, 0.5, 2.4, 2.45]})
    stains = pd.DataFrame({"nozzle": [1, 1, 2, 0, 1], "y_start_m": [2.05, 0.9, 0.0, 0.6, 5.0],
                           "y_end_m": [2.5, 1.4, 1.0, 0.7, 6.0]})
    # nozzle 0: stain [0.6, 0.7] misses band [0, 0.5]; nozzle 1 in row order: [2.05, 2.5] overlaps
    # [2.0, 2.4] by 0.35 and [2.1, 2.45] by 0.35 (a tie: the first band), [0.9, 1.4] -> [1.0, 1.5],
    # [5, 6] nothing; nozzle 2 has no band
    want = [2.0 - 2.05, 2.4 - 2.5, 1.0 - 0.9, 1.5 - 1.4]
    assert np.allclose(stain_edge_errors_m(bands, stains), want, rtol=0, atol=1e-15)
    assert stain_edge_errors_m(bands.iloc[:0], stains).size == 0


def _associate_all_tracks(gd: pd.DataFrame, d: float, min_overlap: float = 0.3) -> np.ndarray:
    """``register.associate`` comparing each frame with every track seen so far."""
    box = gd[["x_min_m", "x_max_m", "s_near_m", "s_far_m"]].to_numpy(float)
    area = np.maximum((box[:, 1] - box[:, 0]) * (box[:, 3] - box[:, 2]), 1e-12)
    cx, cy = (box[:, 0] + box[:, 1]) / 2, (box[:, 2] + box[:, 3]) / 2
    track, last = np.full(len(gd), -1), []
    for f in sorted(set(gd["frame_index"])):
        idx = np.flatnonzero(gd["frame_index"].to_numpy() == f)
        scored = []
        for i in range(len(idx)):
            for j, lb in enumerate(last):
                a, b = idx[i], lb
                ix = max(min(box[a, 1], box[b, 1]) - max(box[a, 0], box[b, 0]), 0)
                iy = max(min(box[a, 3], box[b, 3]) - max(box[a, 2], box[b, 2]), 0)
                ov = ix * iy / min(area[a], area[b])
                dist = math.hypot(cx[a] - cx[b], cy[a] - cy[b])
                s = 1.0 + ov if ov >= min_overlap else (1.0 - dist / d if dist < d else 0.0)
                if s > 0:
                    scored.append((-s, i, j))
        used_i, used_j = set(), set()
        for _, i, j in sorted(scored):
            if i not in used_i and j not in used_j:
                used_i.add(i)
                used_j.add(j)
                track[idx[i]], last[j] = j, idx[i]
        for k in idx:
            if track[k] < 0:
                track[k] = len(last)
                last.append(k)
    return track


def test_associate_window_changes_no_track():
    rng = np.random.default_rng(4)
    n = 400      # a long pass: plants every ~5 cm along track, seen in several frames each
    s0 = np.repeat(np.arange(100) * 0.05, 4) + rng.integers(0, 3, n) * 0.01
    x0 = np.repeat(rng.integers(0, 5, 100) * 0.1, 4)
    gd = pd.DataFrame({"frame_index": np.repeat(np.arange(100), 4) + rng.integers(0, 3, n), "x_min_m": x0,
                       "x_max_m": x0 + 0.08, "s_near_m": s0, "s_far_m": s0 + rng.integers(1, 6, n) * 0.02})
    gd = gd.sort_values("frame_index", kind="stable").reset_index(drop=True)
    for d in (0.03, 0.1):
        assert np.array_equal(register.associate(gd, d), _associate_all_tracks(gd, d))


def test_flow_series_open_count_edges():
    p = Actuate()
    events = pd.DataFrame({"t_on_ns": [0, 20_000_000, 60_000_000, 50_000_000],
                           "t_off_ns": [40_000_000, 60_000_000, 60_000_000, 40_000_000]})   # last two: never open
    fs = actuate.flow_series(events, 4, None, p, 0, 80_000_000)
    # grid every 20 ms: t = 0, 20, 40, 60, 80 ms; open on [on, off)
    assert fs["t_ns"].tolist() == [0, 20_000_000, 40_000_000, 60_000_000, 80_000_000]
    assert fs["n_open"].tolist() == [1, 2, 1, 0, 0]


def test_event_indices_equal_per_event_loop():
    """evaluate_pressure's per-switch rows against error_indices / settle_time per stretch."""
    rng = np.random.default_rng(2)
    t = np.arange(3000, dtype=np.int64) * 10_000_000                    # 100 Hz, 30 s
    p_ref = 2e5
    p = p_ref + 3e3 * np.sin(t / 1.3e9) + rng.normal(0, 300, t.size)
    sw = np.sort(rng.choice(np.arange(1, 2990), 40, replace=False)) * 10_000_000 + 3_000_000
    sw = np.r_[sw, sw[5] + 1_000_000]                                  # two switches in one grid step
    sw.sort()
    valves = pd.DataFrame({"t_ns": sw, "open_0": np.arange(sw.size) % 2 == 0})
    ev = evaluate_pressure(pd.DataFrame({"t_ns": t, "pressure_pa": p}), valves, p_ref)
    sw = sw[1:]                       # the first command sets the state: no switch
    bounds = sorted({0, t.size, *np.searchsorted(t, sw, "left").tolist()})
    pf_grid = lowpass_segments(p, bounds, 100.0, 10.0, order=1)
    t_s = (t - t[0]) / 1e9
    e_psi = (p_ref - pf_grid) / 6894.757293168
    want = []
    a_all = np.searchsorted(t, sw, "left")
    for k, a in enumerate(a_all):
        b = a_all[k + 1] if k + 1 < len(a_all) else t.size
        if b - a < 2:
            continue
        ts, dev = t_s[a:b] - t_s[a], pf_grid[a:b] - p_ref
        want.append({**error_indices(ts, e_psi[a:b]), "t_ns": int(sw[k]), "duration_s": ts[-1],
                     "peak_time_s": ts[int(np.argmax(np.abs(dev)))],
                     "recovery_time_s": settle_time(ts, dev, 0.02 * p_ref, 0.2)})
    assert len(ev["events"]) == len(want) == sw.size - 1     # the stretch of one grid step has no row
    for got, w in zip(ev["events"], want):
        for key, v in w.items():
            # the stretches' sums run left to right, error_indices' np.sum pairwise: 1e-12
            assert got[key] == v if key == "t_ns" else math.isclose(got[key], v, rel_tol=1e-12, abs_tol=1e-15), key


def _event_volume_loop(events: pd.DataFrame, pressure: pd.DataFrame | None, p: Actuate) -> np.ndarray:
    """``actuate.event_volume_l`` as it was: one grid, interpolation and trapezoid per event."""
    out = np.zeros(len(events))
    for k, (on, off) in enumerate(zip(events["t_on_ns"], events["t_off_ns"])):
        t = np.linspace(on, off, max(2, int((off - on) / 1e6) + 1))
        pres = (np.interp(t, pressure["t_ns"].to_numpy(float), pressure["pressure_pa"].to_numpy(float))
                if pressure is not None else np.full(len(t), p.nominal_pressure_pa))
        q = actuate.orifice_flow_lpm(pres, p.nozzle_flow_lpm, p.nominal_pressure_pa) / 60.0
        out[k] = np.trapezoid(q, t / 1e9)
    return out


def test_event_volumes_equal_per_event_loop_to_the_bit():
    """Stamps of 2023 (beyond 2^53 ns: rounded to float as linspace rounds them), events of no
    length, of less than one step, of a step and a half, long ones and reversed ones."""
    p, rng = Actuate(), np.random.default_rng(5)
    t0 = 1_700_000_000_000_000_000
    for trial in range(200):
        k = int(rng.integers(0, 25))
        on = t0 + rng.integers(0, 10**10, k)
        dur = rng.choice([0, 1, 999_999, 1_000_000, 1_500_000, 3_333_333, 250_000_000, 1_234_567_891], k)
        events = pd.DataFrame({"t_on_ns": on, "t_off_ns": on + dur * rng.choice([1, 1, 1, -1], k)})
        pressure = None if trial % 4 == 0 else pd.DataFrame(
            {"t_ns": np.sort(t0 + rng.integers(0, 10**10, 50)), "pressure_pa": rng.random(50) * 3e5 - 2e4})
        got, want = actuate.event_volume_l(events, pressure, p), _event_volume_loop(events, pressure, p)
        assert got.shape == want.shape and np.array_equal(got, want)


#: The tilted camera of pipelines/nasir2023.toml (localize's ``camera`` output): its view is a
#: trapezoid, so a plant can lie inside the view's hull along track and still not be seen.
TILTED_CAMERA = {"ground_to_image": [[495.0, 98.73092970279566, 578.1058350017645],
                                     [0.0, -396.7634054133012, 880.5119173605667],
                                     [0.0, 0.3090169943749473, 1.809407934277823]],
                 "width_px": 640, "height_px": 480,
                 "view_m": {"x_min_m": -1.6136803913790307, "x_max_m": 1.6136803913790307,
                            "y_near_m": 0.023673950549956357, "y_far_m": 2.222382372612617}}


def _fully_seen_every_frame(plants: pd.DataFrame, fy: np.ndarray, fx: np.ndarray, camera: dict) -> list[bool]:
    """The definition: some frame in which all four ground corners project inside the image
    (1 px slack), every plant against every frame, in Python floats."""
    (h00, h01, h02), (h10, h11, h12), (h20, h21, h22) = camera["ground_to_image"]
    w, h, tol = camera["width_px"], camera["height_px"], coverage.PIXEL_TOLERANCE_PX
    out = []
    for x0, x1, y0, y1 in plants[["x_min_m", "x_max_m", "y_min_m", "y_max_m"]].itertuples(index=False):
        seen = False
        for by, bx in zip(fy.tolist(), fx.tolist()):
            ok = True
            for gx, gy in ((x0 - bx, y0 - by), (x1 - bx, y0 - by), (x1 - bx, y1 - by), (x0 - bx, y1 - by)):
                z = h20 * gx + h21 * gy + h22
                u, v = ((h00 * gx + h01 * gy + h02) / z, (h10 * gx + h11 * gy + h12) / z) if z > 0 else (0.0, 0.0)
                ok = ok and z > 0 and -0.5 - tol <= u <= w - 0.5 + tol and -0.5 - tol <= v <= h - 0.5 + tol
            seen = seen or ok
        out.append(seen)
    return out


def test_fully_seen_equals_every_plant_against_every_frame():
    rng = np.random.default_rng(7)
    n_frames, n_plants = 120, 600      # several blocks of plants; frames a little out of order
    fy = np.sort(rng.uniform(0, 12, n_frames)) + rng.normal(0, 0.02, n_frames)
    fx = rng.normal(0, 0.8, n_frames)  # a boom that swings: which frame sees a plant matters
    y0, x0 = rng.uniform(-3, 15, n_plants), rng.uniform(-2.2, 2.2, n_plants)
    size = rng.choice([0.05, 0.3, 1.5, 3.0], n_plants)                  # the largest never fit the view
    plants = pd.DataFrame({"x_min_m": x0, "x_max_m": x0 + size, "y_min_m": y0, "y_max_m": y0 + size})
    got = coverage._fully_seen(plants, fy, fx, TILTED_CAMERA)
    assert got.tolist() == _fully_seen_every_frame(plants, fy, fx, TILTED_CAMERA)
    assert 0 < got.sum() < n_plants
    assert not coverage._fully_seen(plants, fy[:0], fx[:0], TILTED_CAMERA).any()   # no frame: nothing seen
