"""Detector quality: P, R, F1 (Nasir Eq 12-14), mAP@50 and mAP@50:95 (COCO, pycocotools).

Detections of one image are an ``(n, 6)`` array ``x_min, y_min, x_max, y_max, score,
class`` in pixel-edge coordinates, like the ground truth of :class:`~.data.Sample`.

mAP is computed by ``pycocotools.cocoeval.COCOeval`` (101-point interpolated AP, at most
100 detections per image, averaged over classes; mAP@50:95 averages IoU 0.50:0.05:0.95).
P/R/F1 use the project's COCOeval-consistent greedy matcher
(:func:`fieldeval.evaluation.detection.match_detections`) at one confidence threshold.
Truncated ground-truth boxes (logs) can be ignored the COCO way in both: a detection
matched to one counts neither as TP nor as FP, an unmatched one is no FN (COCOeval's
area-range "ignore"; such boxes are given an area outside the evaluated range).
"""

from __future__ import annotations

import contextlib
import io
import math

import numpy as np
import pandas as pd

from ..evaluation.detection import match_detections, prf
from .data import Sample

IGNORED_AREA = 1e12  # outside COCOeval's 'all' area range [0, 1e10]: the box is ignored
MAX_DETS = 100


def _frames(samples: list[Sample], dets: list[np.ndarray], cls: int | None, conf: float,
            ignore_truncated: bool) -> tuple[pd.DataFrame, pd.DataFrame]:
    d_rows, g_rows = [], []
    for i, (s, d) in enumerate(zip(samples, dets)):
        d = np.asarray(d, float).reshape(-1, 6)
        d = d[d[:, 4] >= conf]
        if cls is not None:
            d = d[d[:, 5] == cls]
        d_rows += [(i, *r[:5]) for r in d]
        keep = np.ones(len(s.classes), bool) if cls is None else s.classes == cls
        for b, t in zip(s.boxes_px[keep], s.truncated[keep]):
            g_rows.append((i, len(g_rows), *b, bool(t) and ignore_truncated))
    cols = ["frame_index", "x_min_px", "y_min_px", "x_max_px", "y_max_px"]
    dd = pd.DataFrame(d_rows, columns=cols + ["score"]).astype({"frame_index": "int64"})
    gg = pd.DataFrame(g_rows, columns=["frame_index", "plant_id", *cols[1:], "truncated"])
    return dd, gg.astype({"frame_index": "int64", "plant_id": "int64", "truncated": bool})


def matches(samples: list[Sample], dets: list[np.ndarray], *, iou: float = 0.5, conf: float = 0.0,
            ignore_truncated: bool = False, n_classes: int = 1) -> pd.DataFrame:
    """Greedy COCOeval-consistent matches per class (``match_detections`` rows + ``class``)."""
    out = []
    for c in range(n_classes):
        dd, gg = _frames(samples, dets, c, conf, ignore_truncated)
        m = match_detections(dd, gg, iou, ignore_truncated=True)
        m["class"] = c
        out.append(m)
    return pd.concat(out, ignore_index=True)


def prf_at(samples: list[Sample], dets: list[np.ndarray], conf: float, *, iou: float = 0.5,
           ignore_truncated: bool = False, n_classes: int = 1) -> dict:
    """Precision, recall, F1 (Nasir Eq 13, 14, 12) of the detections with score >= ``conf``,
    TP/FP/FN summed over classes."""
    m = matches(samples, dets, iou=iou, conf=conf, ignore_truncated=ignore_truncated, n_classes=n_classes)
    tp, fp, fn = (int((m["outcome"] == k).sum()) for k in ("tp", "fp", "fn"))
    p, r, f1 = prf(tp, fp, fn)
    return {"precision": p, "recall": r, "f1": f1, "tp": tp, "fp": fp, "fn": fn, "confidence": float(conf)}


def best_f1_confidence(samples: list[Sample], dets: list[np.ndarray], *, iou: float = 0.5,
                       ignore_truncated: bool = False, n_classes: int = 1, floor: float = 0.0) -> tuple[float, float]:
    """``(confidence, F1)``: the score threshold (keep score >= it) that maximizes F1.

    Greedy matching takes detections in score order, so the matches of the detections
    above a threshold do not depend on those below it: one matching at ``floor`` gives
    TP(t) and FP(t) for every t. Ties in F1 go to the highest threshold."""
    m = matches(samples, dets, iou=iou, conf=floor, ignore_truncated=ignore_truncated, n_classes=n_classes)
    n_gt = int(m["outcome"].isin(["tp", "fn"]).sum())
    d = m[m["outcome"].isin(["tp", "fp"])].sort_values("score", ascending=False, kind="stable")
    if len(d) == 0 or n_gt == 0:
        return (1.0, 0.0) if n_gt else (floor, math.nan)
    score = d["score"].to_numpy()
    tp = np.cumsum(d["outcome"].to_numpy() == "tp")
    k = np.arange(1, len(d) + 1)
    last = np.r_[score[1:] != score[:-1], True]     # a threshold keeps all of a tied score
    f1 = np.where(last, 2 * tp / (k + n_gt), -1.0)
    best = int(np.argmax(f1))                        # first maximum = highest threshold
    return float(score[best]), float(f1[best])


