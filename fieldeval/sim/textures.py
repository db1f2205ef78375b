"""Ground textures for the top-down field mosaic: tilled soil, cracked dry soil, a flat
outdoor yard and a rubber conveyor belt. All are BGR uint8 images at ``res_m`` metres per
pixel, built from seeded multi-scale value noise and a few drawn features."""

from __future__ import annotations

import math

import cv2
import numpy as np


def value_noise(rng: np.random.Generator, shape: tuple[int, int], cell_px: tuple[float, float] | float) -> np.ndarray:
    """Smooth noise of roughly unit variance with features ``cell_px`` (rows, cols) wide."""
    h, w = shape
    cy, cx = (cell_px, cell_px) if np.isscalar(cell_px) else cell_px
    cy, cx = max(float(cy), 1.0), max(float(cx), 1.0)
    gh, gw = int(math.ceil(h / cy)) + 3, int(math.ceil(w / cx)) + 3
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    big = cv2.resize(grid, (int(round(gw * cx)), int(round(gh * cy))), interpolation=cv2.INTER_CUBIC)
    oy, ox = int(round(cy)), int(round(cx))
    out = big[oy:oy + h, ox:ox + w]
    if out.shape != (h, w):  # tiny shapes: pad by edge replication
        out = np.pad(out, ((0, h - out.shape[0]), (0, w - out.shape[1])), mode="edge")
    return np.ascontiguousarray(out)


def fractal(rng: np.random.Generator, shape: tuple[int, int], cells_px: list[float], weights: list[float]) -> np.ndarray:
    out = np.zeros(shape, np.float32)
    for c, wgt in zip(cells_px, weights):
        out += np.float32(wgt) * value_noise(rng, shape, c)
    return out


