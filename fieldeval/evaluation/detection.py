"""Detection precision, recall and F1 at an IoU threshold (Nasir et al. 2023, Eq 12-14).

    F1 = 2 P R / (P + R)     (Eq 12)
    P  = TP / (TP + FP)      (Eq 13)
    R  = TP / (TP + FN)      (Eq 14)

Matching follows COCOeval (pycocotools) per frame: detections in descending score order
(ties: lower input row first) each take the still-unmatched ground-truth box of highest IoU,
provided IoU >= ``iou_threshold`` (ties: lower input row first); each ground-truth box is
matched at most once. Boxes are continuous pixel coordinates, area = width * height.

Ignoring truncated boxes (``ignore_truncated=True``, the COCO "ignore" idea): ground-truth
boxes flagged ``truncated`` (clipped by the image border) are matched only when no regular
box qualifies; such a box and the detection matched to it count neither as TP nor as FN/FP,
and an unmatched truncated box is no FN. A detection of a half-visible plant is thus neither
rewarded nor punished.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from .deviation import require_columns

BOX_COLUMNS = ("x_min_px", "y_min_px", "x_max_px", "y_max_px")
MATCH_COLUMNS = ("frame_index", "det_index", "gt_index", "plant_id", "score", "iou", "outcome")


def _boxes(df: pd.DataFrame, what: str) -> np.ndarray:
    b = df[list(BOX_COLUMNS)].to_numpy(float).reshape(-1, 4)
    bad = ~np.isfinite(b).all(axis=1) | (b[:, 2] < b[:, 0]) | (b[:, 3] < b[:, 1])
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise FieldevalError(f"{what}: row {i}: box must be finite with x_min_px <= x_max_px and "
                             f"y_min_px <= y_max_px, got {b[i].tolist()}")
    return b


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix [len(a), len(b)] of boxes (x_min, y_min, x_max, y_max); 0 where the union is 0."""
    a = np.asarray(a, float).reshape(-1, 4)
    b = np.asarray(b, float).reshape(-1, 4)
    iw = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0.0, None)
    ih = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0.0, None)
    inter = iw * ih
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0.0, inter / np.where(union > 0.0, union, 1.0), 0.0)


def _pair_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of the boxes ``a[k]`` and ``b[k]`` pairwise, the operations of :func:`box_iou`."""
    iw = np.clip(np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0]), 0.0, None)
    ih = np.clip(np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1]), 0.0, None)
    inter = iw * ih
    union = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]) + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0.0, inter / np.where(union > 0.0, union, 1.0), 0.0)


def _greedy_all(d_rank: np.ndarray, pair_d: np.ndarray, pair_g: np.ndarray, iou: np.ndarray, ignore: np.ndarray,
                threshold: float, n_det: int, n_gt: int) -> np.ndarray:
    """COCOeval's greedy matching (module doc) in every frame at once: the k-th detection (score
    order) of all frames in one numpy step, since frames share no boxes. ``pair_d``/``pair_g``:
    every (detection, ground truth) of the same frame, ``pair_g`` a position in the frame's
    ground truth in input-row order; returns each detection's matched ``pair_g`` entry or -1."""
    match = np.full(n_det, -1, np.int64)
    taken = np.zeros(n_gt, bool)
    rank = d_rank[pair_d]
    ok = iou >= threshold
    order = np.argsort(rank, kind="stable")
    bounds = np.searchsorted(rank[order], np.arange(int(d_rank.max()) + 2 if n_det else 1))
    for r in range(len(bounds) - 1):
        sel = order[bounds[r]:bounds[r + 1]]
        sel = sel[ok[sel] & ~taken[pair_g[sel]]]
        if sel.size == 0:
            continue
        # per detection: regular boxes before truncated ones, highest IoU, lowest GT row
        sel = sel[np.lexsort((pair_g[sel], -iou[sel], ignore[pair_g[sel]], pair_d[sel]))]
        first = sel[np.unique(pair_d[sel], return_index=True)[1]]
        match[pair_d[first]] = pair_g[first]
        taken[pair_g[first]] = True
    return match


