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


def _greedy(iou: np.ndarray, ignore: np.ndarray, threshold: float) -> np.ndarray:
    """For detections (rows, already in score order) the matched GT column or -1."""
    n_det, n_gt = iou.shape
    taken = np.zeros(n_gt, bool)
    match = np.full(n_det, -1, np.int64)
    for d in range(n_det):
        ok = ~taken & (iou[d] >= threshold)
        for pool in (ok & ~ignore, ok & ignore):
            if pool.any():
                cand = np.where(pool, iou[d], -1.0)
                g = int(np.argmax(cand))  # first maximum: lowest GT row on ties
                match[d] = g
                taken[g] = True
                break
    return match


def match_detections(dets: pd.DataFrame, gts: pd.DataFrame, iou_threshold: float = 0.5, *,
                     ignore_truncated: bool = False) -> pd.DataFrame:
    """Per-frame greedy matching (module docstring). One row per detection and one per
    unmatched ground-truth box: ``frame_index, det_index, gt_index, plant_id, score, iou,
    outcome``. ``det_index`` / ``gt_index`` are input row positions (-1 = none),
    ``plant_id`` -1 for an unmatched detection, ``iou`` NaN without a match, ``outcome`` one
    of ``tp, fp, fn, ignored``. Rows are ordered by frame, then detections by descending
    score, then unmatched ground truth by input row.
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
    d_frames_sorted, g_frames_sorted = d_frame[d_order], g_frame[g_order]
    cols: dict[str, list] = {c: [] for c in MATCH_COLUMNS}

    def emit(f, di, gi, pid, sc, iou, outcome):
        for c, v in zip(MATCH_COLUMNS, (f, di, gi, pid, sc, iou, outcome)):
            cols[c].append(v)

    for f in np.union1d(d_frame, g_frame):
        di = d_order[np.searchsorted(d_frames_sorted, f, "left"):np.searchsorted(d_frames_sorted, f, "right")]
        gi = g_order[np.searchsorted(g_frames_sorted, f, "left"):np.searchsorted(g_frames_sorted, f, "right")]
        iou = box_iou(db[di], gb[gi])
        match = _greedy(iou, g_ign[gi], iou_threshold)
        for k, d in enumerate(di):
            m = match[k]
            if m < 0:
                emit(int(f), int(d), -1, -1, float(score[d]), math.nan, "fp")
            else:
                g = gi[m]
                emit(int(f), int(d), int(g), int(g_pid[g]), float(score[d]), float(iou[k, m]),
                     "ignored" if g_ign[g] else "tp")
        matched = set(match[match >= 0].tolist())
        for m, g in enumerate(gi):
            if m not in matched:
                emit(int(f), -1, int(g), int(g_pid[g]), math.nan, math.nan, "ignored" if g_ign[g] else "fn")

    return pd.DataFrame({
        "frame_index": np.asarray(cols["frame_index"], np.int64),
        "det_index": np.asarray(cols["det_index"], np.int64),
        "gt_index": np.asarray(cols["gt_index"], np.int64),
        "plant_id": np.asarray(cols["plant_id"], np.int64),
        "score": np.asarray(cols["score"], float),
        "iou": np.asarray(cols["iou"], float),
        "outcome": pd.Series(cols["outcome"], dtype=object),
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
