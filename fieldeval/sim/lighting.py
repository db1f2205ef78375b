"""Illumination of the simulated camera: slow gain and white-balance drift, sudden changes
(the sun going behind or coming out of a cloud) that the auto-exposure undoes over a fraction
of a second, static uneven lighting and vignetting, and the machine's moving shadow.

``exposure_error(t)`` (natural log of the brightness ratio to what the auto-exposure aims
for) is also what degrades the on-board detector right after a sudden change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from fieldeval.geometry import ground_to_pixel

from .scenarios import LightingSpec
from .textures import value_noise
from .vehicle import Sines, eval_sines, make_sines


@dataclass(frozen=True)
class Lighting:
    spec: LightingSpec
    drift: Sines
    wb: tuple[Sines, Sines, Sines]
    step_t_s: np.ndarray        # times of sudden brightness steps
    step_log_gain: np.ndarray   # their sizes (log brightness ratio)
    shadow_wobble: tuple[Sines, Sines]
    static_gain: np.ndarray     # (H, W) uneven lighting x vignette


def make_lighting(spec: LightingSpec, duration_s: float, width_px: int, height_px: int,
                  rng: np.random.Generator) -> Lighting:
    drift = make_sines(rng, spec.drift_frac, 0.02, 0.2)
    wb = tuple(make_sines(rng, spec.wb_drift_frac, 0.01, 0.1) for _ in range(3))
    # as many changes as the rate gives over the log (at least one if the rate is not zero),
    # at random times: a short sample log still shows the effect
    n_clouds = max(int(round(spec.clouds_per_min * duration_s / 60.0)), 1) if spec.clouds_per_min > 0 else 0
    starts = np.sort(rng.uniform(0.5, max(duration_s - 0.5, 0.5), n_clouds))
    lengths = rng.uniform(*spec.cloud_duration_s, n_clouds)
    signs = np.where(rng.uniform(size=n_clouds) < 0.6, -1.0, 1.0)  # mostly the sun going behind
    step_t = np.concatenate([starts, starts + lengths])
    step_g = np.concatenate([signs * spec.cloud_log_gain, -signs * spec.cloud_log_gain])
    order = np.argsort(step_t, kind="stable")
    wobble = (make_sines(rng, 1.0, 0.05, 0.25), make_sines(rng, 1.0, 0.05, 0.25))
    yy, xx = np.mgrid[0:height_px, 0:width_px].astype(np.float32)
    xn, yn = (xx - width_px / 2) / (width_px / 2), (yy - height_px / 2) / (height_px / 2)
    a = rng.uniform(0, 2 * math.pi)
    uneven = 1.0 + spec.uneven_frac * (0.7 * (xn * math.cos(a) + yn * math.sin(a)) / math.sqrt(2)
                                       + 0.3 * value_noise(rng, (height_px, width_px), width_px / 2))
    vignette = 1.0 - spec.vignette * (xn * xn + yn * yn) / 2.0
    return Lighting(spec=spec, drift=drift, wb=wb, step_t_s=step_t[order], step_log_gain=step_g[order],
                    shadow_wobble=wobble, static_gain=(uneven * vignette).astype(np.float32))


def exposure_error(light: Lighting, t_s) -> np.ndarray:
    """Log brightness error left by sudden steps: each decays with the auto-exposure tau."""
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    out = np.zeros(t.shape)
    for ts, g in zip(light.step_t_s, light.step_log_gain):
        dt = t - ts
        on = dt >= 0
        out[on] += g * np.exp(-dt[on] / light.spec.autoexposure_tau_s)
    return out


def channel_gain(light: Lighting, t_s: float) -> np.ndarray:
    """Per-channel (B, G, R) multiplier at time t: drift x sudden change x white balance."""
    g = math.exp(float(eval_sines(light.drift, t_s)) + float(exposure_error(light, t_s)[0]))
    return np.array([g * (1.0 + float(eval_sines(s, t_s))) for s in light.wb], np.float32)


def shadow_polygons(footprint: tuple[float, float, float, float], light: Lighting, t_s: float) -> list[np.ndarray]:
    """The machine's shadow on the ground, vehicle frame (m): a broad band cast by the boom
    frame and a thin one cast by the camera mast; both wander slowly as the heading changes."""
    x0, x1, y0, y1 = footprint
    lx, ly = x1 - x0, y1 - y0
    dy = 0.06 * ly * float(eval_sines(light.shadow_wobble[0], t_s))
    dx = 0.05 * lx * float(eval_sines(light.shadow_wobble[1], t_s))
    band = np.array([[x0 - 0.1 * lx, y0 + 0.12 * ly + dy], [x0 + 0.55 * lx + dx, y0 + 0.20 * ly + dy],
                     [x0 + 0.60 * lx + dx, y0 + 0.34 * ly + dy], [x0 - 0.1 * lx, y0 + 0.30 * ly + dy]])
    mast = np.array([[x0 + 0.70 * lx + dx, y0 - 0.1 * ly], [x0 + 0.74 * lx + dx, y0 - 0.1 * ly],
                     [x0 + 0.95 * lx + 2 * dx, y0 + 0.62 * ly], [x0 + 0.91 * lx + 2 * dx, y0 + 0.62 * ly]])
    return [band, mast]


def shadow_mask(polys_field: list[np.ndarray], K: np.ndarray, R: np.ndarray, C: np.ndarray,
                width_px: int, height_px: int, softness_px: float) -> np.ndarray:
    """Soft 0..1 mask of ground polygons (field frame) seen by the camera (K, R, C)."""
    q = 4  # draw at quarter resolution, blur, scale up
    small = np.zeros((int(math.ceil(height_px / q)), int(math.ceil(width_px / q))), np.uint8)
    for p in polys_field:
        u, v = ground_to_pixel(p[:, 0], p[:, 1], K, R, C)
        pts = np.round(np.stack([(u + 0.5) / q - 0.5, (v + 0.5) / q - 0.5], axis=1) * 16).astype(np.int32)
        cv2.fillPoly(small, [pts], 255, lineType=cv2.LINE_AA, shift=4)
    s = max(softness_px / q, 0.5)
    soft = cv2.GaussianBlur(small.astype(np.float32) * np.float32(1.0 / 255.0), (0, 0), s)
    return cv2.resize(soft, (width_px, height_px), interpolation=cv2.INTER_LINEAR)
