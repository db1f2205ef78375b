"""Scene-grouped splits: near-identical views of one spot stay on one side of a split.

Field photo sets repeat a spot many times (and not always under consecutive numbers), so a
split by file name measures memory, not detection. Two images are the same scene when ORB
features (Rublee et al. 2011) matched with Lowe's ratio test agree on a RANSAC homography
with at least ``min_inliers`` inliers; scenes are the connected components of that graph.
Logs group by file (consecutive video frames overlap).
"""

from __future__ import annotations

import itertools

import cv2
import numpy as np
from scipy.sparse.csgraph import connected_components

from .data import Sample


def _features(image_bgr: np.ndarray, n_features: int, max_side_px: int):
    g = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
    s = max_side_px / max(g.shape)
    if s < 1:
        g = cv2.resize(g, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    kp, des = cv2.ORB_create(n_features).detectAndCompute(g, None)
    return np.float32([k.pt for k in kp]).reshape(-1, 2), des


def candidate_pairs(images: list[np.ndarray], *, all_pairs_up_to: int = 400, neighbours: int = 12,
                    order_window: int = 3) -> list[tuple[int, int]]:
    """Pairs to verify: all of them for small sets; for large ones each image with its
    ``neighbours`` nearest by a global descriptor (a 32 x 24 normalized grey thumbnail) and
    with the ``order_window`` next files (a camera shoots a spot in a burst)."""
    n = len(images)
    if n <= all_pairs_up_to:
        return list(itertools.combinations(range(n), 2))
    thumbs = []
    for im in images:
        t = cv2.resize(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), (32, 24), interpolation=cv2.INTER_AREA).astype(np.float32)
        t = (t - t.mean()) / (t.std() + 1e-6)
        thumbs.append(t.ravel())
    x = np.stack(thumbs)
    pairs: set[tuple[int, int]] = set()
    for i0 in range(0, n, 512):                       # blocks keep the distance matrix small
        d = ((x[i0:i0 + 512, None, :] - x[None, :, :]) ** 2).sum(-1)
        for r, row in enumerate(d):
            i = i0 + r
            row[i] = np.inf
            for j in np.argsort(row, kind="stable")[:neighbours]:
                pairs.add((min(i, int(j)), max(i, int(j))))
            for j in range(i + 1, min(n, i + 1 + order_window)):
                pairs.add((i, j))
    return sorted(pairs)


def homography_inliers(images: list[np.ndarray], *, n_features: int = 500, max_side_px: int = 320,
                       ratio: float = 0.75, reproj_px: float = 4.0) -> np.ndarray:
    """Symmetric matrix of RANSAC homography inlier counts between the pairs of
    :func:`candidate_pairs` (every pair for up to 400 images; 0 for pairs not verified)."""
    feats = [_features(im, n_features, max_side_px) for im in images]
    n = len(images)
    inl = np.zeros((n, n), np.int64)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    cv2.setRNGSeed(0)
    for i, j in candidate_pairs(images):
        (pi, di), (pj, dj) = feats[i], feats[j]
        if di is None or dj is None or len(di) < 8 or len(dj) < 8:
            continue
        good = [p[0] for p in bf.knnMatch(di, dj, k=2) if len(p) == 2 and p[0].distance < ratio * p[1].distance]
        if len(good) < 8:
            continue
        src = pi[[g.queryIdx for g in good]]
        dst = pj[[g.trainIdx for g in good]]
        _, mask = cv2.findHomography(src, dst, cv2.RANSAC, reproj_px)
        if mask is not None:
            inl[i, j] = inl[j, i] = int(mask.sum())
    return inl


def scene_groups(samples: list[Sample], *, min_inliers: int = 25) -> np.ndarray:
    """Scene label (0..k-1, in order of first appearance) of every sample. Samples that
    carry a ``group`` (logs) or a ``meta["scene"]`` (found before, see
    :func:`fieldeval.detection.crossval.cross_validate`) keep it; the others are grouped by
    feature matching."""
    labels = np.full(len(samples), -1, np.int64)
    named = {}
    free = [i for i, s in enumerate(samples) if not (s.group or s.meta.get("scene"))]
    for i, s in enumerate(samples):
        if s.group or s.meta.get("scene"):
            labels[i] = named.setdefault(s.group or s.meta["scene"], len(named))
    if free:
        inl = homography_inliers([samples[i].image_bgr for i in free])
        _, comp = connected_components(inl >= min_inliers, directed=False)
        labels[free] = comp + len(named)
    _, first = np.unique(labels, return_index=True)
    rank = {labels[k]: r for r, k in enumerate(sorted(first))}
    return np.array([rank[v] for v in labels], np.int64)


def split_by_group(groups: np.ndarray, fraction: float, seed: int, *, max_group_share: float = 0.5
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``(kept, held_out)`` index arrays: whole groups, taken in a seeded random order, go
    to the held-out part until it has ``fraction`` of the samples. A group larger than
    ``max_group_share`` of that target stays in the kept part (a held-out part of one big
    scene would say little). With a single group, the last ``fraction`` of it is held out
    (logs: a contiguous stretch of frames)."""
    groups = np.asarray(groups)
    n = len(groups)
    ids, sizes = np.unique(groups, return_counts=True)
    target = fraction * n
    if len(ids) == 1:
        k = int(round(n * (1 - fraction)))
        return np.arange(k), np.arange(k, n)
    held: list = []
    count = 0
    for g in np.random.default_rng(seed).permutation(ids):
        size = int(sizes[ids == g][0])
        if count >= target:
            break
        if size > max(1.0, max_group_share * target) or count + size > 1.25 * target:
            continue
        held.append(g)
        count += size
    mask = np.isin(groups, held)
    return np.flatnonzero(~mask), np.flatnonzero(mask)


def group_folds(groups: np.ndarray, k: int, seed: int, strata: np.ndarray | None = None) -> np.ndarray:
    """Fold number (0..k-1) of every sample for k-fold cross-validation by group: groups in
    a seeded random order, then largest first, each go to the fold that has the fewest
    samples of the group's stratum (then the fewest samples). ``strata``: an ordered label
    per sample (e.g. 1 = "several plants in view"); a group's stratum is its highest label,
    so that the few groups showing a rare condition at all land in different folds."""
    groups = np.asarray(groups)
    strata = np.zeros(len(groups), np.int64) if strata is None else np.asarray(strata)
    ids = np.random.default_rng(seed).permutation(np.unique(groups))
    sizes = np.array([(groups == g).sum() for g in ids])
    ids = ids[np.argsort(-sizes, kind="stable")]
    levels = np.unique(strata)
    count = np.zeros((k, len(levels)), np.int64)
    fold = np.zeros(len(groups), np.int64)
    for g in ids:
        member = groups == g
        level = int(np.searchsorted(levels, strata[member].max()))
        f = min(range(k), key=lambda j: (count[j, level], count[j].sum(), j))
        fold[member] = f
        count[f] += [int((strata[member] == v).sum()) for v in levels]
    return fold
