"""Top-down drawings of crops and weeds for the field mosaic.

Each crop is drawn on its own patch, returning colours and its canopy mask; the mosaic
copies the masked pixels, so a plant's ground-truth extent is exactly its drawn canopy.
Leaves are polygons (perturbed, egg-shaped ellipses radiating from the centre) with a darker
rim, a lighter midrib and side veins; no anti-aliasing, so the mask is what is drawn.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .textures import value_noise


def _leaf_polygon(rng: np.random.Generator, centre: tuple[float, float], length: float, width: float,
                  angle: float, taper: float = 0.25, wobble: float = 0.05, n: int = 40) -> np.ndarray:
    """Egg-shaped leaf along direction ``angle`` (rad) from its base near ``centre`` (patch px).

    ``taper`` > 0 makes it widest towards the base; ``wobble`` ruffles the margin."""
    s = np.linspace(-1.0, 1.0, n)
    half_w = 0.5 * width * np.sqrt(np.clip(1.0 - s * s, 0.0, 1.0)) * (1.0 - taper * s)
    k = rng.integers(3, 7)
    ruffle = 1.0 + wobble * np.sin(k * math.pi * s + rng.uniform(0, 2 * math.pi))
    u = np.concatenate([s, s[::-1]]) * 0.5 * length + 0.5 * length
    v = np.concatenate([half_w * ruffle, -(half_w * ruffle)[::-1]])
    c, si = math.cos(angle), math.sin(angle)
    x = centre[0] + u * c - v * si
    y = centre[1] + u * si + v * c
    return np.round(np.stack([x, y], axis=1)).astype(np.int32)


def _jitter_colour(rng: np.random.Generator, bgr: tuple[int, int, int], amount: float) -> tuple[int, ...]:
    f = 1.0 + rng.uniform(-amount, amount)
    shift = rng.uniform(-amount, amount, 3) * 40.0
    return tuple(int(np.clip(c * f + d, 0, 255)) for c, d in zip(bgr, shift))


def _scaled(bgr: tuple[int, ...], f: float) -> tuple[int, ...]:
    return tuple(int(np.clip(c * f, 0, 255)) for c in bgr)


def _draw_leaf(img: np.ndarray, mask: np.ndarray, rng: np.random.Generator, base: tuple[float, float],
               length: float, width: float, angle: float, colour: tuple[int, ...], vein: tuple[int, ...],
               rim_px: int, taper: float, wobble: float, n_side_veins: int) -> None:
    poly = _leaf_polygon(rng, base, length, width, angle, taper, wobble)
    cv2.fillPoly(img, [poly], _scaled(colour, 0.62), lineType=cv2.LINE_8)
    cv2.fillPoly(mask, [poly], 255, lineType=cv2.LINE_8)
    inner = _leaf_polygon(rng, (base[0] + rim_px * math.cos(angle), base[1] + rim_px * math.sin(angle)),
                          max(length - 2 * rim_px, 1), max(width - 2 * rim_px, 1), angle, taper, wobble * 0.5)
    cv2.fillPoly(img, [inner], colour, lineType=cv2.LINE_8)
    c, s = math.cos(angle), math.sin(angle)
    tip = (base[0] + 0.92 * length * c, base[1] + 0.92 * length * s)
    thick = max(int(round(width / 22)), 1)
    cv2.line(img, (int(base[0]), int(base[1])), (int(tip[0]), int(tip[1])), vein, thick, cv2.LINE_8)
    for j in range(n_side_veins):
        f = (j + 1) / (n_side_veins + 1)
        px, py = base[0] + f * 0.85 * length * c, base[1] + f * 0.85 * length * s
        for side in (-1, 1):
            a = angle + side * rng.uniform(0.7, 1.0)
            ln = 0.45 * width * (1.0 - 0.5 * f)
            cv2.line(img, (int(px), int(py)), (int(px + ln * math.cos(a)), int(py + ln * math.sin(a))),
                     _scaled(vein, 0.93), 1, cv2.LINE_8)


def _finish(rng: np.random.Generator, img: np.ndarray, mask: np.ndarray, cell_px: float, amount: float) -> np.ndarray:
    """Shade the canopy: fine texture and light from one side."""
    h, w = mask.shape
    shade = 1.0 + amount * value_noise(rng, (h, w), cell_px)
    a = rng.uniform(0, 2 * math.pi)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    shade += 0.10 * (((xx - w / 2) * math.cos(a) + (yy - h / 2) * math.sin(a)) / max(w, h))
    out = np.clip(img.astype(np.float32) * shade[..., None], 0, 255).astype(np.uint8)
    out[mask == 0] = 0
    return out


def cabbage(rng: np.random.Generator, diameter_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Young Chinese cabbage: 6-8 broad round outer leaves, a paler heart of 3-5 small ones."""
    r = diameter_px / 2.0
    size = int(math.ceil(diameter_px * 1.1)) + 4
    img = np.zeros((size, size, 3), np.uint8)
    mask = np.zeros((size, size), np.uint8)
    c = (size / 2.0, size / 2.0)
    rim = max(int(round(r / 30)), 1)
    n = int(rng.integers(6, 9))
    a0 = rng.uniform(0, 2 * math.pi)
    for k in range(n):
        ang = a0 + 2 * math.pi * k / n + rng.normal(0, 0.12)
        ln = r * rng.uniform(0.85, 1.0)
        wd = ln * rng.uniform(0.75, 0.95)
        col = _jitter_colour(rng, (62, 150, 78), 0.12)
        _draw_leaf(img, mask, rng, c, ln, wd, ang, col, (150, 215, 175), rim, -0.15, 0.06, 3)
    for _ in range(int(rng.integers(3, 6))):
        ang = rng.uniform(0, 2 * math.pi)
        ln = r * rng.uniform(0.35, 0.55)
        col = _jitter_colour(rng, (95, 200, 160), 0.08)
        _draw_leaf(img, mask, rng, c, ln, ln * 0.8, ang, col, (165, 225, 200), rim, -0.1, 0.04, 2)
    return _finish(rng, img, mask, max(r / 8, 2), 0.07), mask


