"""Anchor sizes from the data: k-means on box widths and heights with the 1 - IoU distance
(Redmon & Farhadi 2017, YOLOv2 "dimension clusters"), seeded k-means++ start."""

from __future__ import annotations

import numpy as np


def wh_iou(wh: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """IoU of boxes and centroids sharing a corner: ``(n, k)``."""
    inter = np.minimum(wh[:, None, 0], centres[None, :, 0]) * np.minimum(wh[:, None, 1], centres[None, :, 1])
    return inter / (wh[:, None].prod(-1) + centres[None].prod(-1) - inter)


def kmeans_anchors(wh: np.ndarray, k: int, seed: int = 0, iterations: int = 100) -> np.ndarray:
    """``k`` anchors ``(k, 2)`` sorted by area. Fewer distinct boxes than ``k``: the
    missing anchors are spread by factors of 2 around the data."""
    wh = np.asarray(wh, float).reshape(-1, 2)
    wh = wh[(wh > 0).all(1)]
    if len(wh) == 0:
        wh = np.array([[32.0, 32.0]])
    rng = np.random.default_rng(seed)
    uniq = np.unique(wh, axis=0)
    if len(uniq) < k:
        g = np.exp(np.log(uniq).mean(0))
        cent = np.array([g * 2.0 ** (i - (k - 1) / 2) for i in range(k)])
        return cent[np.argsort(cent.prod(1))]
    cent = wh[[rng.integers(len(wh))]]
    while len(cent) < k:                          # k-means++ on the 1 - IoU distance
        d = 1 - wh_iou(wh, cent).max(1)
        p = d / d.sum() if d.sum() > 0 else np.full(len(wh), 1 / len(wh))
        cent = np.vstack([cent, wh[rng.choice(len(wh), p=p)]])
    for _ in range(iterations):
        assign = wh_iou(wh, cent).argmax(1)
        new = np.array([np.median(wh[assign == j], 0) if (assign == j).any() else cent[j] for j in range(k)])
        if np.allclose(new, cent):
            break
        cent = new
    return cent[np.argsort(cent.prod(1))]
