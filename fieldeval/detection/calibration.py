"""Scores that mean the same on a new field: calibration and a flat operating point (issue 23).

A detector's score ranks well on new scenes but its level shifts: a threshold picked where
the held-out F1 peaks falls on the steep side of the curve elsewhere. Two remedies:

- **Calibration** (Platt 1999, in logit space; Guo et al. 2017's temperature plus a bias):
  ``p = sigmoid(a logit(s) + b)``, fitted by maximum likelihood on the pooled held-out
  detections labelled true or false positive at IoU 0.5, so that a score says how often a
  detection of that score is a plant. Monotone: the ranking, and so mAP, is unchanged.
- **A flat operating point**: the calibrated confidence ``c`` whose worst F1 over the window
  ``[c - w, c + w]`` is highest, instead of the peak of F1 itself: scores that shift by up to
  ``w`` on a new field cost little.

The expected calibration error (Naeini et al. 2015) bins detections by score and weighs
each bin's gap between mean score and share of true positives by its size.
"""

from __future__ import annotations

import math

import numpy as np

from .data import Sample

#: Half-width of the window of calibrated confidence over which the operating point's F1 must hold.
FLAT_WINDOW = 0.1
#: Calibrated confidences searched for the operating point.
GRID = np.round(np.arange(0.02, 0.981, 0.005), 3)
#: Scores are clipped to this distance from 0 and 1 before the logit.
EPS = 1e-6
#: ECE: equal-width bins, over detections with a (calibrated) score at least this.
ECE_BINS, ECE_FLOOR = 10, 0.05
#: The calibration is fitted on detections scored at least this (the thousands of near-zero
#: background boxes below it would set the slope where no threshold is ever put).
FIT_FLOOR = 0.01


def labelled(samples: list[Sample], dets: list[np.ndarray], *, iou: float = 0.5, n_classes: int = 1
             ) -> tuple[np.ndarray, np.ndarray, int]:
    """``(scores, is_tp, n_gt)``: every detection's score, whether the greedy COCO-style
    matcher made it a true positive at ``iou``, and the number of ground-truth boxes."""
    from .metrics import matches  # pandas: only where detections are scored, not where scores are calibrated

    m = matches(samples, dets, iou=iou, n_classes=n_classes)
    d = m[m["outcome"].isin(["tp", "fp"])]
    n_gt = int(m["outcome"].isin(["tp", "fn"]).sum())
    return d["score"].to_numpy(float), (d["outcome"] == "tp").to_numpy(), n_gt


def _logit(s: np.ndarray) -> np.ndarray:
    s = np.clip(np.asarray(s, float), EPS, 1 - EPS)
    return np.log(s / (1 - s))


def fit_platt(scores: np.ndarray, is_tp: np.ndarray) -> dict:
    """``{"kind": "platt", "a", "b"}`` maximizing the likelihood of ``is_tp`` under
    ``sigmoid(a logit(s) + b)`` over the detections scored >= :data:`FIT_FLOOR` (Newton's
    method on the convex negative log-likelihood, a tiny ridge on ``a - 1`` and ``b`` so
    that separable data stay finite)."""
    keep = np.asarray(scores) >= FIT_FLOOR
    x, y = _logit(np.asarray(scores)[keep]), np.asarray(is_tp, float)[keep]
    w = np.array([1.0, 0.0])
    ridge = 1e-6 * max(len(x), 1)
    for _ in range(100):
        z = w[0] * x + w[1]
        p = 1 / (1 + np.exp(-z))
        g = np.array([np.sum((p - y) * x) + ridge * (w[0] - 1), np.sum(p - y) + ridge * w[1]])
        r = p * (1 - p)
        h = np.array([[np.sum(r * x * x) + ridge, np.sum(r * x)], [np.sum(r * x), np.sum(r) + ridge]])
        step = np.linalg.solve(h, g)
        w = w - step
        if np.max(np.abs(step)) < 1e-10:
            break
    return {"kind": "platt", "a": round(float(w[0]), 6), "b": round(float(w[1]), 6)}


def apply(scores: np.ndarray, calibration: dict | None) -> np.ndarray:
    """Calibrated scores (``calibration`` None: the scores as they are)."""
    if not calibration:
        return np.asarray(scores)
    if calibration.get("kind") != "platt":
        raise ValueError(f"unknown score calibration {calibration.get('kind')!r}")
    s = np.asarray(scores)
    z = calibration["a"] * _logit(s) + calibration["b"]
    return (1 / (1 + np.exp(-z))).astype(s.dtype if s.dtype.kind == "f" else float)


def calibrated(dets: list[np.ndarray], calibration: dict | None) -> list[np.ndarray]:
    """Detections ``(n, 6)`` with their score column calibrated."""
    out = []
    for d in dets:
        d = np.array(d, float).reshape(-1, 6)
        d[:, 4] = apply(d[:, 4], calibration)
        out.append(d)
    return out


def expected_calibration_error(scores: np.ndarray, is_tp: np.ndarray, *, bins: int = ECE_BINS,
                               floor: float = ECE_FLOOR) -> float:
    """ECE of detections with score >= ``floor``: sum over equal-width bins of
    ``n_bin / n * |mean score - share of TP|``; NaN when none is left."""
    s, y = np.asarray(scores, float), np.asarray(is_tp, float)
    keep = s >= floor
    s, y = s[keep], y[keep]
    if not len(s):
        return math.nan
    idx = np.minimum((s * bins).astype(int), bins - 1)
    n = np.bincount(idx, minlength=bins)
    gap = np.abs(np.bincount(idx, s, bins) - np.bincount(idx, y, bins))
    return float(gap.sum() / n.sum())


def f1_at(scores: np.ndarray, is_tp: np.ndarray, n_gt: int, confidences: np.ndarray) -> np.ndarray:
    """F1 (Nasir Eq 12) of the detections with score >= each confidence (greedy matching in
    score order: the matches above a threshold do not depend on those below it)."""
    order = np.argsort(-np.asarray(scores), kind="stable")
    s = np.asarray(scores)[order]
    tp = np.r_[0, np.cumsum(np.asarray(is_tp)[order])]
    k = np.searchsorted(-s, -np.asarray(confidences), side="right")      # detections with score >= c
    denom = k + n_gt
    return np.where(denom > 0, 2 * tp[k] / np.maximum(denom, 1), 0.0)


def flat_operating_point(scores: np.ndarray, is_tp: np.ndarray, n_gt: int, *, window: float = FLAT_WINDOW
                         ) -> dict:
    """``{"confidence", "f1", "f1_window_min", "peak_confidence", "peak_f1"}``: the grid
    confidence whose smallest F1 over ``[c - window, c + window]`` is largest (ties: the
    higher confidence), its F1, and the peak of F1 for comparison."""
    step = float(GRID[1] - GRID[0])
    half = int(round(window / step))
    around = np.clip(np.round(np.arange(-half, len(GRID) + half) * step + GRID[0], 6), 0.0, 1.0)
    f1_around = f1_at(scores, is_tp, n_gt, around)
    f1 = f1_around[half:half + len(GRID)]
    worst = np.lib.stride_tricks.sliding_window_view(f1_around, 2 * half + 1).min(1)
    i = len(GRID) - 1 - int(np.argmax(worst[::-1]))
    j = len(GRID) - 1 - int(np.argmax(f1[::-1]))
    return {"confidence": float(GRID[i]), "f1": round(float(f1[i]), 4), "f1_window_min": round(float(worst[i]), 4),
            "window": window, "peak_confidence": float(GRID[j]), "peak_f1": round(float(f1[j]), 4)}
