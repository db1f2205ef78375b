"""Per-frame camera rendering: warp the ground mosaic into the image with the homography
of the true (vibrating) camera pose, then apply the frame-space effects.

The ground -> image homography is Nasir Eq 1-3 on the z = 0 plane
(``geometry.ground_to_image_homography``); composed with the mosaic's pixel -> ground affine
it maps mosaic pixels straight to image pixels (OpenCV's warp convention: pixel centres at
integers, as in geometry.py). Only the part of the mosaic under the camera is handed to
``cv2.warpPerspective`` (its fixed-point maps cannot address more than 32767 rows).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from fieldeval.geometry import ground_to_image_homography, pixel_to_ground

from .field import Mosaic


def image_footprint(K: np.ndarray, R: np.ndarray, C: np.ndarray, width_px: int, height_px: int) -> np.ndarray:
    """Ground points (x, y) under a 5 x 5 grid of image points incl. the corners."""
    u = np.linspace(-0.5, width_px - 0.5, 5)
    v = np.linspace(-0.5, height_px - 0.5, 5)
    uu, vv = np.meshgrid(u, v)
    x, y = pixel_to_ground(uu.ravel(), vv.ravel(), K, R, C)
    if not np.all(np.isfinite(x)):
        raise ValueError("the camera sees the horizon; the flat-ground renderer needs the ground everywhere")
    return np.stack([x, y], axis=1)


def warp_ground(mosaic: Mosaic, K: np.ndarray, R: np.ndarray, C: np.ndarray, width_px: int, height_px: int) -> np.ndarray:
    """The mosaic as the camera (K, R, C; field frame) sees it, bilinear, BGR uint8."""
    fp = image_footprint(K, R, C, width_px, height_px)
    h, w = mosaic.image.shape[:2]
    pad = 4
    c0 = max(int(math.floor(mosaic.col_of(fp[:, 0].min()))) - pad, 0)
    c1 = min(int(math.ceil(mosaic.col_of(fp[:, 0].max()))) + pad, w)
    r0 = max(int(math.floor(mosaic.row_of(fp[:, 1].max()))) - pad, 0)
    r1 = min(int(math.ceil(mosaic.row_of(fp[:, 1].min()))) + pad, h)
    crop = mosaic.image[r0:r1, c0:c1]
    shift = np.array([[1.0, 0.0, c0], [0.0, 1.0, r0], [0.0, 0.0, 1.0]])
    M = ground_to_image_homography(K, R, C) @ mosaic.pixel_to_ground() @ shift
    return cv2.warpPerspective(crop, M, (width_px, height_px), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REFLECT101)


def apply_camera_effects(img: np.ndarray, gain_bgr: np.ndarray, shade: np.ndarray, noise_sd: float,
                         blur_sigma_px: float, rng: np.random.Generator) -> np.ndarray:
    """Optics blur, then lighting (per-pixel shade x per-channel gain), then sensor noise."""
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    f = img.astype(np.float32)
    f *= shade[..., None]
    f *= gain_bgr[None, None, :]
    if noise_sd > 0:
        f += rng.standard_normal(f.shape, dtype=np.float32) * np.float32(noise_sd)
    return np.clip(f + 0.5, 0, 255).astype(np.uint8)


def encode_jpeg(img: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()
