"""Training augmentations for field images: mosaic, scale/translate, flips, 90-degree
turns, HSV jitter (YOLOv5's gains), cast shadows, and for new fields (off by default)
white-balance gains, blur and a perspective tilt. Every draw comes from the
``numpy.random.Generator`` passed in, so a seed fixes the whole stream; an augmentation
that is off draws nothing (streams of older settings are unchanged).

Images of a downward camera have no "up": horizontal and vertical flips and quarter turns
are all views the camera could take. Boxes are pixel-edge ``x_min, y_min, x_max, y_max``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .boxes import PAD_VALUE


@dataclass(frozen=True)
class AugmentConfig:
    mosaic: float = 0.5            # probability of a 4-image mosaic
    scale: tuple[float, float] = (0.5, 1.8)   # relative to the letterbox fit
    translate: float = 0.15        # fraction of the input size
    flip_lr: float = 0.5
    flip_ud: float = 0.5
    rot90: float = 0.5             # probability of a random quarter turn
    hsv_h: float = 0.04             # YOLOv5 uses 0.015; tobacco runs from yellow- to blue-green
    hsv_s: float = 0.6
    hsv_v: float = 0.4
    shadow: float = 0.3            # probability of a cast shadow (a darkened half-plane)
    shadow_gain: tuple[float, float] = (0.35, 0.75)
    min_visible: float = 0.15      # a clipped box is kept if this much of its area is still in view
    min_side_px: float = 3.0
    white_balance: float = 0.0     # per-channel gains in [1 - wb, 1 + wb]: another camera, another sky
    blur: float = 0.0              # probability of a Gaussian blur, sigma in blur_sigma_px (motion, focus)
    blur_sigma_px: tuple[float, float] = (0.5, 1.5)
    perspective: float = 0.0       # corner shift of a random homography, fraction of the input size (camera tilt)


def _keep(boxes: np.ndarray, clipped: np.ndarray, cfg: AugmentConfig) -> np.ndarray:
    a0 = np.prod(boxes[:, 2:] - boxes[:, :2], axis=1)
    wh = clipped[:, 2:] - clipped[:, :2]
    a1 = np.prod(np.clip(wh, 0, None), axis=1)
    return (wh.min(axis=1) >= cfg.min_side_px) & (a1 >= cfg.min_visible * np.maximum(a0, 1e-9))


def _affine_into(image: np.ndarray, boxes: np.ndarray, scale: float, ox: float, oy: float,
                 out_w: int, out_h: int) -> tuple[np.ndarray, np.ndarray]:
    """``out = image * scale + (ox, oy)`` on an ``out_w x out_h`` grey canvas; boxes mapped, unclipped."""
    m = np.float32([[scale, 0, ox], [0, scale, oy]])
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    out = cv2.warpAffine(image, m, (out_w, out_h), flags=interp, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=(PAD_VALUE,) * 3)
    return out, boxes * scale + np.array([ox, oy, ox, oy])


def _place(image, boxes, size, rng, cfg, region_w, region_h, centred: bool):
    h, w = image.shape[:2]
    s = min(region_w / w, region_h / h) if centred else max(region_w / w, region_h / h)
    s *= rng.uniform(*cfg.scale)
    sw, sh = w * s, h * s
    # a random window of the scaled image (or the scaled image at a random place in the region)
    ox = (region_w - sw) / 2 + rng.uniform(-1, 1) * (cfg.translate * size + abs(region_w - sw) / 2 * (not centred))
    oy = (region_h - sh) / 2 + rng.uniform(-1, 1) * (cfg.translate * size + abs(region_h - sh) / 2 * (not centred))
    return _affine_into(image, boxes, s, ox, oy, region_w, region_h)


def _geometry(img: np.ndarray, boxes: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig):
    h, w = img.shape[:2]
    b = boxes.copy()
    if rng.random() < cfg.flip_lr:
        img = img[:, ::-1]
        b[:, [0, 2]] = w - b[:, [2, 0]]
    if rng.random() < cfg.flip_ud:
        img = img[::-1]
        b[:, [1, 3]] = h - b[:, [3, 1]]
    if rng.random() < cfg.rot90:
        img = np.rot90(img)            # counter-clockwise: (x, y) -> (y, w - x)
        b = np.column_stack([b[:, 1], w - b[:, 2], b[:, 3], w - b[:, 0]])
    return np.ascontiguousarray(img), b


def hsv_jitter(img: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """YOLOv5's HSV gains through lookup tables (hue wraps at 180 in OpenCV)."""
    gains = rng.uniform(-1, 1, 3) * [cfg.hsv_h, cfg.hsv_s, cfg.hsv_v] + 1
    hue, sat, val = cv2.split(cv2.cvtColor(img, cv2.COLOR_BGR2HSV))
    x = np.arange(256, dtype=np.float64)
    lut_h = ((x * gains[0]) % 180).astype(np.uint8)
    lut_s = np.clip(x * gains[1], 0, 255).astype(np.uint8)
    lut_v = np.clip(x * gains[2], 0, 255).astype(np.uint8)
    hsv = cv2.merge((cv2.LUT(hue, lut_h), cv2.LUT(sat, lut_s), cv2.LUT(val, lut_v)))
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)