def _coco(samples: list[Sample], dets: list[np.ndarray], n_classes: int, ignore_truncated: bool):
    from pycocotools.coco import COCO

    images, anns = [], []
    for i, s in enumerate(samples, start=1):
        images.append({"id": i, "width": int(s.width_px), "height": int(s.height_px)})
        for b, c, t in zip(s.boxes_px, s.classes, s.truncated):
            w, h = float(b[2] - b[0]), float(b[3] - b[1])
            anns.append({"id": len(anns) + 1, "image_id": i, "category_id": int(c) + 1,
                         "bbox": [float(b[0]), float(b[1]), w, h], "iscrowd": 0,
                         "area": IGNORED_AREA if (t and ignore_truncated) else w * h})
    gt = COCO()
    gt.dataset = {"images": images, "annotations": anns,
                  "categories": [{"id": c + 1, "name": str(c)} for c in range(n_classes)]}
    gt.createIndex()
    results = []
    for i, d in enumerate(dets, start=1):
        d = np.asarray(d, float).reshape(-1, 6)
        d = d[np.lexsort((np.arange(len(d)), -d[:, 4]))][:MAX_DETS]
        for r in d:
            results.append({"image_id": i, "category_id": int(r[5]) + 1, "score": float(r[4]),
                            "bbox": [float(r[0]), float(r[1]), float(r[2] - r[0]), float(r[3] - r[1])]})
    return gt, results


def coco_map(samples: list[Sample], dets: list[np.ndarray], *, n_classes: int = 1,
             ignore_truncated: bool = False) -> dict:
    """``map50``, ``map50_95`` (COCOeval stats[1], stats[0]); NaN without ground truth,
    0 without detections."""
    from pycocotools.cocoeval import COCOeval

    quiet = io.StringIO()
    with contextlib.redirect_stdout(quiet):
        gt, results = _coco(samples, dets, n_classes, ignore_truncated)
        if not gt.dataset["annotations"]:
            return {"map50": math.nan, "map50_95": math.nan}
        if not results:
            return {"map50": 0.0, "map50_95": 0.0}
        dt = gt.loadRes(results)
        ev = COCOeval(gt, dt, "bbox")
        ev.params.imgIds = [im["id"] for im in gt.dataset["images"]]
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    stats = ev.stats
    return {"map50": max(float(stats[1]), 0.0), "map50_95": max(float(stats[0]), 0.0)}


def interpolated_ap(samples: list[Sample], dets: list[np.ndarray], *, iou: float = 0.5,
                    ignore_truncated: bool = False, n_classes: int = 1) -> float:
    """COCO's 101-point interpolated AP at one IoU from the project's own greedy matcher
    (a second implementation next to pycocotools; mean over classes with ground truth).
    Like COCOeval, only the best ``MAX_DETS`` detections per image count."""
    capped = []
    for d in dets:
        d = np.asarray(d, float).reshape(-1, 6)
        capped.append(d[np.lexsort((np.arange(len(d)), -d[:, 4]))][:MAX_DETS])
    aps = []
    every = matches(samples, capped, iou=iou, ignore_truncated=ignore_truncated, n_classes=n_classes)
    for c in range(n_classes):
        m = every[every["class"] == c]
        n_gt = int(m["outcome"].isin(["tp", "fn"]).sum())
        if n_gt == 0:
            continue
        d = m[m["outcome"].isin(["tp", "fp"])].sort_values("score", ascending=False, kind="mergesort")
        tp = np.cumsum(d["outcome"].to_numpy() == "tp")
        fp = np.cumsum(d["outcome"].to_numpy() == "fp")
        rec = tp / n_gt
        prec = tp / np.maximum(tp + fp, np.finfo(float).eps)
        prec = np.maximum.accumulate(prec[::-1])[::-1] if len(prec) else prec
        points = np.linspace(0, 1, 101)
        idx = np.searchsorted(rec, points, side="left")
        aps.append(float(np.mean([prec[i] if i < len(prec) else 0.0 for i in idx])))
    return float(np.mean(aps)) if aps else math.nan
