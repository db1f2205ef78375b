"""Deposition metrics (Zhou et al. 2021, Eq 20-22) and deposit maps.

Eq 20, deposition rate: ``xi = sum L_ij m_ij / sum m_ij`` over all spray steps j and droplets i,
``L = 1`` for a droplet on the plant, 0 otherwise (ground, at rest, drifted away).

Eq 21-22, coefficient of variation: ``c_v = sigma / chi`` of the deposit ``w_j`` over a series of
target areas; area j is a block of ``n_cv`` consecutive points of the plant cloud and
``w_j = sum_{i in area j} m_i``, ``m_i`` the mass deposited on cloud point i. ``sigma`` is the
sample standard deviation (ddof = 1; the paper does not say which). Eq 22's index range
``(j-1) n_cv .. j n_cv`` counts the boundary point twice; here the blocks partition the cloud
(np.array_split into ``round(N / n_cv)`` blocks of nearly equal size). Blocks are meaningful
areas only if consecutive points are neighbours: ``canopy.prepare_cloud`` orders clouds so.
"""

from __future__ import annotations

import numpy as np

from ..errors import FieldevalError

#: Points per target area (n_cv) used by default: about 45 areas on the 4.5 k-point cabbage,
#: each a ~2 cm patch, the size of a water-sensitive-paper sample.
DEFAULT_POINTS_PER_AREA = 100


def deposition_rate(mass_kg: np.ndarray, on_plant: np.ndarray) -> float:
    """Eq 20. NaN when no mass was sprayed."""
    m = np.asarray(mass_kg, dtype=float)
    total = m.sum()
    if total <= 0:
        return float("nan")
    return float(m[np.asarray(on_plant, dtype=bool)].sum() / total)


def point_deposit_kg(point_index: np.ndarray, mass_kg: np.ndarray, n_points: int) -> np.ndarray:
    """Mass deposited on each cloud point (n_points,), from droplets' hit point (-1 = not on plant)."""
    idx = np.asarray(point_index)
    m = np.asarray(mass_kg, dtype=float)
    on = idx >= 0
    if np.any(idx[on] >= n_points):
        raise FieldevalError(f"hit point index beyond the cloud's {n_points} points")
    return np.bincount(idx[on], weights=m[on], minlength=n_points).astype(float)


def area_labels(n_points: int, points_per_area: int = DEFAULT_POINTS_PER_AREA) -> np.ndarray:
    """Target area of each cloud point: consecutive blocks of about ``points_per_area`` (Eq 22)."""
    if points_per_area < 1:
        raise FieldevalError(f"points per target area (n_cv) must be >= 1, got {points_per_area}")
    n_areas = max(1, int(round(n_points / points_per_area)))
    return (np.arange(n_points) * n_areas) // max(n_points, 1)


def area_deposit_kg(point_deposit: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """w_j of Eq 22: deposit summed over each target area."""
    labels = np.asarray(labels)
    return np.bincount(
        labels, weights=np.asarray(point_deposit, dtype=float), minlength=int(labels.max(initial=-1)) + 1
    )


def coefficient_of_variation(w: np.ndarray) -> float:
    """Eq 21: c_v = sigma / chi (sample std). NaN with fewer than two areas or no deposit."""
    w = np.asarray(w, dtype=float)
    if w.size < 2 or w.mean() <= 0:
        return float("nan")
    return float(w.std(ddof=1) / w.mean())


def deposition_cv(
    point_index: np.ndarray,
    mass_kg: np.ndarray,
    n_points: int,
    points_per_area: int = DEFAULT_POINTS_PER_AREA,
) -> float:
    """Eq 21-22 in one call: c_v of the deposit over the cloud's target areas."""
    dep = point_deposit_kg(point_index, mass_kg, n_points)
    return coefficient_of_variation(area_deposit_kg(dep, area_labels(n_points, points_per_area)))


def deposit_map_kg(
    xy_m: np.ndarray, mass_kg: np.ndarray, x_edges_m: np.ndarray, y_edges_m: np.ndarray
) -> np.ndarray:
    """Top-view deposit map: mass per cell, shape (len(y_edges) - 1, len(x_edges) - 1) (rows = y)."""
    xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
    h, _, _ = np.histogram2d(
        xy[:, 1], xy[:, 0], bins=(y_edges_m, x_edges_m), weights=np.asarray(mass_kg, dtype=float)
    )
    return h
