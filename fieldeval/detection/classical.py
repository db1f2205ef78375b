"""Improved classical detector: ExG + Otsu (Zhou Eq 1-2) with the filters field practice
uses to keep broad-leaved crops and drop thin grass weeds.

Steps, on the image reduced to at most ``process_max_side_px``:
1. Gaussian blur (``blur_px`` sigma) before the index: thin blades lose contrast, leaves keep it.
2. ExG = 2G - R - B (Eq 1) or a variant (``index``), Otsu threshold with a floor (Eq 2).
3. Morphological opening with a disc of ``open_px`` diameter, the width of a leaf:
   anything narrower (grass blades, their tips) vanishes, leaves survive.
4. Closing with a disc of ``close_px``: the leaves of one plant join into one blob.
5. Connected components; area >= ``min_area_px`` (``border_area_factor`` times that for a
   blob touching the image border, whose plant is cut off), solidity (area over convex
   hull area) >= ``min_solidity`` (a rosette is compact, a grass clump ragged), broad-leaf
   fraction (vegetation pixels of the blob that survived the opening) >= ``min_leaf_fraction``,
   texture (mean absolute Laplacian of the grey image over the blob, at the processing
   resolution) <= ``max_texture`` (grass mats are busy, leaf blades smooth).
6. Boxes closer than ``merge_distance_px`` (centres, Eq 3) are merged; boxes whose edges
   come within ``merge_gap_px`` of each other are merged too (the leaves of one plant that
   the closing left apart), except boxes touching the image border (plants cut by the
   border, neighbours of the one in view rather than parts of it) and pairs of about the
   same area (two plants, :data:`GAP_MERGE_MAX_AREA_RATIO`).
Score = blob area over the processed image area, so that bigger plants rank first (AP).

Pixel parameters are at full resolution and scaled with the image. The built-in
:data:`DEFAULTS` are sizes on the ground expressed in pixels of :data:`REFERENCE_PIXEL_MM`
(the ARAL photos): given the camera model (``to_ground``), they are converted to the pixels
of the camera at hand (:func:`params_from`), so a leaf-wide opening stays a leaf wide on a
camera that sees 3.5 mm per pixel. Values a pipeline sets itself in ``[detect.exg_improved]``
are pixels of its own camera's full resolution, unless it also sets ``pixel_size_mm`` (the
ground size of a pixel those values are meant for): then they are converted the same way.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from ..errors import FieldevalError
from .exg import components, excess_green, merge_by_centre_distance

if TYPE_CHECKING:
    from ..sections import Detect

#: Defaults chosen by F1 on all 195 ARAL tobacco photos (640 x 480, plants of 100-400 px;
#: in-sample F1 0.936, see benchmarks/detector_real_data.py for scene-held-out figures);
#: the nasir2023 pipeline sets its own for the simulator's smaller plants.
DEFAULTS: dict[str, float] = {
    "blur_px": 0.0,
    "open_px": 27.0,
    "close_px": 21.0,
    "min_area_px": 2500.0,
    "border_area_factor": 1.0,
    "min_solidity": 0.0,
    "merge_distance_px": 0.0,
    "merge_gap_px": 30.0,
    "min_exg": 20.0,
    "min_leaf_fraction": 0.0,
    "max_texture": 140.0,
    "index": 0.0,
    "process_max_side_px": 320.0,
}

#: ``index``: 0 = ExG (Eq 1); 1 = ExG on chromatic coordinates r, g, b = R, G, B / (R+G+B),
#: scaled to 0..255 (brightness-free: shadowed and pale leaves alike); 2 = green-red
#: opponent axis -a* of CIELAB (pale blue-green tobacco leaves stay well apart from soil).
INDEX_NAMES = {0: "exg", 1: "exg-chromatic", 2: "lab-a"}

KEYS = tuple(DEFAULTS)

#: Ground size of a pixel (mm) for which the px values of :data:`DEFAULTS` are given: the
#: ARAL tobacco photos (640 x 480 over 0.48 m).
REFERENCE_PIXEL_MM = 0.75

#: Parameters that are lengths in pixels (areas: ``min_area_px``); ``process_max_side_px`` is
#: a processing resolution, not a size on the ground.
_LENGTH_KEYS = tuple(k for k in KEYS if k.endswith("_px") and k not in ("min_area_px", "process_max_side_px"))


def _disc(d_px: float) -> np.ndarray | None:
    d = int(round(d_px))
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d)) if d >= 2 else None


def _index(img: np.ndarray, kind: int) -> np.ndarray:
    """Vegetation index as uint8 (0 = soil side)."""
    if kind == 0:
        return excess_green(img)
    if kind == 1:
        f = img.astype(np.float32)
        total = f.sum(axis=2) + 1.0
        b, g, r = f[..., 0] / total, f[..., 1] / total, f[..., 2] / total
        return np.clip((2 * g - r - b) * 255.0, 0, 255).astype(np.uint8)
    if kind == 2:
        a = cv2.cvtColor(img, cv2.COLOR_BGR2LAB)[..., 1].astype(np.int16)   # 128 = neutral, < 128 green
        return np.clip((128 - a) * 4, 0, 255).astype(np.uint8)
    raise ValueError(f"exg-improved: index must be 0, 1 or 2 ({INDEX_NAMES}), got {kind}")


#: The gap merge joins a piece to a larger blob (a leaf the closing left apart from its
#: plant), never two blobs of about the same area: the smaller one above this share of the
#: larger is a neighbouring plant (sample logs E2, E3: squares of equal size at a diagonal,
#: a few mm apart). Measured (F1, ground-scaled defaults): photos 0.934 (0.936 without the
#: test), E2 0.998 / E3 0.968 (0.949 / 0.882 without); 0.75 and 0.8 gave E2 0.982 / 0.975.
GAP_MERGE_MAX_AREA_RATIO = 0.7


def merge_within_gap(boxes: np.ndarray, gap_px: float, width_px: int, height_px: int, *,
                     max_area_ratio: float = GAP_MERGE_MAX_AREA_RATIO) -> np.ndarray:
    """Merge boxes ``(n, 5)`` (edges + area) whose edges are within ``gap_px`` of each other,
    until stable; boxes touching the image border are left as they are, and so are pairs
    whose smaller area exceeds ``max_area_ratio`` of the larger (two plants, not a plant and
    a leaf of it; 1 = no such test). Areas add up."""
    b = [list(r) for r in np.asarray(boxes, float)]

    def inner(r: list) -> bool:
        return r[0] > 0 and r[1] > 0 and r[2] < width_px and r[3] < height_px

    def near(p: list, q: list) -> bool:
        return (p[0] - gap_px <= q[2] and q[0] - gap_px <= p[2] and p[1] - gap_px <= q[3]
                and q[1] - gap_px <= p[3])

    def piece(p: list, q: list) -> bool:
        return min(p[4], q[4]) <= max_area_ratio * max(p[4], q[4])

    merged = True
    while merged:
        merged = False
        for i, j in itertools.combinations(range(len(b)), 2):
            p, q = b[i], b[j]
            if inner(p) and inner(q) and near(p, q) and piece(p, q):
                b[i] = [min(p[0], q[0]), min(p[1], q[1]), max(p[2], q[2]), max(p[3], q[3]), p[4] + q[4]]
                del b[j]
                merged = True
                break
    return np.array(b, float).reshape(-1, boxes.shape[1])


def exg_improved_detector(**params: float):
    """Detector callable (see :mod:`fieldeval.stages.detect`) with the parameters of
    :data:`DEFAULTS` (unknown names raise TypeError)."""
    unknown = set(params) - set(DEFAULTS)
    if unknown:
        raise TypeError(f"unknown exg-improved parameter(s): {', '.join(sorted(unknown))}")
    p = {**DEFAULTS, **params}

    def detect(image_bgr: np.ndarray) -> np.ndarray:
        h, w = image_bgr.shape[:2]
        s = min(1.0, p["process_max_side_px"] / max(h, w)) if p["process_max_side_px"] > 0 else 1.0
        img = image_bgr if s == 1.0 else cv2.resize(image_bgr, (max(1, round(w * s)), max(1, round(h * s))),
                                                     interpolation=cv2.INTER_AREA)
        sx, sy = img.shape[1] / w, img.shape[0] / h
        if p["blur_px"] > 0:
            img = cv2.GaussianBlur(img, (0, 0), p["blur_px"] * s)
        exg = _index(img, int(p["index"]))
        t_otsu, _ = cv2.threshold(exg, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        _, mask = cv2.threshold(exg, max(t_otsu, p["min_exg"]), 255, cv2.THRESH_BINARY)
        raw = mask
        if (k := _disc(p["open_px"] * s)) is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, k)
        opened = mask
        if (k := _disc(p["close_px"] * s)) is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, k)
        n, labels, stats = components(mask)
        if p["max_texture"] > 0:
            gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            texture = np.abs(cv2.Laplacian(gray, cv2.CV_16S, ksize=3))
        hh, ww = mask.shape
        rows = []
        for i in range(1, n):
            x, y, bw, bh, area = (int(v) for v in stats[i])
            at_border = x == 0 or y == 0 or x + bw == ww or y + bh == hh
            need = p["min_area_px"] * s * s * (p["border_area_factor"] if at_border else 1.0)
            if area < need:
                continue
            if p["min_solidity"] > 0:
                blob = (labels[y:y + bh, x:x + bw] == i).astype(np.uint8)
                contours, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
                hull = cv2.contourArea(cv2.convexHull(np.vstack(contours)))
                if area < p["min_solidity"] * max(hull, 1.0):
                    continue
            if p["min_leaf_fraction"] > 0:
                # broad-leaf fraction: of the vegetation pixels inside the blob, the share that
                # survived the leaf-sized opening (grass blades do not; tobacco leaves do)
                blob = labels[y:y + bh, x:x + bw] == i
                veg = np.count_nonzero(raw[y:y + bh, x:x + bw][blob])
                broad = np.count_nonzero(opened[y:y + bh, x:x + bw][blob])
                if broad < p["min_leaf_fraction"] * max(veg, 1):
                    continue
            if p["max_texture"] > 0:
                # mean |Laplacian| of the grey image over the blob: a mat of grass blades is
                # busy, a leaf blade is smooth
                blob = labels[y:y + bh, x:x + bw] == i
                if texture[y:y + bh, x:x + bw][blob].mean() > p["max_texture"]:
                    continue
            rows.append((x, y, x + bw, y + bh, area))
        if not rows:
            return np.zeros((0, 5))
        boxes = np.array(rows, float)
        if p["merge_distance_px"] > 0:
            boxes = merge_by_centre_distance(boxes, p["merge_distance_px"] * s)
        if p["merge_gap_px"] > 0:
            boxes = merge_within_gap(boxes, p["merge_gap_px"] * s, ww, hh)
        score = np.clip(boxes[:, 4] / float(hh * ww), 0.0, 1.0)
        out = boxes[:, :4] / np.array([sx, sy, sx, sy])
        return np.column_stack([out, score])

    return detect


def params_from(section: Mapping[str, Any] | Detect, scale: float = 1.0,
                metres_per_px: float | None = None) -> dict[str, float]:
    """The improved-variant parameters from a pipeline ``[detect]`` section (a typed
    :class:`~fieldeval.sections.Detect` or its dict; its table ``[detect.exg_improved]``;
    missing keys take :data:`DEFAULTS`) for an image of ``scale`` times the camera's full
    resolution.

    Without ``metres_per_px`` every pixel size is multiplied by ``scale`` (areas by its
    square). With it (the ground size of one pixel of that image, from the camera model),
    the defaults' pixel sizes, and the section's own when it sets ``pixel_size_mm``, are
    multiplied instead by ``reference / metres_per_px`` (reference :data:`REFERENCE_PIXEL_MM`
    or ``pixel_size_mm``): the same size on the ground."""
    table = section.get("exg_improved") if isinstance(section, Mapping) else section.exg_improved
    given = dict(table or {})
    own_mm = given.pop("pixel_size_mm", None)
    if own_mm is not None and not (isinstance(own_mm, (int, float)) and own_mm > 0):
        raise FieldevalError(f"[detect.exg_improved].pixel_size_mm must be a positive number, got {own_mm!r}")
    if metres_per_px is not None and not (np.isfinite(metres_per_px) and metres_per_px > 0):
        raise FieldevalError(f"exg-improved: ground size of a pixel must be positive, got {metres_per_px!r} m")

    def factor(key: str) -> float:
        if metres_per_px is None or (key in given and own_mm is None):
            return scale
        ref_mm = own_mm if key in given else REFERENCE_PIXEL_MM
        return float(f"{ref_mm / 1000.0 / metres_per_px:.6g}")   # 6 digits: no float noise in the sizes

    out = {}
    for k in KEYS:
        v = float(given.get(k, DEFAULTS[k]))
        if k in _LENGTH_KEYS:
            v *= factor(k)
        elif k == "min_area_px":
            v *= factor(k) ** 2
        out[k] = v
    return out


def ground_metres_per_px(to_ground, width_px: int, height_px: int) -> float:
    """Ground size of one pixel at the centre of an image (geometric mean of the sizes across
    and along, in metres), from ``to_ground`` (pixel edges -> metres; a tilted camera's scale
    changes from row to row, so the centre stands for the image)."""
    cu, cv = width_px / 2.0, height_px / 2.0
    x, y = to_ground(np.array([cu - 0.5, cu + 0.5, cu, cu]), np.array([cv, cv, cv - 0.5, cv + 0.5]))
    across = float(np.hypot(x[1] - x[0], y[1] - y[0]))
    along = float(np.hypot(x[3] - x[2], y[3] - y[2]))
    return float(np.sqrt(across * along))


def ground_scaled_detector(section: dict, to_ground, scale: float = 1.0):
    """``exg-improved`` with the parameters of :func:`params_from` converted to the ground
    scale that ``to_ground`` (the camera model, for images of ``scale`` times full
    resolution) gives at the centre of each image size it meets."""
    built: dict[tuple[int, int], object] = {}

    def detect(image_bgr: np.ndarray) -> np.ndarray:
        h, w = image_bgr.shape[:2]
        if (w, h) not in built:
            built[(w, h)] = exg_improved_detector(**params_from(section, scale, ground_metres_per_px(to_ground, w, h)))
        return built[(w, h)](image_bgr)

    return detect
