"""ExG + Otsu + connected components + merging: the classical detector of Zhou et al. 2021
(Eq 1-3), with the two guards that real ground needs (fieldeval issue 9):

* a frame is only segmented when Otsu's split separates two populations that differ like
  leaves and soil do (:func:`vegetation_split`); a frame of bare soil gives no boxes;
* Eq 3's centre distance is measured on the ground, in metres, through the camera model
  (a tilted camera's scale changes from row to row), and two boxes whose union box would
  be mostly soil are not merged (:func:`merge_on_ground`).

A detector is any callable ``image_bgr (H x W x 3 uint8) -> (n, 5) float array`` of
``x_min, y_min, x_max, y_max, score`` in pixel-edge coordinates of the image it was given
(pixel i covers [i, i+1), as OpenCV's component stats and COCO boxes).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

Detector = Callable[[np.ndarray], np.ndarray]
#: ``(u_edge_px, v_edge_px) -> (x_m, y_m)``: ground position of points of the detector's image.
ToGround = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]



def components(mask: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """``(n, labels, stats)``: the 8-connected components of a 0/non-0 uint8 mask, as
    ``cv2.connectedComponentsWithStats(mask, connectivity=8)`` gives them (the same labels, in
    the same order, and the same stats) in about half its time: OpenCV's block-based BBDT
    labelling (the default for 8-connectivity is Spaghetti), into uint16 labels where an image
    cannot hold more components than they count (8-connected components are at least two
    pixels apart: at most a quarter of the pixels, rounded up), else int32. The smaller labels
    image also keeps glibc from mapping and unmapping it on every frame (a 320 x 240 frame's
    int32 labels are 300 KB, past its mmap threshold: 300 page faults a frame).
    tests/test_detection_exact_paths.py holds them equal."""
    h, w = mask.shape[:2]
    ltype = cv2.CV_16U if ((h + 1) // 2) * ((w + 1) // 2) < 65535 else cv2.CV_32S
    n, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(mask, 8, ltype, cv2.CCL_BBDT)
    return n, labels, stats


def excess_green(image_bgr: np.ndarray) -> np.ndarray:
    """ExG = 2G - R - B (Eq 1), clipped to 0..255 as uint8 (soil and shadows go to 0)."""
    b, g, r = cv2.split(image_bgr)
    exg = cv2.subtract(cv2.add(g, g, dtype=cv2.CV_16S), cv2.add(r, b, dtype=cv2.CV_16S), dtype=cv2.CV_16S)
    return cv2.convertScaleAbs(np.maximum(exg, 0))


def excess_green_signed(image_bgr: np.ndarray) -> np.ndarray:
    """ExG = 2G - R - B (Eq 1) as int16 in -510..510, unclipped: the soil's own distribution
    (mostly below 0) is kept, which the separation test needs."""
    b, g, r = cv2.split(image_bgr)
    return cv2.subtract(cv2.add(g, g, dtype=cv2.CV_16S), cv2.add(r, b, dtype=cv2.CV_16S), dtype=cv2.CV_16S)


@dataclass(frozen=True)
class Split:
    """Otsu's split of an ExG histogram: threshold (pixels > it are foreground), the class
    means ``soil_mean`` / ``veg_mean``, the foreground fraction and Otsu's effectiveness
    ``eta = sigma_B^2 / sigma_T^2`` (0..1)."""

    threshold: float
    soil_mean: float
    veg_mean: float
    veg_fraction: float
    eta: float

    @property
    def contrast(self) -> float:
        """ExG difference between the two class means."""
        return self.veg_mean - self.soil_mean


def exg_histogram(exg: np.ndarray) -> np.ndarray:
    """Counts of the integer ExG values -510..510 (1021 bins, float64). int16 images go
    through OpenCV's histogram of ExG + 510 (exact: counts below 2^24 in float32)."""
    exg = np.asarray(exg)
    if exg.dtype == np.int16 and exg.size < 2 ** 24:
        shifted = cv2.add(exg, 510, dtype=cv2.CV_16U)
        return cv2.calcHist([shifted], [0], None, [1021], [0, 1021]).ravel().astype(np.float64)
    return np.bincount(np.asarray(exg, np.int64).ravel() + 510, minlength=1021).astype(np.float64)


