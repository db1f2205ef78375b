"""register: one record per physical plant from the frames that saw it, and its nozzle.

Detections are joined frame by frame to the plant already seen whose ground box they
overlap most, or whose centre is nearest (below ``match_distance_m``), in the odometry frame. Each plant is assigned to the nozzle whose
zone holds its centre (Nasir Fig 4: zone boundaries halfway between nozzles). The decision
frame ("trigger") is the first untruncated observation whose near edge has crossed Zhou's
reference line (the image row at ``trigger_line_frac`` of the image height from the top, so
the line stays where it is on the ground whatever the image size); the extent used for timing is the median
of the observations up to and including it, so the replay stays causal.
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
    last: list[int] = []  # detection index of each track's latest observation
    for _, idx in gd.groupby("frame_index", sort=True).indices.items():
        idx = np.sort(idx)
        if last:
            lb = np.array(last)
            ix = np.clip(np.minimum(box[idx, None, 1], box[None, lb, 1]) - np.maximum(box[idx, None, 0], box[None, lb, 0]), 0, None)
            iy = np.clip(np.minimum(box[idx, None, 3], box[None, lb, 3]) - np.maximum(box[idx, None, 2], box[None, lb, 2]), 0, None)
            overlap = ix * iy / np.minimum(area[idx, None], area[None, lb])
            dist = np.hypot(centre[idx, None, 0] - centre[None, lb, 0], centre[idx, None, 1] - centre[None, lb, 1])
            score = np.where(overlap >= min_overlap, 1.0 + overlap, np.where(dist < match_distance_m, 1.0 - dist / match_distance_m, 0.0))
            pairs = sorted(((-score[i, j], i, j) for i, j in zip(*np.nonzero(score > 0))))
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
                track[k] = len(last)
                last.append(k)
    return track


def _plant_record(obs: pd.DataFrame, trigger_line_px: float) -> dict:
    full = obs[~obs["truncated"]]
    use = full if len(full) else obs
    crossed = use[use["y_max_px"] >= trigger_line_px]
    trig = crossed.iloc[0] if len(crossed) else use.iloc[-1]
    upto = use[use["frame_index"] <= trig["frame_index"]]
    return {
        "n_observations": len(obs),
        "n_untruncated": len(full),
        "first_frame": int(obs["frame_index"].min()),
        "last_frame": int(obs["frame_index"].max()),
        "trigger_frame": int(trig["frame_index"]),
        "trigger_stamp_ns": int(trig["stamp_ns"]),
        "trigger_speed_m_s": float(trig["speed_m_s"]),
        "x_min_m": float(upto["x_min_m"].median()),
        "x_max_m": float(upto["x_max_m"].median()),
        "s_near_m": float(upto["s_near_m"].median()),
        "s_far_m": float(upto["s_far_m"].median()),
        "s_near_all_m": float(use["s_near_m"].median()),
        "s_far_all_m": float(use["s_far_m"].median()),
    }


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
    records = []
    for _, obs in gd.assign(track=track).groupby("track", sort=True):
        if len(obs) < params.min_observations:
            continue
        records.append(_plant_record(obs.sort_values("frame_index"), trigger_line_px))
    plants = pd.DataFrame(records)
    if len(plants):
        plants = plants.sort_values(["first_frame", "s_near_m"]).reset_index(drop=True)
        plants.insert(0, "plant_key", np.arange(len(plants), dtype=np.int64))
        centre = (plants["x_min_m"] + plants["x_max_m"]) / 2
        plants.insert(1, "nozzle", nozzle_for(centre.to_numpy(), cfg.rig.nozzle_x_m).astype(np.int64))
    else:
        plants = pd.DataFrame(columns=cols)
    return {"plants": plants[cols],
            "track_of_detection": pd.DataFrame({"det_id": gd["det_id"].to_numpy(), "track": track})}