def cast_shadow(img: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Darken one side of a random line through the image, as the shadow of the machine or
    of a neighbouring row falls across a field photo (a soft edge of a few pixels)."""
    h, w = img.shape[:2]
    a = rng.uniform(0, 2 * np.pi)
    cx, cy = rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    d = (xx - cx) * np.cos(a) + (yy - cy) * np.sin(a)
    soft = np.clip(d / max(2.0, 0.02 * w) + 0.5, 0.0, 1.0)
    gain = 1.0 - (1.0 - rng.uniform(*cfg.shadow_gain)) * soft
    return np.clip(img.astype(np.float32) * gain[..., None], 0, 255).astype(np.uint8)


def white_balance(img: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Scale B, G, R by independent gains in ``[1 - wb, 1 + wb]`` (lookup tables)."""
    x = np.arange(256, dtype=np.float64)
    gains = rng.uniform(1 - cfg.white_balance, 1 + cfg.white_balance, 3)
    return cv2.merge([cv2.LUT(c, np.clip(x * g, 0, 255).astype(np.uint8)) for c, g in zip(cv2.split(img), gains)])


def tilt(img: np.ndarray, boxes: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig
         ) -> tuple[np.ndarray, np.ndarray]:
    """A random homography (each corner moved by up to ``perspective`` x size): the view of
    a tilted camera. Boxes become the bounding boxes of their warped corners (unclipped)."""
    h, w = img.shape[:2]
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    dst = (src + rng.uniform(-1, 1, (4, 2)) * cfg.perspective * np.float32([w, h])).astype(np.float32)
    m = cv2.getPerspectiveTransform(src, dst)
    out = cv2.warpPerspective(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=(PAD_VALUE,) * 3)
    if len(boxes) == 0:
        return out, boxes
    corners = boxes[:, [0, 1, 2, 1, 2, 3, 0, 3]].reshape(-1, 4, 2).astype(np.float32)
    warped = cv2.perspectiveTransform(corners.reshape(-1, 1, 2), m).reshape(-1, 4, 2)
    return out, np.column_stack([warped.min(1), warped.max(1)]).astype(np.float64)


def augment(pool: list, index: int, size: int, rng: np.random.Generator,
            cfg: AugmentConfig = AugmentConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One training image ``(size x size BGR, boxes (n, 4), classes (n,))`` from sample
    ``pool[index]`` (and, for a mosaic, three more drawn from the pool)."""
    if rng.random() < cfg.mosaic and len(pool) >= 4:
        picks = [index, *rng.integers(0, len(pool), 3)]
        xc = int(rng.uniform(0.3, 0.7) * size)
        yc = int(rng.uniform(0.3, 0.7) * size)
        canvas = np.full((size, size, 3), PAD_VALUE, np.uint8)
        all_b, all_c = [], []
        regions = [(0, 0, xc, yc), (xc, 0, size, yc), (0, yc, xc, size), (xc, yc, size, size)]
        for k, (x0, y0, x1, y1) in zip(picks, regions):
            s = pool[int(k)]
            img, b = _geometry(s.image_bgr, s.boxes_px, rng, cfg)
            part, pb = _place(img, b, size, rng, cfg, x1 - x0, y1 - y0, centred=False)
            canvas[y0:y1, x0:x1] = part
            pb = pb + np.array([x0, y0, x0, y0])
            clipped = np.column_stack([np.clip(pb[:, 0], x0, x1), np.clip(pb[:, 1], y0, y1),
                                       np.clip(pb[:, 2], x0, x1), np.clip(pb[:, 3], y0, y1)])
            keep = _keep(pb, clipped, cfg)
            all_b.append(clipped[keep])
            all_c.append(s.classes[keep])
        out, boxes, classes = canvas, np.concatenate(all_b), np.concatenate(all_c)
    else:
        s = pool[index]
        img, b = _geometry(s.image_bgr, s.boxes_px, rng, cfg)
        out, pb = _place(img, b, size, rng, cfg, size, size, centred=True)
        clipped = np.clip(pb, 0, size)
        keep = _keep(pb, clipped, cfg)
        boxes, classes = clipped[keep], s.classes[keep]
    if cfg.perspective > 0:
        out, warped = tilt(out, boxes.reshape(-1, 4), rng, cfg)
        clipped = np.clip(warped, 0, size)
        keep = _keep(warped, clipped, cfg)
        boxes, classes = clipped[keep], classes[keep]
    out = hsv_jitter(out, rng, cfg)
    if cfg.white_balance > 0:
        out = white_balance(out, rng, cfg)
    if rng.random() < cfg.shadow:
        out = cast_shadow(out, rng, cfg)
    if cfg.blur > 0 and rng.random() < cfg.blur:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(*cfg.blur_sigma_px))
    return out, boxes.reshape(-1, 4), classes.astype(np.int64)