def otsu_split(exg: np.ndarray) -> Split:
    """Otsu's threshold of integer ExG values (-510..510) maximising sigma_B^2 (Eq 2)."""
    hist = exg_histogram(exg)
    n = hist.sum()
    if n == 0:
        return Split(0.0, 0.0, 0.0, 0.0, 0.0)
    p = hist / n
    value = np.arange(-510, 511, dtype=np.float64)
    w0 = np.cumsum(p)
    m = np.cumsum(p * value)
    mean = m[-1]
    w1 = 1.0 - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma_b = np.where((w0 > 1e-12) & (w1 > 1e-12), (mean * w0 - m) ** 2 / (w0 * w1), 0.0)
    k = int(np.argmax(sigma_b))   # first maximum: deterministic on ties
    sigma_t = float((p * (value - mean) ** 2).sum())
    if sigma_b[k] <= 0.0 or sigma_t <= 0.0:
        return Split(float(value[-1]), float(mean), float(mean), 0.0, 0.0)
    return Split(float(value[k]), float(m[k] / w0[k]), float((mean - m[k]) / w1[k]), float(w1[k]),
                 float(sigma_b[k] / sigma_t))


def vegetation_split(exg: np.ndarray, *, min_contrast_exg: float, max_vegetation_fraction: float) -> Split | None:
    """Otsu's split if it separates vegetation from soil, else None (no vegetation in view).

    Otsu always splits a histogram in two, also the noise of bare soil. The split is trusted
    only when the mean ExG of the upper class exceeds the lower class's by ``min_contrast_exg``
    (leaves against soil; a split of one soil population gives about 1.6 of its standard
    deviation), and when the upper class covers at most ``max_vegetation_fraction`` of the
    frame (Otsu halves a single population; a downward row-crop camera sees mostly soil).
    The contrast is a difference, so a colour cast that shifts every pixel's ExG (white
    balance) does not change the decision.
    """
    split = otsu_split(exg)
    if split.contrast < min_contrast_exg or split.veg_fraction > max_vegetation_fraction:
        return None
    return split


def otsu_mask(exg: np.ndarray, min_threshold: float) -> np.ndarray:
    """Foreground mask B of Eq 2 with Otsu's threshold T_h and an ExG floor (uint8 ExG)."""
    t_otsu, _ = cv2.threshold(exg, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    _, mask = cv2.threshold(exg, max(t_otsu, min_threshold), 255, cv2.THRESH_BINARY)
    return mask


# --------------------------------------------------------------------------------------
# merging (Eq 3)


def merge_by_centre_distance(boxes: np.ndarray, max_distance_px: float) -> np.ndarray:
    """Merge boxes whose centres are closer than ``max_distance_px`` (Eq 3, in pixels), until stable.

    ``boxes`` is (n, 4+) with x_min, y_min, x_max, y_max first; extra columns are summed
    (used for foreground pixel counts). The order of the result is deterministic.
    (The ``exg-improved`` variant uses this; ``exg-otsu`` merges on the ground.)
    """
    boxes = np.asarray(boxes, float)
    changed = True
    while changed and len(boxes) > 1:
        changed = False
        c = np.column_stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2])
        d = np.hypot(c[:, None, 0] - c[None, :, 0], c[:, None, 1] - c[None, :, 1])
        np.fill_diagonal(d, np.inf)
        parent = np.arange(len(boxes))

        def find(i: int, parent: np.ndarray = parent) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for i, j in zip(*np.nonzero(np.triu(d < max_distance_px))):
            ri, rj = find(i), find(j)
            if ri != rj:
                parent[max(ri, rj)] = min(ri, rj)
                changed = True
        if changed:
            groups: dict[int, list[int]] = {}
            for i in range(len(boxes)):
                groups.setdefault(find(i), []).append(i)
            merged = []
            for root in sorted(groups):
                g = boxes[groups[root]]
                merged.append(np.concatenate([[g[:, 0].min(), g[:, 1].min(), g[:, 2].max(), g[:, 3].max()],
                                              g[:, 4:].sum(axis=0)]))
            boxes = np.array(merged)
    return boxes