def _colourize(lum: np.ndarray, base_bgr: tuple[float, float, float], tint: np.ndarray | None = None,
               tint_bgr: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    out = np.empty(lum.shape + (3,), np.uint8)
    for ch in range(3):
        v = lum * np.float32(base_bgr[ch])
        if tint is not None:
            v += tint * np.float32(tint_bgr[ch])
        out[..., ch] = np.clip(v, 0, 255).astype(np.uint8)
    return out


def _blobs(img: np.ndarray, rng: np.random.Generator, n: int, r_px: tuple[float, float],
           factor: tuple[float, float], highlight: float = 0.0) -> None:
    """Clods, stones or stains: filled ellipses scaling the local colour by ``factor``."""
    h, w = img.shape[:2]
    xs, ys = rng.uniform(0, w, n), rng.uniform(0, h, n)
    ra, rb = rng.uniform(*r_px, n), rng.uniform(*r_px, n)
    ang = rng.uniform(0, 180, n)
    fac = rng.uniform(*factor, n)
    for x, y, a, b, t, f in zip(xs, ys, ra, rb, ang, fac):
        x0, x1 = int(max(x - max(a, b) - 2, 0)), int(min(x + max(a, b) + 3, w))
        y0, y1 = int(max(y - max(a, b) - 2, 0)), int(min(y + max(a, b) + 3, h))
        if x1 <= x0 or y1 <= y0:
            continue
        roi = img[y0:y1, x0:x1]
        m = np.zeros(roi.shape[:2], np.uint8)
        cv2.ellipse(m, (int(x - x0), int(y - y0)), (max(int(a), 1), max(int(b), 1)), float(t), 0, 360, 255, -1)
        sel = m > 0
        roi[sel] = np.clip(roi[sel].astype(np.float32) * f, 0, 255).astype(np.uint8)
        if highlight > 0 and a > 2:  # lit top-left rim of a clod
            hm = np.zeros_like(m)
            cv2.ellipse(hm, (int(x - x0 - a * 0.25), int(y - y0 - b * 0.25)), (max(int(a * 0.5), 1), max(int(b * 0.5), 1)),
                        float(t), 0, 360, 255, -1)
            hs = (hm > 0) & sel
            roi[hs] = np.clip(roi[hs].astype(np.float32) * (1.0 + highlight), 0, 255).astype(np.uint8)


def tilled_soil(rng: np.random.Generator, shape: tuple[int, int], res_m: float) -> np.ndarray:
    """Moist brown field soil with clods, small stones and darker wet patches."""
    px = lambda m: m / res_m  # noqa: E731
    lum = 1.0 + fractal(rng, shape, [px(0.5), px(0.12), px(0.03), px(0.008)], [0.10, 0.08, 0.07, 0.05])
    tint = value_noise(rng, shape, px(0.3))
    img = _colourize(lum, (62, 83, 104), tint, (-4.0, 2.0, 8.0))
    area = shape[0] * shape[1] * res_m * res_m
    _blobs(img, rng, int(300 * area), (px(0.004), px(0.018)), (0.65, 0.9), highlight=0.25)
    _blobs(img, rng, int(60 * area), (px(0.002), px(0.008)), (1.25, 1.6))
    return img


def cracked_soil(rng: np.random.Generator, shape: tuple[int, int], res_m: float) -> np.ndarray:
    """Pale dry soil broken into plates by a network of dark cracks (as in the ARAL photos)."""
    px = lambda m: m / res_m  # noqa: E731
    h, w = shape
    n_seeds = max(int(h * w * res_m * res_m / (0.13 * 0.13)), 1)
    seeds = np.full(shape, 255, np.uint8)
    seeds[rng.integers(0, h, n_seeds), rng.integers(0, w, n_seeds)] = 0
    _, labels = cv2.distanceTransformWithLabels(seeds, cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_CCOMP)
    # domain warp: irregular crack lines instead of straight Voronoi edges
    wy = value_noise(rng, shape, px(0.06)) * np.float32(px(0.012))
    wx = value_noise(rng, shape, px(0.06)) * np.float32(px(0.012))
    src = labels.astype(np.float32)
    cols = np.arange(w, dtype=np.float32)[None, :]
    for r0 in range(0, h, 1024):  # in blocks: long mosaics stay small in memory
        r1 = min(r0 + 1024, h)
        rows = np.arange(r0, r1, dtype=np.float32)[:, None]
        labels[r0:r1] = cv2.remap(src, cols + wx[r0:r1], rows + wy[r0:r1], cv2.INTER_NEAREST,
                                  borderMode=cv2.BORDER_REFLECT)
    del src, wx, wy
    edge = np.zeros(shape, np.uint8)
    edge[:, 1:] |= (labels[:, 1:] != labels[:, :-1]).astype(np.uint8)
    edge[1:, :] |= (labels[1:, :] != labels[:-1, :]).astype(np.uint8)
    plate = rng.uniform(0.93, 1.07, int(labels.max()) + 2).astype(np.float32)
    lum = plate[labels.astype(np.int32)]
    del labels
    lum += fractal(rng, shape, [px(0.4), px(0.05), px(0.012)], [0.06, 0.05, 0.05])
    wide = value_noise(rng, shape, px(0.2)) > 0.6  # some cracks are wider
    edge = np.maximum(edge, cv2.dilate(edge, np.ones((2, 2), np.uint8)) * wide)
    soft = cv2.GaussianBlur(edge.astype(np.float32), (3, 3), 0.7)
    depth = 0.42 + 0.12 * value_noise(rng, shape, px(0.3))  # some cracks fainter than others
    lum *= 1.0 - depth * np.clip(soft * 1.5, 0, 1)
    img = _colourize(lum, (150, 163, 176), value_noise(rng, shape, px(0.5)), (-5.0, 0.0, 6.0))
    area = h * w * res_m * res_m
    _blobs(img, rng, int(25 * area), (px(0.005), px(0.02)), (0.55, 0.75))   # dry leaf litter, dark spots
    _blobs(img, rng, int(20 * area), (px(0.003), px(0.01)), (1.08, 1.18))   # pebbles
    return img


def flat_ground(rng: np.random.Generator, shape: tuple[int, int], res_m: float) -> np.ndarray:
    """Compacted, fairly even outdoor ground (a yard) with fine grit and faint stains."""
    px = lambda m: m / res_m  # noqa: E731
    lum = 1.0 + fractal(rng, shape, [px(0.8), px(0.15), px(0.01), px(0.004)], [0.05, 0.05, 0.05, 0.06])
    img = _colourize(lum, (108, 120, 132), value_noise(rng, shape, px(0.6)), (2.0, 1.0, -2.0))
    area = shape[0] * shape[1] * res_m * res_m
    _blobs(img, rng, int(8 * area), (px(0.03), px(0.12)), (0.85, 0.95))
    _blobs(img, rng, int(200 * area), (px(0.002), px(0.005)), (0.7, 1.3))
    return img


def conveyor_belt(rng: np.random.Generator, shape: tuple[int, int], res_m: float, joint_every_m: float = 2.0) -> np.ndarray:
    """Dark rubber belt: fine grain, streaks along the running direction, a joint every few m."""
    px = lambda m: m / res_m  # noqa: E731
    h, w = shape
    lum = 1.0 + 0.05 * value_noise(rng, shape, (px(0.6), px(0.004))) + 0.04 * value_noise(rng, shape, px(0.003))
    lum += 0.03 * value_noise(rng, shape, px(0.25))
    img = _colourize(lum, (50, 52, 55))
    step = int(round(px(joint_every_m)))
    off = int(rng.integers(0, max(step, 1)))
    for r in range(off, h, max(step, 1)):
        cv2.line(img, (0, r), (w - 1, r), (70, 72, 76), max(int(round(px(0.004))), 1))
        cv2.line(img, (0, r + max(int(px(0.006)), 2)), (w - 1, r + max(int(px(0.006)), 2)), (38, 39, 41), 1)
    return img


GROUNDS = {"soil": tilled_soil, "cracked": cracked_soil, "flat": flat_ground, "belt": conveyor_belt}