def tobacco(rng: np.random.Generator, diameter_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Tobacco seedling: 4-6 broad ovate leaves, light green with a pale midrib, a small bud."""
    r = diameter_px / 2.0
    size = int(math.ceil(diameter_px * 1.1)) + 4
    img = np.zeros((size, size, 3), np.uint8)
    mask = np.zeros((size, size), np.uint8)
    c = (size / 2.0, size / 2.0)
    rim = max(int(round(r / 25)), 1)
    n = int(rng.integers(4, 7))
    a0 = rng.uniform(0, 2 * math.pi)
    for k in range(n):
        ang = a0 + 2 * math.pi * k / n + rng.normal(0, 0.25)
        ln = r * rng.uniform(0.75, 1.0)
        wd = ln * rng.uniform(0.5, 0.68)
        col = _jitter_colour(rng, (78, 182, 118), 0.10)
        _draw_leaf(img, mask, rng, c, ln, wd, ang, col, (160, 222, 195), rim, 0.3, 0.03, 4)
    bud = max(int(round(r * 0.12)), 1)
    cv2.circle(img, (int(c[0]), int(c[1])), bud, (110, 205, 170), -1, cv2.LINE_8)
    cv2.circle(mask, (int(c[0]), int(c[1])), bud, 255, -1, cv2.LINE_8)
    return _finish(rng, img, mask, max(r / 6, 2), 0.06), mask


def plastic_plant(rng: np.random.Generator, diameter_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Zhou's plastic plant "with a rectangle shape": parallel strap leaves forming a slightly
    rotated rectangle of glossy, uniform green, darker seams and a specular streak."""
    a = diameter_px * rng.uniform(0.85, 1.0)      # along the leaves
    b = diameter_px * rng.uniform(0.75, 0.95)     # across
    size = int(math.ceil(diameter_px * 1.25)) + 4
    img = np.zeros((size, size, 3), np.uint8)
    mask = np.zeros((size, size), np.uint8)
    rot = rng.uniform(-0.12, 0.12) + (math.pi / 2 if rng.uniform() < 0.5 else 0.0)
    n = int(rng.integers(3, 6))
    base = _jitter_colour(rng, (45, 165, 55), 0.06)
    cx, cy = size / 2.0, size / 2.0
    c, s = math.cos(rot), math.sin(rot)
    for k in range(n):
        off = (k + 0.5) / n * b - b / 2
        la = a * rng.uniform(0.9, 1.0) / 2
        wb = b / n * 0.62 + 1
        pts = np.array([[-la, off - wb], [la, off - wb], [la, off + wb], [-la, off + wb]])
        poly = np.round(np.stack([cx + pts[:, 0] * c - pts[:, 1] * s, cy + pts[:, 0] * s + pts[:, 1] * c], 1)).astype(np.int32)
        col = _jitter_colour(rng, base, 0.04)
        cv2.fillPoly(img, [poly], _scaled(col, 0.6), lineType=cv2.LINE_8)
        cv2.fillPoly(mask, [poly], 255, lineType=cv2.LINE_8)
        inner = pts * np.array([0.96, 1.0]) + np.array([[0, 1.2], [0, 1.2], [0, -1.2], [0, -1.2]])  # inside the seam
        ipoly = np.round(np.stack([cx + inner[:, 0] * c - inner[:, 1] * s, cy + inner[:, 0] * s + inner[:, 1] * c], 1))
        ipoly = ipoly.astype(np.int32)
        cv2.fillPoly(img, [ipoly], col, lineType=cv2.LINE_8)
        hl = np.array([[-la * 0.8, off - wb * 0.2], [la * 0.8, off - wb * 0.2]])
        hp = np.round(np.stack([cx + hl[:, 0] * c - hl[:, 1] * s, cy + hl[:, 0] * s + hl[:, 1] * c], 1)).astype(int)
        cv2.line(img, tuple(hp[0]), tuple(hp[1]), _scaled(col, 1.35), max(int(wb / 4), 1), cv2.LINE_8)
    return _finish(rng, img, mask, max(diameter_px / 5, 2), 0.03), mask


CROPS = {"cabbage": cabbage, "tobacco": tobacco, "plastic": plastic_plant}


def draw_grass_cluster(img: np.ndarray, rng: np.random.Generator, x_px: float, y_px: float, res_m: float) -> None:
    """A tuft of thin grass blades (weeds): thin curved green strokes that ExG picks up."""
    n = int(rng.integers(4, 11))
    thick = max(int(round(0.006 / res_m)), 1)
    for _ in range(n):
        ang = rng.uniform(0, 2 * math.pi)
        ln = rng.uniform(0.03, 0.12) / res_m
        bend = rng.normal(0, 0.35)
        col = _jitter_colour(rng, (70, 160, 95), 0.15)
        pts = []
        for k in range(5):
            f = k / 4
            a = ang + bend * f
            pts.append((x_px + f * ln * math.cos(a), y_px + f * ln * math.sin(a)))
        pts = np.round(np.array(pts)).astype(np.int32)
        cv2.polylines(img, [pts], False, col, thick, cv2.LINE_AA)
