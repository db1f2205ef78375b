"""register: one record per physical plant from the frames that saw it, and its nozzle.

Detections are joined frame by frame to the plant already seen whose ground box they
overlap most, or whose centre is nearest (below ``match_distance_m``), in the odometry
frame. Each plant is assigned to the nozzle whose zone holds its centre (Nasir Fig 4: zone
boundaries halfway between nozzles). The decision frame ("trigger") is the first
untruncated observation whose near edge has crossed Zhou's reference line (the image row at
``trigger_line_frac`` of the image height from the top, so the line stays where it is on
the ground whatever the image size); the extent used for timing is the median of the
observations up to and including it, so the replay stays causal.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from ..sections import Pipeline
from .graph import Output, Table, stage


def nozzle_for(x_m: np.ndarray, nozzle_x_m: Sequence[float]) -> np.ndarray:
    """Index of the nearest nozzle (Nasir Fig 4 zones)."""
    nz = np.asarray(nozzle_x_m, float)
    return np.abs(np.asarray(x_m, float)[:, None] - nz[None, :]).argmin(axis=1)


def associate(gd: pd.DataFrame, match_distance_m: float, min_overlap: float = 0.3) -> np.ndarray:
    """Track id per ground detection, frame by frame (one detection per track per frame).

    A detection joins the track whose last ground box it overlaps most (intersection over
    the smaller area >= ``min_overlap``: a box cut by the image border is part of the whole
    plant) or, failing that, whose last centre is within ``match_distance_m``. Plants do
    not move, so boxes are compared in the odometry frame. Greedy by best score; ties by
    input order, so the result is deterministic. A box with a coordinate that is not finite
    (a detection outside the odometry's span) starts a track of its own and is never joined.

    Only the pairs whose boxes lie within reach of each other (the match distance, along and
    across track) are scored: the others score 0, so the work per frame grows with the
    detections in it, not with the plants seen so far. The few pairs of a frame are scored in Python floats, the same
    IEEE-754 operations in the same order as numpy's (only the distance is numpy's hypot).
    """
    box = gd[["x_min_m", "x_max_m", "s_near_m", "s_far_m"]].to_numpy(float)
    area = np.maximum((box[:, 1] - box[:, 0]) * (box[:, 3] - box[:, 2]), 1e-12)
    s_lo, s_hi = np.minimum(box[:, 2], box[:, 3]), np.maximum(box[:, 2], box[:, 3])
    rows = [r.tolist() for r in (*box.T, area, (box[:, 0] + box[:, 1]) / 2, (box[:, 2] + box[:, 3]) / 2)]
    ok, lo_l, hi_l = np.isfinite(box).all(axis=1).tolist(), s_lo.tolist(), s_hi.tolist()
    xl_l, xh_l = np.minimum(box[:, 0], box[:, 1]).tolist(), np.maximum(box[:, 0], box[:, 1]).tolist()
    reach = max(float(match_distance_m), 0.0) + 1e-6 if min_overlap > 0 else np.inf  # + 1 um: rounding
    track = [-1] * len(gd)
    last: list[int] = []                               # detection index of each track's latest observation
    t_lo, t_hi = np.full(len(gd), np.inf), np.full(len(gd), -np.inf)   # its s range (never in reach: empty)
    for _, idx in gd.groupby("frame_index", sort=True).indices.items():
        idx = np.sort(idx).tolist()
        # (position, its s and x range widened by the reach) of the frame's matchable detections
        mine = [(i, lo_l[k] - reach, hi_l[k] + reach, xl_l[k] - reach, xh_l[k] + reach) for i, k in enumerate(idx) if ok[k]]
        pairs = []
        if mine and last:
            cand = np.flatnonzero((t_hi[:len(last)] >= min(m[1] for m in mine))
                                  & (t_lo[:len(last)] <= max(m[2] for m in mine))).tolist()
            for j in cand:
                b = last[j]
                bl, bh, bxl, bxh = lo_l[b], hi_l[b], xl_l[b], xh_l[b]
                pairs += [(i, j) for i, lo, hi, xl, xh in mine if bh >= lo and bl <= hi and bxh >= xl and bxl <= xh]
        used_det, used_track = set(), set()
        for _, i, j in sorted(_scored_pairs(pairs, idx, last, rows, match_distance_m, min_overlap)):
            if i in used_det or j in used_track:
                continue
            used_det.add(i)
            used_track.add(j)
            track[idx[i]] = j
            last[j] = idx[i]
        for k in idx:
            if track[k] < 0:
                track[k] = len(last)
                last.append(k)
        for k in idx:
            if ok[k]:
                t_lo[track[k]], t_hi[track[k]] = lo_l[k], hi_l[k]
    return np.array(track, dtype=np.int64)


def _scored_pairs(pairs: list[tuple[int, int]], idx: list[int], last: list[int], rows: list[list[float]],
                  match_distance_m: float, min_overlap: float) -> list[tuple[float, int, int]]:
    """(-score, position in ``idx``, track) of the pairs that score above 0: 1 + overlap
    (intersection over the smaller area) where that is >= ``min_overlap``, else
    1 - distance / ``match_distance_m`` for centres nearer than that."""
    x0, x1, s0, s1, area, cx, cy = rows
    scored, apart = [], []
    for i, j in pairs:
        a, b = idx[i], last[j]
        # numpy's minimum / maximum (a <= b -> a), which no NaN reaches here: (a, b) finite
        ix = (x1[a] if x1[a] <= x1[b] else x1[b]) - (x0[a] if x0[a] >= x0[b] else x0[b])
        iy = (s1[a] if s1[a] <= s1[b] else s1[b]) - (s0[a] if s0[a] >= s0[b] else s0[b])
        overlap = (ix if ix >= 0.0 else 0.0) * (iy if iy >= 0.0 else 0.0) / (area[a] if area[a] <= area[b] else area[b])
        if overlap >= min_overlap:
            scored.append((-(1.0 + overlap), i, j))
        else:
            apart.append((i, j, cx[a] - cx[b], cy[a] - cy[b]))
    if apart:
        dist = np.hypot([p[2] for p in apart], [p[3] for p in apart]).tolist()
        for (i, j, _, _), r in zip(apart, dist):
            if r < match_distance_m and 1.0 - r / match_distance_m > 0:
                scored.append((-(1.0 - r / match_distance_m), i, j))
    return scored


def group_median(values: np.ndarray, group: np.ndarray, n_groups: int) -> np.ndarray:
    """``np.median`` of ``values`` in each group ``0 .. n_groups - 1`` (none empty), exactly as
    it computes it: the middle value, or the mean of the two middle ones; NaN where the group
    holds a NaN."""
    values = np.asarray(values, float)
    order = np.lexsort((values, group))
    v, g = values[order], group[order]
    counts = np.bincount(g, minlength=n_groups)
    starts = np.cumsum(counts) - counts
    med = (v[starts + (counts - 1) // 2] + v[starts + counts // 2]) / 2
    med[np.add.reduceat(np.isnan(v), starts) > 0] = np.nan
    return med


def plant_records(gd: pd.DataFrame, track: np.ndarray, trigger_line_px: float, min_observations: int) -> pd.DataFrame:
    """One row per track with at least ``min_observations`` (in track order), from its
    observations (``gd`` not empty) in frame order: the decision observation (the first
    untruncated one whose near edge crossed the reference line, else the last untruncated
    one; truncated ones count only for a plant never seen whole), the causal extent (median
    over the decision observation and those before it) and the extent over all of them
    (``*_all_m``). Vectorized over the plants (:func:`group_median`)."""
    order = np.lexsort((gd["frame_index"].to_numpy(), track))
    o = {c: gd[c].to_numpy()[order] for c in ("frame_index", "truncated", "y_max_px", "stamp_ns", "speed_m_s",
                                              "x_min_m", "x_max_m", "s_near_m", "s_far_m")}
    tracks, n = track[order], len(order)
    starts = np.flatnonzero(np.r_[True, tracks[1:] != tracks[:-1]])
    sizes = np.diff(np.r_[starts, n])
    g = np.repeat(np.arange(len(starts)), sizes)                 # group of each observation
    full = ~o["truncated"].astype(bool)
    n_full = np.add.reduceat(full, starts)
    use = full | (n_full == 0)[g]
    row = np.arange(n)
    first_cross = np.minimum.reduceat(np.where(use & (o["y_max_px"] >= trigger_line_px), row, n), starts)
    k = np.where(first_cross < n, first_cross, np.maximum.reduceat(np.where(use, row, -1), starts))
    upto = use & (o["frame_index"] <= o["frame_index"][k][g])
    out = {"n_observations": sizes, "n_untruncated": n_full, "first_frame": o["frame_index"][starts],
           "last_frame": o["frame_index"][starts + sizes - 1], "trigger_frame": o["frame_index"][k],
           "trigger_stamp_ns": o["stamp_ns"][k], "trigger_speed_m_s": o["speed_m_s"][k]}
    for c in ("x_min_m", "x_max_m", "s_near_m", "s_far_m"):
        out[c] = group_median(o[c][upto], g[upto], len(starts))
    for c, of in (("s_near_all_m", "s_near_m"), ("s_far_all_m", "s_far_m")):
        out[c] = group_median(o[of][use], g[use], len(starts))
    keep = sizes >= min_observations
    return pd.DataFrame({c: np.asarray(v)[keep].astype("int64" if c.startswith(("n_", "first", "last", "trigger_f",
                                                                                "trigger_st")) else "float64")
                         for c, v in out.items()})


#: What the stage returns (checked by the runner: fieldeval.stages.graph.Table).
OUTPUTS: dict[str, Output] = {
    "plants": Table({"plant_key": "int64", "nozzle": "int64", "n_observations": "int64",
                     "n_untruncated": "int64", "first_frame": "int64", "last_frame": "int64",
                     "trigger_frame": "int64", "trigger_stamp_ns": "int64", "trigger_speed_m_s": "float64",
                     "x_min_m": "float64", "x_max_m": "float64", "s_near_m": "float64", "s_far_m": "float64",
                     "s_near_all_m": "float64", "s_far_all_m": "float64"}),
    "track_of_detection": Table({"det_id": "int64", "track": "int64"}),
}


@stage(version=2, sections=("rig", "register", "schedule"), outputs=OUTPUTS)
def register(localize: dict, cfg: Pipeline) -> dict:
    """Registered plants: ``plant_key`` (0..n-1 in order of first sight), extents in the
    odometry frame, nozzle, and the trigger observation."""
    gd = localize["ground_detections"]
    params = cfg.register
    cols = ["plant_key", "nozzle", "n_observations", "n_untruncated", "first_frame", "last_frame",
            "trigger_frame", "trigger_stamp_ns", "trigger_speed_m_s", "x_min_m", "x_max_m",
            "s_near_m", "s_far_m", "s_near_all_m", "s_far_all_m"]
    if len(gd) == 0:
        return {"plants": pd.DataFrame(columns=cols), "track_of_detection": pd.DataFrame(columns=["det_id", "track"])}
    track = associate(gd, params.match_distance_m)
    trigger_line_px = cfg.schedule.trigger_line_frac * localize["camera"]["height_px"]
    plants = plant_records(gd, np.asarray(track), trigger_line_px, params.min_observations)
    if len(plants):
        plants = plants.sort_values(["first_frame", "s_near_m"]).reset_index(drop=True)
        plants.insert(0, "plant_key", np.arange(len(plants), dtype=np.int64))
        centre = (plants["x_min_m"] + plants["x_max_m"]) / 2
        plants.insert(1, "nozzle", nozzle_for(centre.to_numpy(), cfg.rig.nozzle_x_m).astype(np.int64))
    else:
        plants = pd.DataFrame(columns=cols)
    return {"plants": plants[cols],
            "track_of_detection": pd.DataFrame({"det_id": gd["det_id"].to_numpy(), "track": track})}
