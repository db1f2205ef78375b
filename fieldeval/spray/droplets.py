"""Droplet source: spray pattern, directions, diameters and exit speed (Zhou et al. 2021, Eq 8-10).

The nozzle points straight down (-z), "the spray direction is vertical to the ground plane".
Every pattern is defined, as the paper does with water-sensitive paper, by where droplets
land on a horizontal sheet below the nozzle: a stain at ``P`` gives the direction
``v = (P - S) / |P - S|`` (Eq 8-9), ``S`` the nozzle. Spray height therefore only scales the
pattern. Patterns (``SourceParams.pattern``):

- ``"flat_fan"`` (default; the paper's TeeJet VeeJet H-VV9515 is a flat-fan nozzle, 90 degrees
  at 1.5 bar): stains uniform over a thin strip across the travel direction (x), of full
  angle ``spray_angle_deg`` across and ``fan_depth_deg`` along travel;
- ``"full_cone"``: stains uniform over the disk of half-angle ``spray_angle_deg / 2``;
- ``"hollow_cone"``: stains uniform over the outer ring (``hollow_fraction`` of the radius);
- ``"stain"``: directions and diameters measured from a stain image (``stain_droplets``), drawn
  with replacement (the paper's Monte Carlo draw, Fig 8e).

Diameters are uniform in ``[diameter_min_m, diameter_max_m]`` (200-400 um in the paper) except
for ``"stain"``, where each stain carries its own diameter (Eq 10). The exit speed defaults to
the Bernoulli speed ``sqrt(2 dP / rho)`` at the paper's 1.5 bar (17.3 m/s), an upper bound
for the sheet speed at the orifice.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from ..errors import FieldevalError
from .dynamics import RHO_WATER_KG_M3

PATTERNS = ("flat_fan", "full_cone", "hollow_cone", "stain")


def bernoulli_speed_m_s(pressure_pa: float, rho_kg_m3: float = RHO_WATER_KG_M3) -> float:
    """Ideal orifice exit speed sqrt(2 dP / rho)."""
    if pressure_pa < 0:
        raise FieldevalError(f"spray pressure must be >= 0 Pa, got {pressure_pa}")
    return float(np.sqrt(2.0 * pressure_pa / rho_kg_m3))


#: Paper's operating point: 1.5 bar, 90 degree spray angle, 200-400 um droplets.
PAPER_PRESSURE_PA = 1.5e5
PAPER_SPRAY_ANGLE_DEG = 90.0


@dataclass(frozen=True)
class SourceParams:
    """Nozzle spray pattern, droplet sizes and speed (see module docstring)."""

    pattern: str = "flat_fan"
    spray_angle_deg: float = PAPER_SPRAY_ANGLE_DEG
    fan_depth_deg: float = 2.0
    hollow_fraction: float = 0.2
    diameter_min_m: float = 200e-6
    diameter_max_m: float = 400e-6
    exit_speed_m_s: float = bernoulli_speed_m_s(PAPER_PRESSURE_PA)
    #: for ``pattern="stain"``: unit directions (K, 3) and diameters (K,) from ``stain_droplets``
    stain_directions: np.ndarray | None = None
    stain_diameters_m: np.ndarray | None = None

    def validate(self) -> None:
        if self.pattern not in PATTERNS:
            raise FieldevalError(
                f"unknown spray pattern {self.pattern!r}; expected one of {', '.join(PATTERNS)}"
            )
        if not 0.0 < self.spray_angle_deg < 180.0:
            raise FieldevalError(f"spray angle must be in (0, 180) degrees, got {self.spray_angle_deg}")
        if not 0.0 <= self.fan_depth_deg < 180.0:
            raise FieldevalError(f"fan depth angle must be in [0, 180) degrees, got {self.fan_depth_deg}")
        if not 0.0 < self.hollow_fraction <= 1.0:
            raise FieldevalError(f"hollow-cone ring fraction must be in (0, 1], got {self.hollow_fraction}")
        if not 0.0 < self.diameter_min_m <= self.diameter_max_m:
            raise FieldevalError(
                f"droplet diameters need 0 < min <= max, got {self.diameter_min_m} m, {self.diameter_max_m} m"
            )
        if self.exit_speed_m_s < 0:
            raise FieldevalError(f"droplet exit speed must be >= 0 m/s, got {self.exit_speed_m_s}")
        if self.pattern == "stain":
            if (
                self.stain_directions is None
                or self.stain_diameters_m is None
                or len(self.stain_directions) == 0
            ):
                raise FieldevalError(
                    "spray pattern 'stain' needs stain_directions and stain_diameters_m (stain_droplets)"
                )
            if len(self.stain_directions) != len(self.stain_diameters_m):
                raise FieldevalError("stain_directions and stain_diameters_m differ in length")


def _unit_down(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Directions from a nozzle at unit height to sheet points (x, y): Eq 8-9 with |S - P_z| = 1."""
    v = np.stack([x, y, -np.ones_like(x)], axis=-1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def sample_directions(
    n: int, params: SourceParams, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` unit initial directions (n, 3) and diameters (n,) in metres for one nozzle."""
    params.validate()
    if params.pattern == "stain":
        idx = rng.integers(0, len(params.stain_directions), size=n)
        return (
            np.asarray(params.stain_directions, dtype=float)[idx],
            np.asarray(params.stain_diameters_m, dtype=float)[idx],
        )
    t = np.tan(np.radians(params.spray_angle_deg) / 2.0)
    u1, u2 = rng.random(n), rng.random(n)
    if params.pattern == "flat_fan":
        depth = np.tan(np.radians(params.fan_depth_deg) / 2.0)
        dirs = _unit_down(t * (2.0 * u1 - 1.0), depth * (2.0 * u2 - 1.0))
    else:
        inner = 0.0 if params.pattern == "full_cone" else (1.0 - params.hollow_fraction) ** 2
        r = t * np.sqrt(inner + (1.0 - inner) * u1)  # area-uniform on the disk / ring
        psi = 2.0 * np.pi * u2
        dirs = _unit_down(r * np.cos(psi), r * np.sin(psi))
    diam = rng.uniform(params.diameter_min_m, params.diameter_max_m, size=n)
    return dirs, diam


def emit(
    nozzle_m: np.ndarray,
    n: int,
    params: SourceParams,
    rng: np.random.Generator,
    nozzle_vel_m_s: np.ndarray = (0.0, 0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Release ``n`` droplets at ``nozzle_m`` (3,): positions (n, 3), velocities (n, 3), diameters (n,).

    Droplets leave at ``exit_speed_m_s`` along their direction plus the nozzle's own velocity
    (a moving boom carries its droplets along; the paper's nozzle moves at 1 m/s).
    """
    dirs, diam = sample_directions(n, params, rng)
    pos = np.broadcast_to(np.asarray(nozzle_m, dtype=float), (n, 3)).copy()
    vel = dirs * params.exit_speed_m_s + np.asarray(nozzle_vel_m_s, dtype=float)
    return pos, vel, diam


# --- stain image -> directions (Eq 8-10) ---------------------------------------------------


def stain_peaks(bw: np.ndarray, min_height_px: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Droplet centres in a binary stain image: distance transform, then its local maxima.

    ``I`` is the Euclidean distance of every stain pixel (``bw != 0``) to the nearest
    background pixel (the paper's "height of droplet", Fig 8c). Local maxima of ``I``
    (plateaus merged to their centroid) are candidate droplets; taking them by decreasing
    height, a candidate inside the inscribed circle of an already kept one (distance < its
    height) belongs to that droplet and is dropped. This splits touching stains (two peaks
    with a saddle, Fig 8b) and ignores ridge artefacts of the digital distance map.

    Returns ``centres_px`` (K, 2) as (row, col) floats and ``heights_px`` (K,), sorted by
    decreasing height, then row, then column.
    """
    bw = np.asarray(bw) != 0
    if bw.ndim != 2:
        raise FieldevalError(f"stain image must be 2-D (rows x cols), got shape {bw.shape}")
    dist = ndimage.distance_transform_edt(bw)
    peak = (dist >= min_height_px) & (dist == ndimage.maximum_filter(dist, size=3, mode="constant"))
    labels, k = ndimage.label(peak, structure=np.ones((3, 3)))
    if k == 0:
        return np.zeros((0, 2)), np.zeros(0)
    idx = np.arange(1, k + 1)
    centres = np.array(ndimage.center_of_mass(peak, labels, idx), dtype=float).reshape(-1, 2)
    heights = np.asarray(ndimage.maximum(dist, labels, idx), dtype=float)
    order = np.lexsort((centres[:, 1], centres[:, 0], -heights))
    centres, heights = centres[order], heights[order]
    keep: list[int] = []
    for i in range(len(heights)):
        if keep:
            d = np.linalg.norm(centres[keep] - centres[i], axis=1)
            if np.any(d < heights[keep]):
                continue
        keep.append(i)
    return centres[keep], heights[keep]


def stain_droplets(
    bw: np.ndarray,
    *,
    spray_angle_deg: float = PAPER_SPRAY_ANGLE_DEG,
    nozzle_height_m: float = 0.2,
    diameter_min_m: float = 200e-6,
    diameter_max_m: float = 400e-6,
    pixel_m: float | None = None,
    nozzle_px: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Directions and diameters of droplets from a water-sensitive-paper image (Eq 8-10).

    The paper lies on the ground ``nozzle_height_m`` below the nozzle ``S = (0, 0, h)``,
    image top = forward (+y), columns = +x; ``nozzle_px`` (row, col) is the nozzle's foot
    (default: image centre). Without ``pixel_m`` the scale follows from the spray angle, as
    in the paper: the image's larger side spans the pattern width ``2 h tan(angle / 2)``.

    Eq 8-9: ``V = P - S``, ``v = V / |V|``. Eq 10 as extracted,
    ``r = I (D_max - D_min) / (I - min I) + r_min``, divides by zero at the smallest stain and
    leaves [D_min, D_max]; the text describes a linear map of stain height onto the nozzle's
    diameter range, which is used here: ``D = D_min + (I - min I) (D_max - D_min) / (max I - min I)``
    (all stains equal: the mid-range diameter).

    Returns unit directions (K, 3), diameters (K,) in metres and stain points ``P`` (K, 3).
    """
    bw = np.asarray(bw)
    if nozzle_height_m <= 0:
        raise FieldevalError(f"nozzle height above the stain paper must be > 0 m, got {nozzle_height_m}")
    if not 0.0 < diameter_min_m <= diameter_max_m:
        raise FieldevalError(f"droplet diameters need 0 < min <= max, got {diameter_min_m}, {diameter_max_m}")
    centres, heights = stain_peaks(bw)
    if len(heights) == 0:
        raise FieldevalError("stain image has no droplet stains (no nonzero pixels after thresholding)")
    rows, cols = bw.shape[:2]
    if pixel_m is None:
        pixel_m = 2.0 * nozzle_height_m * np.tan(np.radians(spray_angle_deg) / 2.0) / max(rows, cols)
    c_row, c_col = nozzle_px if nozzle_px is not None else ((rows - 1) / 2.0, (cols - 1) / 2.0)
    p = np.stack(
        [(centres[:, 1] - c_col) * pixel_m, (c_row - centres[:, 0]) * pixel_m, np.zeros(len(heights))], axis=1
    )
    v = p - np.array([0.0, 0.0, nozzle_height_m])  # Eq 8
    dirs = v / np.linalg.norm(v, axis=1, keepdims=True)  # Eq 9
    span = heights.max() - heights.min()
    if span > 0:
        diam = diameter_min_m + (heights - heights.min()) * (diameter_max_m - diameter_min_m) / span
    else:
        diam = np.full(len(heights), 0.5 * (diameter_min_m + diameter_max_m))
    return dirs, diam, p


def synthetic_stain_image(
    shape_px: tuple[int, int] = (200, 200),
    n_stains: int = 60,
    radius_px: tuple[int, int] = (2, 6),
    seed: int = 0,
    gap_px: int = 2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A binary water-sensitive-paper image with round, separated stains inside the inscribed circle.

    Returns ``bw`` (uint8, stains = 1), integer centres (K, 2) as (row, col) and radii (K,).
    Stains are digital disks ``(r - r0)^2 + (c - c0)^2 <= R^2``; ``gap_px`` background pixels
    at least separate any two. Fewer than ``n_stains`` come back if they do not fit.
    """
    rng = np.random.default_rng(seed)
    rows, cols = shape_px
    lo, hi = radius_px
    centre = np.array([(rows - 1) / 2.0, (cols - 1) / 2.0])
    limit = min(rows, cols) / 2.0
    placed_c: list[np.ndarray] = []
    placed_r: list[int] = []
    for _ in range(50 * n_stains):
        if len(placed_r) >= n_stains:
            break
        r = int(rng.integers(lo, hi + 1))
        c = np.array([rng.integers(0, rows), rng.integers(0, cols)])
        if np.linalg.norm(c - centre) > limit - r - 1:
            continue
        if placed_c:
            d = np.linalg.norm(np.array(placed_c) - c, axis=1)
            if np.any(d < np.array(placed_r) + r + gap_px + 1):
                continue
        placed_c.append(c)
        placed_r.append(r)
    rr, cc = np.mgrid[0:rows, 0:cols]
    bw = np.zeros(shape_px, dtype=np.uint8)
    for c, r in zip(placed_c, placed_r):
        bw[(rr - c[0]) ** 2 + (cc - c[1]) ** 2 <= r * r] = 1
    return bw, np.array(placed_c, dtype=int).reshape(-1, 2), np.array(placed_r, dtype=int)


def load_stain_image(path: str | Path) -> np.ndarray:
    """Read a stain image (PNG/JPEG/...) as a binary mask: Otsu threshold, stains = minority class.

    Water-sensitive paper shows dark stains on a light sheet, a binarised image may show
    white stains on black; in both, stains cover less of the paper than the background.
    """
    import cv2

    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FieldevalError(
            f"{path}: cannot read stain image (expected a PNG/JPEG/TIFF water-sensitive-paper image)"
        )
    _, mask = cv2.threshold(img, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    if mask.mean() > 0.5:
        mask = 1 - mask
    if not mask.any():
        raise FieldevalError(f"{path}: stain image is uniform; expected stains on a contrasting background")
    return mask.astype(np.uint8)
