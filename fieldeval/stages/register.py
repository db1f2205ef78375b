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
    input order, so the result is deterministic.
    """
    box = gd[["x_min_m", "x_max_m", "s_near_m", "s_far_m"]].to_numpy(float)
    area = np.maximum((box[:, 1] - box[:, 0]) * (box[:, 3] - box[:, 2]), 1e-12)
    centre = np.column_stack([(box[:, 0] + box[:, 1]) / 2, (box[:, 2] + box[:, 3]) / 2])
    track = np.full(len(gd), -1, dtype=np.int64)
    last = np.empty(len(gd), np.int64)  # detection index of each track's latest observation
    n_tracks = 0
    s_lo, s_hi = np.minimum(box[:, 2], box[:, 3]), np.maximum(box[:, 2], box[:, 3])
    reach = max(float(match_distance_m), 0.0) + 1e-6   # + 1 um: rounding of the centre distance
    lo_edge, hi_edge = box[:, [0, 2]], box[:, [1, 3]]                  # (x_min, s_near), (x_max, s_far)
    for _, idx in gd.groupby("frame_index", sort=True).indices.items():
        idx = np.sort(idx)
        if n_tracks:
            cand = _candidates(last[:n_tracks], idx, s_lo, s_hi, reach, min_overlap)
            lb = last[cand]
            # intersection along x and along track at once: (detections, tracks, 2)
            inter = np.clip(np.minimum(hi_edge[idx, None], hi_edge[None, lb]) - np.maximum(lo_edge[idx, None], lo_edge[None, lb]),
                            0, None)
            overlap = inter[..., 0] * inter[..., 1] / np.minimum(area[idx, None], area[None, lb])
            d = centre[idx, None] - centre[None, lb]
            dist = np.hypot(d[..., 0], d[..., 1])
            near = np.where(dist < match_distance_m, 1.0 - dist / match_distance_m, 0.0)
            score = np.where(overlap >= min_overlap, 1.0 + overlap, near)
            i_s, j_s = np.nonzero(score > 0)
            pairs = sorted(zip((-score[i_s, j_s]).tolist(), i_s.tolist(), cand[j_s].tolist()))
            used_det, used_track = set(), set()
            for _, i, j in pairs:
                if i in used_det or j in used_track:
                    continue
                used_det.add(i)
                used_track.add(j)
                track[idx[i]] = j
                last[j] = idx[i]
        for k in idx:
            if track[k] < 0:
                track[k] = n_tracks
                last[n_tracks] = k
                n_tracks += 1
    return track


def _candidates(last: np.ndarray, idx: np.ndarray, s_lo: np.ndarray, s_hi: np.ndarray, reach_m: float,
                min_overlap: float) -> np.ndarray:
    """The tracks (ascending) that a detection of this frame could join: those whose last box
    reaches along track within ``reach_m`` of the frame's detections. A box that overlaps a
    detection's, or a centre nearer than the match distance, lies there; the others score 0,
    so leaving them out changes no match, and the work per frame no longer grows with the
    number of plants seen so far. Every track where ``min_overlap`` <= 0 (any box scores)."""
    if not min_overlap > 0:
        return np.arange(last.size)
    lo, hi = s_lo[idx], s_hi[idx]
    fin = np.isfinite(lo) & np.isfinite(hi)
    if not fin.any():
        return np.zeros(0, np.int64)
    return np.flatnonzero((s_hi[last] >= lo[fin].min() - reach_m) & (s_lo[last] <= hi[fin].max() + reach_m))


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
