"""Which target plants a log can judge (docs/architecture.md, "Trust at the edges").

A plant is evaluated only if, while the log ran, the boom passed it from ``margin`` before
its near edge to ``margin`` beyond its far edge inside the span in which the boom pose is
known, no damaged (lost) stretch of the log falls in that pass, and the camera saw the
whole plant in at least one decoded frame. The others are counted with the first reason
that excludes them: ``not_passed_by_boom`` (the log starts after or ends before the pass),
``damaged_gap`` (messages of the pass were lost), ``not_fully_seen`` (never entirely in
the camera's view: cut by the first or last frame, the image border, or lost frames).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

#: Slack when comparing a plant corner with the image border, so that a surveyed box
#: clipped exactly at the border still counts as seen (px), and for the pre-selection of
#: frames by the view's along-track hull (m).
PIXEL_TOLERANCE_PX = 1.0
VIEW_TOLERANCE_M = 0.01

REASONS = ("not_passed_by_boom", "damaged_gap", "not_fully_seen")


def boom_time_at(t_ns: np.ndarray, y_m: np.ndarray, y_query_m: np.ndarray) -> np.ndarray:
    """Time (ns, float) at which the boom first reached each along-track position: inverse of
    the running maximum of ``y(t)`` (the boom never goes back in the field frame)."""
    y_run = np.maximum.accumulate(y_m)
    i = np.clip(np.searchsorted(y_run, y_query_m, side="left"), 0, len(y_run) - 1)
    return t_ns.astype(np.float64)[i]


def plant_coverage(plants: pd.DataFrame, boom_t_ns: np.ndarray, boom_y_m: np.ndarray, boom_x_m: np.ndarray,
                   span: dict, frame_stamps_ns: np.ndarray, camera: dict, margin_m: float,
                   lost_ranges_ns: list[list[int]] | None = None) -> pd.DataFrame:
    """One row per plant (input order): ``plant_id, evaluated, reason`` (``""`` when evaluated).

    ``boom_*``: the boom's field-frame track (true pose, or the odometry taken as the field
    frame); ``span``: ``{"start_ns", "end_ns"}`` in which that pose is known;
    ``frame_stamps_ns``: stamps of the decoded frames; ``camera``: image size, ground-to-image
    homography and view hull relative to the boom (``localize``'s ``camera`` output);
    ``lost_ranges_ns``: ``[start, end]`` of each stretch a damaged log lost (``None`` =
    unbounded), from ``log.damage_report()``.
    """
    t = boom_t_ns.astype(np.float64)
    inside = (t >= span["start_ns"]) & (t <= span["end_ns"])
    t, y, x = t[inside], boom_y_m[inside], boom_x_m[inside]
    y_min = plants["y_min_m"].to_numpy(float)
    y_max = plants["y_max_m"].to_numpy(float)
    reason = np.full(len(plants), "", dtype=object)
    if len(t) < 2:
        reason[:] = "not_passed_by_boom"
        return _table(plants, reason)
    start, end = y[0], np.maximum.accumulate(y)[-1]
    passed = (start <= y_min - margin_m) & (end >= y_max + margin_m)
    reason[~passed] = "not_passed_by_boom"
    t_enter = boom_time_at(t, y, y_min - margin_m)
    t_leave = boom_time_at(t, y, y_max + margin_m)
    for lo, hi in lost_ranges_ns or []:   # None: open-ended (a cut file of unknown length)
        lo, hi = -np.inf if lo is None else lo, np.inf if hi is None else hi
        hit = (reason == "") & (t_enter <= hi) & (t_leave >= lo)
        reason[hit] = "damaged_gap"
    stamps = np.asarray(frame_stamps_ns, np.float64)
    stamps = stamps[(stamps >= span["start_ns"]) & (stamps <= span["end_ns"])]
    seen = _fully_seen(plants, np.interp(stamps, t, y), np.interp(stamps, t, x), camera)
    reason[(reason == "") & ~seen] = "not_fully_seen"
    return _table(plants, reason)


#: Plants whose frames are tested together in :func:`_fully_seen` (bounds its memory).
_PLANTS_PER_BLOCK = 256


def _fully_seen(plants: pd.DataFrame, frame_y_m: np.ndarray, frame_x_m: np.ndarray, camera: dict) -> np.ndarray:
    """True for each plant whose four ground corners all project inside the image of at
    least one frame (``camera``: ``width_px, height_px, ground_to_image, view_m``). Only the
    frames whose view hull can hold the plant along track are tested, all of a block of
    plants at once; the homography is applied element by element (no BLAS, whose rounding
    may depend on the array's shape)."""
    H = np.asarray(camera["ground_to_image"], float)
    w, h, view = camera["width_px"], camera["height_px"], camera["view_m"]
    order = np.argsort(frame_y_m, kind="stable")
    fy, fx = frame_y_m[order], frame_x_m[order]
    box = plants[["x_min_m", "x_max_m", "y_min_m", "y_max_m"]].to_numpy(float)
    first = np.searchsorted(fy, box[:, 3] - view["y_far_m"] - VIEW_TOLERANCE_M, side="left")
    n = np.maximum(np.searchsorted(fy, box[:, 2] - view["y_near_m"] + VIEW_TOLERANCE_M, side="right") - first, 0)
    out = np.zeros(len(plants), bool)
    tol = PIXEL_TOLERANCE_PX
    for b0 in range(0, len(plants), _PLANTS_PER_BLOCK):
        k = np.arange(b0, min(b0 + _PLANTS_PER_BLOCK, len(plants)))
        k = k[n[k] > 0]
        if not k.size:
            continue
        starts = np.cumsum(n[k]) - n[k]
        plant = np.repeat(k, n[k])                                   # one row per (plant, frame)
        frame = first[plant] + np.arange(plant.size) - np.repeat(starts, n[k])
        gx = box[plant][:, [0, 1, 1, 0]] - fx[frame, None]           # the four corners, boom-relative
        gy = box[plant][:, [2, 2, 3, 3]] - fy[frame, None]
        z = H[2, 0] * gx + H[2, 1] * gy + H[2, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = (H[0, 0] * gx + H[0, 1] * gy + H[0, 2]) / z
            v = (H[1, 0] * gx + H[1, 1] * gy + H[1, 2]) / z
        inside = (z > 0) & (u >= -0.5 - tol) & (u <= w - 0.5 + tol) & (v >= -0.5 - tol) & (v <= h - 0.5 + tol)
        out[k] = np.logical_or.reduceat(inside.all(axis=1), starts)
    return out


def _table(plants: pd.DataFrame, reason: np.ndarray) -> pd.DataFrame:
    return pd.DataFrame({"plant_id": plants["plant_id"].to_numpy(np.int64),
                         "evaluated": reason == "", "reason": reason.astype(str)})


def coverage_summary(table: pd.DataFrame) -> dict:
    """The ``coverage`` section of metrics.json."""
    counts = table["reason"].value_counts()
    return {"n_targets": int(len(table)), "n_evaluated": int(table["evaluated"].sum()),
            "not_evaluated": {r: int(counts.get(r, 0)) for r in REASONS}}
