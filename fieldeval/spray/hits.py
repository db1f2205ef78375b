"""Does a droplet's path segment touch the plant cloud, and where (Zhou et al. 2021, Eq 15-19).

A droplet moving from ``B`` to ``C`` in one step lands on the plant if some cloud point ``A``
is close enough to the segment. The paper's criterion (Eq 19, ``criterion="ellipsoid"``):
``AB + AC - BC < 2 r``, which holds inside the prolate ellipsoid with foci B, C and major
axis ``BC + 2 r``. Its equivalent distance test (``criterion="capsule"``, default): the
distance from ``A`` to the segment is below ``r``. Both accept every point within ``r`` of
the segment's ends and every point within ``r`` of its middle (the ellipsoid is somewhat
wider in the middle of long segments: semi-minor axis ``sqrt(r BC + r^2)``).

The threshold: with points no closer than ``d_s`` (Poisson-style downsampling), the paper
argues a segment crossing the cloud passes within ``sqrt(5) d_s / 2`` of some point. The text
as extracted prints ``sqrt(5 d_s / 2)``, which is not a length; ``sqrt(5) d_s / 2`` (half the
diagonal of a ``d_s x 2 d_s`` cell, the largest hole a maximal ``d_s`` sampling can leave)
is used here.

Among all points that satisfy the criterion the one with the largest z is the deposit
(the paper: "points with maximum coordinate value in the z-axis"); equally high points (a
level leaf) go to the one nearest the path.

Implementation: a segment is first rejected by its bounding box against the cloud's, then by
the distance from its midpoint to the nearest cloud point (a KD-tree query: any accepted point
lies within ``|BC| / 2 + r`` of the midpoint); the few that remain get their candidate points
(k nearest within that ball, completed by a ball query when k is not enough) tested exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import FieldevalError

CRITERIA = ("capsule", "ellipsoid")
_K = 16


@dataclass(frozen=True)
class CloudIndex:
    """A plant cloud ready for hit tests."""

    points_m: np.ndarray
    tree: cKDTree
    lo_m: np.ndarray
    hi_m: np.ndarray
    hit_radius_m: float
    #: distance from each cell centre of a padded grid over the cloud to the nearest point
    grid_lo_m: np.ndarray
    grid_cell_m: float
    grid_dist_m: np.ndarray


def hit_radius_for_spacing(spacing_m: float) -> float:
    """The paper's threshold sqrt(5) d_s / 2 for a cloud downsampled to ``d_s``."""
    return float(np.sqrt(5.0) * spacing_m / 2.0)


def build_index(
    points_m: np.ndarray, *, spacing_m: float | None = None, hit_radius_m: float | None = None
) -> CloudIndex:
    """KD-tree and bounds of a cloud (N, 3).

    The hit radius is ``hit_radius_m`` if given, else ``sqrt(5)/2`` times ``spacing_m``, else
    times the cloud's median nearest-neighbour distance (for clouds of unknown spacing).
    """
    pts = np.ascontiguousarray(points_m, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise FieldevalError(f"plant cloud must be a non-empty (N, 3) array, got shape {pts.shape}")
    tree = cKDTree(pts)
    if hit_radius_m is None:
        if spacing_m is None:
            if len(pts) < 2:
                raise FieldevalError("a one-point plant cloud needs an explicit hit radius")
            d, _ = tree.query(pts, k=2)
            spacing_m = float(np.median(d[:, 1]))
        hit_radius_m = hit_radius_for_spacing(spacing_m)
    if not hit_radius_m > 0:
        raise FieldevalError(f"hit radius must be > 0 m, got {hit_radius_m}")
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    cell = 2.0 * hit_radius_m
    pad = 4.0 * hit_radius_m + cell
    while np.prod(np.ceil((hi - lo + 2 * pad) / cell) + 1) > 2_000_000:
        cell *= 1.5
    glo = lo - pad
    shape = tuple(int(s) for s in np.ceil((hi - lo + 2 * pad) / cell) + 1)
    centres = (
        glo + (np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), axis=-1) + 0.5) * cell
    )
    gdist, _ = tree.query(centres.reshape(-1, 3), k=1)
    return CloudIndex(
        pts, tree, lo, hi, float(hit_radius_m), glo, cell, gdist.reshape(shape).astype(np.float32)
    )


