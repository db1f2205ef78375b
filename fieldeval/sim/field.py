"""The field: plant layout and the top-down ground mosaic it is rendered into.

Mosaic pixel (col, row) has its centre at field ``x = x0 + col * res``, ``y = y0 - row * res``
(row 0 is the far, forward end, like the top of a camera image). A pixel covers +-res/2
around its centre, so a plant's ground-truth extent is the union of its canopy pixels'
squares: exactly what the renderer draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .plants import CROPS, draw_grass_cluster
from .rig import Rig
from .scenarios import FieldSpec
from .textures import GROUNDS


@dataclass(frozen=True)
class Mosaic:
    image: np.ndarray   # BGR uint8, row 0 = largest y
    x0_m: float         # field x of column 0's centre
    y0_m: float         # field y of row 0's centre
    res_m: float        # metres per pixel

    def pixel_to_ground(self) -> np.ndarray:
        """3x3 affine A with [x, y, 1] = A [col, row, 1]."""
        return np.array([[self.res_m, 0.0, self.x0_m], [0.0, -self.res_m, self.y0_m], [0.0, 0.0, 1.0]])

    def row_of(self, y_m: float) -> float:
        return (self.y0_m - y_m) / self.res_m

    def col_of(self, x_m: float) -> float:
        return (x_m - self.x0_m) / self.res_m


@dataclass(frozen=True)
class Plant:
    id: int
    row: int
    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float
    outline_m: np.ndarray   # (k, 2) convex hull of the canopy on the ground, field x, y

    def as_json(self) -> dict:
        return {"id": self.id, "row": self.row, "x_min_m": round(self.x_min_m, 6), "x_max_m": round(self.x_max_m, 6),
                "y_min_m": round(self.y_min_m, 6), "y_max_m": round(self.y_max_m, 6)}


@dataclass(frozen=True)
class PlantSeed:
    row: int
    x_m: float
    y_m: float
    diameter_m: float


def layout(spec: FieldSpec, rig: Rig, y_first_m: float, rng: np.random.Generator,
           length_factor: float = 1.0) -> list[PlantSeed]:
    """Rows under the nozzles; ``plants_per_row * length_factor`` plants per row at the given
    spacing with jitter; odd rows shifted by ``row_stagger_m``."""
    n = max(int(round(spec.plants_per_row * length_factor)), 1)
    out = []
    for r, x_noz in enumerate(rig.nozzle_x_m):
        for k in range(n):
            d = rng.uniform(*spec.plant_size_m)
            y = (y_first_m + d / 2 + k * spec.spacing_m + (r % 2) * spec.row_stagger_m
                 + rng.uniform(-spec.spacing_jitter_m, spec.spacing_jitter_m))
            x = x_noz + float(np.clip(rng.normal(0, spec.lateral_jitter_m), -2 * spec.lateral_jitter_m,
                                      2 * spec.lateral_jitter_m))
            out.append(PlantSeed(row=r, x_m=x, y_m=y, diameter_m=d))
    return out


def nearest_nozzle(rig: Rig, x_m: float) -> int:
    return int(np.argmin(np.abs(np.asarray(rig.nozzle_x_m) - x_m)))


def _canopy_outline_px(mask: np.ndarray) -> np.ndarray:
    """Convex hull of the canopy pixels' squares, in patch pixel coordinates (centres at integers)."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = np.concatenate([c.reshape(-1, 2) for c in contours]).astype(np.float32)
    corners = (pts[:, None, :] + np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]], np.float32)).reshape(-1, 2)
    return cv2.convexHull(corners).reshape(-1, 2).astype(float)


def build_field(spec: FieldSpec, rig: Rig, seeds: list[PlantSeed], x_range_m: tuple[float, float],
                y_range_m: tuple[float, float], rng: np.random.Generator) -> tuple[Mosaic, list[Plant], int]:
    """Render ground, weeds and crops into one mosaic covering the given field rectangle.

    Returns the mosaic, the crops (ids in order of increasing y_min, then row) and the number
    of weed tufts drawn."""
    res = spec.mosaic_res_m
    x0, y0 = x_range_m[0], y_range_m[1]
    w = int(math.ceil((x_range_m[1] - x_range_m[0]) / res)) + 1
    h = int(math.ceil((y_range_m[1] - y_range_m[0]) / res)) + 1
    img = GROUNDS[spec.ground](rng, (h, w), res)
    mosaic = Mosaic(image=img, x0_m=x0, y0_m=y0, res_m=res)

    n_weeds = int(round(spec.weed_clusters_per_m2 * (w * res) * (h * res)))
    wx, wy = rng.uniform(0, w, n_weeds), rng.uniform(0, h, n_weeds)
    for x, y in zip(wx, wy):
        draw_grass_cluster(img, rng, float(x), float(y), res)

    draw = CROPS[spec.plant_kind]
    raw = []
    for s in seeds:
        patch, mask = draw(rng, s.diameter_m / res)
        ph, pw = mask.shape
        c0 = int(round(mosaic.col_of(s.x_m))) - pw // 2
        r0 = int(round(mosaic.row_of(s.y_m))) - ph // 2
        if c0 < 0 or r0 < 0 or c0 + pw > w or r0 + ph > h:
            raise ValueError(f"plant at x={s.x_m:.3f} y={s.y_m:.3f} m falls outside the mosaic")
        _contact_shadow(img, mask, c0, r0)
        region = img[r0:r0 + ph, c0:c0 + pw]
        sel = mask > 0
        region[sel] = patch[sel]
        rows, cols = np.nonzero(sel)
        hull = _canopy_outline_px(mask) + np.array([c0, r0])
        outline = np.stack([x0 + hull[:, 0] * res, y0 - hull[:, 1] * res], axis=1)
        raw.append(dict(
            x_min_m=x0 + (c0 + cols.min() - 0.5) * res, x_max_m=x0 + (c0 + cols.max() + 0.5) * res,
            y_min_m=y0 - (r0 + rows.max() + 0.5) * res, y_max_m=y0 - (r0 + rows.min() - 0.5) * res,
            outline_m=outline))
    raw.sort(key=lambda p: (round(p["y_min_m"], 9), round(p["x_min_m"], 9)))
    plants = [Plant(id=i, row=nearest_nozzle(rig, 0.5 * (p["x_min_m"] + p["x_max_m"])), **p) for i, p in enumerate(raw)]
    return mosaic, plants, n_weeds


def _contact_shadow(img: np.ndarray, mask: np.ndarray, c0: int, r0: int) -> None:
    """Darken the ground just around a canopy (soft shadow, outside the mask only)."""
    pad = max(mask.shape[0] // 8, 3)
    h, w = img.shape[:2]
    a0, b0 = max(r0 - pad, 0), max(c0 - pad, 0)
    a1, b1 = min(r0 + mask.shape[0] + pad, h), min(c0 + mask.shape[1] + pad, w)
    big = np.zeros((a1 - a0, b1 - b0), np.float32)
    big[r0 - a0:r0 - a0 + mask.shape[0], c0 - b0:c0 - b0 + mask.shape[1]] = mask > 0
    k = 2 * (pad // 2) + 1
    soft = cv2.GaussianBlur(big, (k, k), pad / 2.5)
    dark = (1.0 - 0.35 * soft)[..., None]
    region = img[a0:a1, b0:b1]
    region[:] = np.clip(region.astype(np.float32) * dark, 0, 255).astype(np.uint8)