def _box_sum(integral: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Sum of the mask inside integer-edge boxes ``b`` (k, 4) from ``cv2.integral``."""
    x0, y0, x1, y1 = (b[..., k].astype(np.int64) for k in range(4))
    return integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]


def merge_on_ground(boxes: np.ndarray, to_ground: ToGround, max_distance_m: float,
                    fill_integral: np.ndarray, min_fill: float) -> np.ndarray:
    """Zhou Eq 3 on the ground: merge boxes whose centres lie closer than ``max_distance_m``
    on the ground, unless the union box would be mostly soil (foreground fill of the union
    below ``min_fill``, from the mask's integral image). Closest pairs first; each round
    merges disjoint pairs, until no pair qualifies. ``boxes`` (n, 5): integer edges + area.
    """
    b = np.asarray(boxes, float).reshape(-1, 5)
    while len(b) > 1:
        cx, cy = to_ground((b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2)
        d = np.hypot(cx[:, None] - cx[None, :], cy[:, None] - cy[None, :])
        i, j = np.nonzero(np.triu(d < max_distance_m, 1))
        if len(i) == 0:
            break
        union = np.column_stack([np.minimum(b[i, 0], b[j, 0]), np.minimum(b[i, 1], b[j, 1]),
                                 np.maximum(b[i, 2], b[j, 2]), np.maximum(b[i, 3], b[j, 3])])
        fill = _box_sum(fill_integral, union) / np.maximum((union[:, 2] - union[:, 0]) * (union[:, 3] - union[:, 1]), 1.0)
        ok = fill >= min_fill
        i, j, union = i[ok], j[ok], union[ok]
        if len(i) == 0:
            break
        order = np.lexsort((j, i, d[i, j]))   # closest first; ties by index: deterministic
        used = np.zeros(len(b), bool)
        keep = np.ones(len(b), bool)
        for k in order:
            if used[i[k]] or used[j[k]]:
                continue
            used[i[k]] = used[j[k]] = True
            b[i[k], :4] = union[k]
            b[i[k], 4] += b[j[k], 4]
            keep[j[k]] = False
        b = b[keep]
    return b


# --------------------------------------------------------------------------------------
# the classical detector


def flat_ground(metres_per_px: float) -> ToGround:
    """Ground model of a downward camera with a constant scale (Zhou's conveyor model): for
    tests, benchmarks and image folders without a camera model."""

    def to_ground(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(u, float) * metres_per_px, -np.asarray(v, float) * metres_per_px

    return to_ground


#: Images up to this many pixels get a table of ground positions (:func:`on_half_pixels`):
#: 16 bytes for each of ~4 half-pixel points a pixel, 20 MB at 640 x 480. A detector keeps the
#: tables of its last :data:`TABLES_KEPT` image sizes (a log's frames have one or two).
TABLE_MAX_PIXELS = 640 * 480
TABLES_KEPT = 4


def on_half_pixels(to_ground: ToGround, width_px: int, height_px: int) -> ToGround:
    """``to_ground`` for an image of ``width_px`` x ``height_px``, looked up where it is asked
    for points on the half-pixel grid of edge coordinates (0, 0.5, .. width_px), where the
    centres of boxes with integer edges lie, and computed by ``to_ground`` elsewhere. The table
    holds ``to_ground``'s own values (computed a band of rows at a time: 0.03 s at 320 x 240),
    so a lookup gives what a call gives (to the bit here; where BLAS sums the camera rotation's
    three products differently for a batch of another size, within an ulp), at half its cost
    per frame (0.06 against 0.11 ms in a profile of the 16x benchmark log). Which frames use
    the table depends on nothing but their size, so a replay in frame workers is that of one
    process on any machine."""
    u = np.arange(2 * width_px + 1) / 2.0
    rows = np.arange(2 * height_px + 1) / 2.0
    gx, gy = np.empty((rows.size, u.size)), np.empty((rows.size, u.size))
    for band in np.array_split(np.arange(rows.size), max(1, rows.size // 32)):
        uu, vv = np.meshgrid(u, rows[band])
        x, y = to_ground(uu.ravel(), vv.ravel())
        gx[band], gy[band] = np.reshape(x, uu.shape), np.reshape(y, uu.shape)

    def lookup(u_px: np.ndarray, v_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u2, v2 = np.multiply(u_px, 2.0), np.multiply(v_px, 2.0)
        with np.errstate(invalid="ignore"):   # NaN: no integer equals it, so the model is asked
            iu, iv = u2.astype(np.intp), v2.astype(np.intp)
        if (np.array_equal(iu, u2) and np.array_equal(iv, v2) and iu.size and iu.min() >= 0 and iv.min() >= 0
                and iu.max() <= 2 * width_px and iv.max() <= 2 * height_px):
            return gx[iv, iu], gy[iv, iu]
        return to_ground(u_px, v_px)

    return lookup


def exg_otsu_detector(*, min_area_px: int, min_exg: float, min_contrast_exg: float,
                      max_vegetation_fraction: float, merge_distance_m: float, merge_min_fill: float,
                      to_ground: ToGround) -> Detector:
    """The classical detector of Zhou et al. (Eq 1-3) with the split test of
    :func:`vegetation_split` and the ground merge of :func:`merge_on_ground`.
    ``to_ground`` maps pixel-edge coordinates of the image given to the ground (m).
    Score = foreground fill of the box."""
    grounds: dict[tuple[int, int], ToGround] = {}   # to_ground on the half-pixel grid, per image size

    def ground_of(w_px: int, h_px: int) -> ToGround:
        if w_px * h_px > TABLE_MAX_PIXELS:
            return to_ground
        if (w_px, h_px) not in grounds:
            if len(grounds) >= TABLES_KEPT:
                del grounds[next(iter(grounds))]      # the oldest; made again if its size returns
            grounds[w_px, h_px] = on_half_pixels(to_ground, w_px, h_px)
        return grounds[w_px, h_px]

    def detect(image_bgr: np.ndarray) -> np.ndarray:
        exg = excess_green_signed(image_bgr)
        split = vegetation_split(exg, min_contrast_exg=min_contrast_exg,
                                 max_vegetation_fraction=max_vegetation_fraction)
        if split is None:
            return np.zeros((0, 5))
        # ExG is integer: ExG > t  <=>  ExG > floor(t); compared in int16, the bool mask viewed as 0/1 uint8
        mask = np.greater(exg, np.int16(math.floor(max(split.threshold, min_exg)))).view(np.uint8)
        _, _, stats = components(mask)
        st = stats[1:]
        st = st[st[:, cv2.CC_STAT_AREA] >= min_area_px]
        if len(st) == 0:
            return np.zeros((0, 5))
        x, y, w, h, area = (st[:, k].astype(float) for k in range(5))
        integral = cv2.integral(mask, sdepth=cv2.CV_32S)
        boxes = merge_on_ground(np.column_stack([x, y, x + w, y + h, area]), ground_of(*mask.shape[::-1]), merge_distance_m,
                                integral, merge_min_fill)
        fill = _box_sum(integral, boxes[:, :4]) / np.maximum((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), 1.0)
        return np.column_stack([boxes[:, :4], np.clip(fill, 0.0, 1.0)])

    return detect