def _accept(
    a: np.ndarray, b: np.ndarray, p: np.ndarray, r: float, criterion: str
) -> tuple[np.ndarray, np.ndarray]:
    """Criterion for segment ends a, b (M, 1, 3) and points p (M, K, 3) -> (M, K) accepted,
    and the squared point-to-segment distance (M, K) used to break height ties."""
    ab = b - a
    L2 = np.sum(ab * ab, axis=-1)
    t = np.sum((p - a) * ab, axis=-1) / np.where(L2 > 0.0, L2, 1.0)
    foot = a + np.clip(t, 0.0, 1.0)[..., None] * ab
    d2 = np.sum((p - foot) ** 2, axis=-1)
    if criterion == "ellipsoid":  # Eq 19: AB + AC - BC < 2 r (A the point, B, C the ends)
        ok = (np.linalg.norm(p - a, axis=-1) + np.linalg.norm(p - b, axis=-1) - np.sqrt(L2)) < 2.0 * r
        return ok, d2
    return d2 < r * r, d2


def _pick(ok: np.ndarray, z: np.ndarray, d2: np.ndarray, idx: np.ndarray, none: int) -> np.ndarray:
    """Per row: the accepted point with the largest z; ties: nearest the segment, then lowest index."""
    zz = np.where(ok, z, -np.inf)
    top = ok & (zz == zz.max(axis=1, keepdims=True))
    dd = np.where(top, d2, np.inf)
    top &= dd == dd.min(axis=1, keepdims=True)
    best = np.where(top, idx, none).min(axis=1)
    return np.where(ok.any(axis=1), best, -1)


def segment_hits(
    index: CloudIndex, a_m: np.ndarray, b_m: np.ndarray, criterion: str = "capsule"
) -> np.ndarray:
    """Cloud point hit by each segment ``a_m[i] -> b_m[i]`` (both (M, 3)); -1 where none.

    Of all accepted points the highest (largest z) is returned; among equally high points the
    one nearest the segment, then the lowest index.
    """
    if criterion not in CRITERIA:
        raise FieldevalError(f"unknown hit criterion {criterion!r}; expected one of {', '.join(CRITERIA)}")
    a = np.asarray(a_m, dtype=float).reshape(-1, 3)
    b = np.asarray(b_m, dtype=float).reshape(-1, 3)
    out = np.full(len(a), -1, dtype=np.int64)
    r = index.hit_radius_m
    near = np.ones(len(a), dtype=bool)
    for c in range(3):
        ac, bc = a[:, c], b[:, c]
        near &= (np.maximum(ac, bc) + r >= index.lo_m[c]) & (np.minimum(ac, bc) - r <= index.hi_m[c])
    rows = np.flatnonzero(near)
    if rows.size == 0:
        return out
    a, b = a[rows], b[rows]
    mid = 0.5 * (a + b)
    ab = b - a
    reach = 0.5 * np.sqrt(np.einsum("ij,ij->i", ab, ab)) + r
    # grid: a point within ``reach`` of the midpoint is within reach + half a cell diagonal of
    # the midpoint's cell centre (float32 rounding covered by the 1e-6 m slack)
    cell = np.floor((mid - index.grid_lo_m) / index.grid_cell_m).astype(np.int64)
    shape = np.array(index.grid_dist_m.shape)
    inside = np.all((cell >= 0) & (cell < shape), axis=1)
    cd = np.zeros(len(mid))
    ci = cell[inside]
    cd[inside] = index.grid_dist_m[ci[:, 0], ci[:, 1], ci[:, 2]]
    maybe = cd <= reach + 0.5 * np.sqrt(3.0) * index.grid_cell_m + 1e-6
    pre = np.flatnonzero(maybe)
    if pre.size == 0:
        return out
    a, b, mid, reach, rows = a[pre], b[pre], mid[pre], reach[pre], rows[pre]
    d1, _ = index.tree.query(mid, k=1, distance_upper_bound=float(reach.max()) * (1 + 1e-12))
    cand = np.flatnonzero(d1 <= reach)
    if cand.size == 0:
        return out
    a, b, mid, reach, rows = a[cand], b[cand], mid[cand], reach[cand], rows[cand]
    n_pts = len(index.points_m)
    k = min(_K, n_pts)
    dk, ik = index.tree.query(mid, k=k, distance_upper_bound=float(reach.max()) * (1 + 1e-12))
    dk, ik = dk.reshape(len(mid), k), ik.reshape(len(mid), k)
    valid = dk <= reach[:, None]
    safe = np.where(valid, ik, 0)
    pts = index.points_m[safe]
    acc, d2 = _accept(a[:, None, :], b[:, None, :], pts, r, criterion)
    best = _pick(valid & acc, pts[..., 2], d2, ik, n_pts)
    # rows whose k-th neighbour is still inside the ball may hold more candidates: ball query
    for j in np.flatnonzero(valid[:, -1]).tolist() if k < n_pts else []:
        idx = np.asarray(index.tree.query_ball_point(mid[j], reach[j]), dtype=np.int64)
        p = index.points_m[idx][None]
        acc, d2 = _accept(a[j][None, None, :], b[j][None, None, :], p, r, criterion)
        best[j] = _pick(acc, p[..., 2], d2, idx[None], n_pts)[0]
    out[rows] = best
    return out