def match_detections(dets: pd.DataFrame, gts: pd.DataFrame, iou_threshold: float = 0.5, *,
                     ignore_truncated: bool = False) -> pd.DataFrame:
    """Per-frame greedy matching (module docstring). One row per detection and one per
    unmatched ground-truth box: ``frame_index, det_index, gt_index, plant_id, score, iou,
    outcome``. ``det_index`` / ``gt_index`` are input row positions (-1 = none),
    ``plant_id`` -1 for an unmatched detection, ``iou`` NaN without a match, ``outcome`` one
    of ``tp, fp, fn, ignored``. Rows are ordered by frame, then detections by descending
    score, then unmatched ground truth by input row. All frames are matched at once
    (:func:`_greedy_all`), with the same result as a loop over frames.
    """
    if not 0.0 < iou_threshold <= 1.0:
        raise FieldevalError(f"iou_threshold must be in (0, 1], got {iou_threshold}")
    require_columns(dets, ("frame_index", *BOX_COLUMNS, "score"), "detections")
    require_columns(gts, ("frame_index", "plant_id", *BOX_COLUMNS, *(("truncated",) if ignore_truncated else ())),
                    "ground-truth boxes")
    db, gb = _boxes(dets, "detections"), _boxes(gts, "ground-truth boxes")
    score = dets["score"].to_numpy(float)
    if np.isnan(score).any():
        raise FieldevalError(f"detections: row {int(np.flatnonzero(np.isnan(score))[0])}: score is NaN")
    d_frame = dets["frame_index"].to_numpy(np.int64)
    g_frame = gts["frame_index"].to_numpy(np.int64)
    g_pid = gts["plant_id"].to_numpy(np.int64)
    g_ign = gts["truncated"].to_numpy(bool) if ignore_truncated else np.zeros(len(gts), bool)

    d_order = np.lexsort((np.arange(len(dets)), -score, d_frame))
    g_order = np.lexsort((np.arange(len(gts)), g_frame))
    fd, fg, ign = d_frame[d_order], g_frame[g_order], g_ign[g_order]
    n_det, n_gt = d_order.size, g_order.size
    lo, hi = np.searchsorted(fg, fd, "left"), np.searchsorted(fg, fd, "right")
    n_pairs = hi - lo
    p_start = np.cumsum(n_pairs) - n_pairs
    pair_d = np.repeat(np.arange(n_det), n_pairs)
    pair_g = lo[pair_d] + np.arange(pair_d.size) - p_start[pair_d]
    iou = _pair_iou(db[d_order][pair_d], gb[g_order][pair_g])
    d_rank = np.arange(n_det) - np.searchsorted(fd, fd, "left")
    match = _greedy_all(d_rank, pair_d, pair_g, iou, ign, iou_threshold, n_det, n_gt)

    hit = match >= 0
    m = np.where(hit, match, 0)
    taken = np.zeros(n_gt, bool)
    taken[match[hit]] = True
    free = np.flatnonzero(~taken)
    det_iou = np.full(n_det, math.nan)
    det_iou[hit] = iou[p_start[hit] + match[hit] - lo[hit]]
    det_out = np.where(hit, np.where(ign[m], "ignored", "tp") if n_gt else "fp", "fp")
    frame = np.concatenate([fd, fg[free]])
    row = np.lexsort((np.arange(frame.size), np.r_[np.zeros(n_det, np.int64), np.ones(free.size, np.int64)], frame))
    g_of_det = np.where(hit, g_order[m] if n_gt else -1, -1)
    return pd.DataFrame({
        "frame_index": frame[row],
        "det_index": np.concatenate([d_order, np.full(free.size, -1, np.int64)])[row].astype(np.int64),
        "gt_index": np.concatenate([g_of_det, g_order[free]])[row].astype(np.int64),
        "plant_id": np.concatenate([np.where(hit, g_pid[g_of_det] if n_gt else -1, -1), g_pid[g_order[free]]])[row]
        .astype(np.int64),
        "score": np.concatenate([score[d_order], np.full(free.size, math.nan)])[row],
        "iou": np.concatenate([det_iou, np.full(free.size, math.nan)])[row],
        "outcome": pd.Series(np.concatenate([det_out, np.where(ign[free], "ignored", "fn")])[row].tolist(),
                             dtype=object),
    })


def prf(tp: int, fp: int, fn: int) -> tuple[float, float, float]:
    """Nasir Eq 13, 14, 12: precision, recall, F1 (NaN where the denominator is 0)."""
    p = tp / (tp + fp) if tp + fp else math.nan
    r = tp / (tp + fn) if tp + fn else math.nan
    if math.isnan(p) or math.isnan(r):
        f1 = math.nan
    else:
        f1 = 2.0 * p * r / (p + r) if p + r else 0.0
    return p, r, f1


def detection_prf(dets: pd.DataFrame, gts: pd.DataFrame, iou_threshold: float = 0.5,
                  ignore_truncated: bool = False, *, frame_indices: Iterable[int] | None = None) -> dict:
    """``precision, recall, f1, tp, fp, fn, n_frames`` (Nasir Eq 12-14) over all frames, plus
    ``n_ignored_gt`` (truncated boxes set aside), ``n_ignored_det`` (detections matched to
    them), ``iou_threshold`` and ``ignore_truncated``. ``n_frames`` counts the frames present in either table and in
    ``frame_indices`` (pass every evaluated frame so frames with neither count too).
    """
    m = match_detections(dets, gts, iou_threshold, ignore_truncated=ignore_truncated)
    counts = m["outcome"].value_counts()
    ignored = m["outcome"] == "ignored"
    tp, fp, fn = (int(counts.get(k, 0)) for k in ("tp", "fp", "fn"))
    frames = set(m["frame_index"].tolist())
    if frame_indices is not None:
        frames.update(int(f) for f in frame_indices)
    p, r, f1 = prf(tp, fp, fn)
    return {"precision": p, "recall": r, "f1": f1, "tp": tp, "fp": fp, "fn": fn, "n_frames": len(frames),
            "n_ignored_gt": int((ignored & (m["gt_index"] >= 0)).sum()),
            "n_ignored_det": int((ignored & (m["det_index"] >= 0)).sum()), "iou_threshold": float(iou_threshold),
            "ignore_truncated": bool(ignore_truncated)}
