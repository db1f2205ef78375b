"""detect: plant boxes in pixels for every frame (Zhou et al. 2021, Eq 1-3).

A detector is any callable ``image_bgr (H x W x 3 uint8) -> (n, 5) float array`` of
``x_min, y_min, x_max, y_max, score`` in pixel-edge coordinates of the image it was given
(pixel i covers [i, i+1), as OpenCV's component stats and COCO boxes). The stage converts
them to the camera model's convention, where pixel centres sit at integers, at full
resolution: ``u = r * edge - 0.5`` for a decode reduction r. The classical one
(``exg-otsu``) is ExG + Otsu + connected components + merging by centre distance, with two
guards that real ground needs (fieldeval issue 9):

* a frame is only segmented when Otsu's split separates two populations that differ like
  leaves and soil do (:func:`vegetation_split`); a frame of bare soil gives no boxes;
* Eq 3's centre distance is measured on the ground, in metres, through the camera model
  (a tilted camera's scale changes from row to row), and two boxes whose union box would
  be mostly soil are not merged (:func:`merge_on_ground`).

A learned detector plugs in through :func:`make_detector`. Frames that do not decode, or
whose header announces more pixels than :data:`MAX_SIDE_PX` / :data:`MAX_PIXELS`, are
skipped and counted in the ``frames`` table (``status``), never fatal.
"""

from __future__ import annotations

import struct
import sys
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np
import pandas as pd
from tqdm import tqdm

from .. import geometry
from ..errors import FieldevalError
from ..logs import images, roles, signals
from ..pipeline import stage

Detector = Callable[[np.ndarray], np.ndarray]
#: ``(u_edge_px, v_edge_px) -> (x_m, y_m)``: ground position of points of the detector's image.
ToGround = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]

_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}

#: Frames larger than this on a side, or in total, are skipped as ``oversized`` before any
#: decoding: 8192 px covers every machine-vision camera a sprayer carries (and 2x 4K);
#: 40 Mpx bounds the memory one decode may take (120 MB BGR).
MAX_SIDE_PX = 8192
MAX_PIXELS = 40_000_000

FRAME_STATUSES = ("ok", "undecodable", "oversized") + tuple(signals.REASONS[1:])   # + unusable stamps


# --------------------------------------------------------------------------------------
# vegetation index and the trust test of Otsu's split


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


def otsu_split(exg: np.ndarray) -> Split:
    """Otsu's threshold of integer ExG values (-510..510) maximising sigma_B^2 (Eq 2)."""
    hist = np.bincount(np.asarray(exg, np.int64).ravel() + 510, minlength=1021).astype(np.float64)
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

        def find(i: int) -> int:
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


def exg_otsu_detector(*, min_area_px: int, min_exg: float, min_contrast_exg: float,
                      max_vegetation_fraction: float, merge_distance_m: float, merge_min_fill: float,
                      to_ground: ToGround) -> Detector:
    """The classical detector of Zhou et al. (Eq 1-3) with the split test of
    :func:`vegetation_split` and the ground merge of :func:`merge_on_ground`.
    ``to_ground`` maps pixel-edge coordinates of the image given to the ground (m).
    Score = foreground fill of the box."""

    def detect(image_bgr: np.ndarray) -> np.ndarray:
        exg = excess_green_signed(image_bgr)
        split = vegetation_split(exg, min_contrast_exg=min_contrast_exg,
                                 max_vegetation_fraction=max_vegetation_fraction)
        if split is None:
            return np.zeros((0, 5))
        mask = (exg > max(split.threshold, min_exg)).astype(np.uint8)
        n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
        st = stats[1:]
        st = st[st[:, cv2.CC_STAT_AREA] >= min_area_px]
        if len(st) == 0:
            return np.zeros((0, 5))
        x, y, w, h, area = (st[:, k].astype(float) for k in range(5))
        integral = cv2.integral(mask, sdepth=cv2.CV_32S)
        boxes = merge_on_ground(np.column_stack([x, y, x + w, y + h, area]), to_ground, merge_distance_m,
                                integral, merge_min_fill)
        fill = _box_sum(integral, boxes[:, :4]) / np.maximum((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), 1.0)
        return np.column_stack([boxes[:, :4], np.clip(fill, 0.0, 1.0)])

    return detect


def ground_model(cfg: dict, camera_info: dict | None, reduction: int) -> ToGround:
    """:data:`ToGround` for images decoded at 1/``reduction`` of the camera's resolution:
    the pipeline's camera model (``[localize].camera_model``; intrinsics from
    ``[rig].camera_matrix`` or the log's CameraInfo, height and tilt from ``[rig]``)."""
    from .localize import camera_intrinsics

    K, _, _ = camera_intrinsics(cfg, camera_info)
    rig, loc = cfg["rig"], cfg.get("localize", {})
    if loc.get("camera_model") == "pixel_per_mm":
        if "pixels_per_mm" not in loc:
            raise FieldevalError("[localize].camera_model = 'pixel_per_mm' needs [localize].pixels_per_mm")

        def to_ground(u, v):
            return geometry.pixel_per_mm_to_ground(np.asarray(u) * reduction - 0.5, np.asarray(v) * reduction - 0.5,
                                                   loc["pixels_per_mm"], K[0, 2], K[1, 2])
        return to_ground
    R = geometry.camera_rotation(np.radians(rig["camera_tilt_deg"]))
    C = geometry.camera_centre(rig["camera_height_m"])

    def to_ground(u, v):
        return geometry.pixel_to_ground(np.asarray(u) * reduction - 0.5, np.asarray(v) * reduction - 0.5, K, R, C)
    return to_ground


def detector_ground(cfg: dict, camera_info: dict | None, reduction: int) -> ToGround | None:
    """The camera model for the classical detectors: ``exg-otsu`` needs it (no intrinsics is
    an error); ``exg-improved`` uses it where there are intrinsics (else its pixel sizes are
    taken as given); None for the others."""
    if cfg["detect"]["detector"] == "exg-otsu":
        return ground_model(cfg, camera_info, reduction)
    if cfg["detect"]["detector"] == "exg-improved" and (camera_info or "camera_matrix" in cfg["rig"]):
        return ground_model(cfg, camera_info, reduction)
    return None


def make_detector(params: dict, scale: float = 1.0, to_ground: ToGround | None = None) -> Detector:
    """The detector named by ``[detect].detector``; pixel thresholds are given at full
    resolution and scaled by ``scale`` (decode reduction). ``exg-otsu`` needs ``to_ground``
    (:func:`ground_model`, or :func:`flat_ground` for an image without a camera model);
    ``exg-improved`` converts its built-in sizes to the ground scale of ``to_ground`` if given."""
    if params["detector"] == "exg-otsu":
        if to_ground is None:
            raise FieldevalError("[detect].detector = 'exg-otsu' merges boxes by ground distance and needs a "
                                 "camera model (intrinsics from CameraInfo or [rig].camera_matrix)")
        return exg_otsu_detector(min_area_px=max(1, int(round(params["min_area_px"] * scale * scale))),
                                 min_exg=params["min_exg"], min_contrast_exg=params["min_contrast_exg"],
                                 max_vegetation_fraction=params["max_vegetation_fraction"],
                                 merge_distance_m=params["merge_distance_m"],
                                 merge_min_fill=params["merge_min_fill"], to_ground=to_ground)
    if params["detector"] == "exg-improved":
        # with the camera model, the built-in sizes follow the ground scale (classical.params_from)
        from ..detection.classical import exg_improved_detector, ground_scaled_detector, params_from

        if to_ground is not None:
            return ground_scaled_detector(params, to_ground, scale)
        return exg_improved_detector(**params_from(params, scale))
    if params["detector"] == "cnn":
        # the network letterboxes whatever it is given: no pixel thresholds to scale
        from ..detection.detectors import pipeline_cnn

        return pipeline_cnn(params)
    raise FieldevalError(f"[detect].detector = {params['detector']!r} is not built in this version "
                         "(available: 'exg-otsu', 'exg-improved', 'cnn')")


# --------------------------------------------------------------------------------------
# frames: header sizes, decoding, skipping

_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_STANDALONE = {0x01, 0xD8} | set(range(0xD0, 0xD8))


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's SOF marker, without decoding; None if there is none."""
    if len(data) < 4 or data[0] != 0xFF or data[1] != 0xD8:
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:        # fill byte
            i += 1
            continue
        if marker in _STANDALONE:
            i += 2
            continue
        if marker in (0xD9, 0xDA):   # end of image, start of scan: no frame header before it
            return None
        (length,) = struct.unpack_from(">H", data, i + 2)
        if marker in _SOF:
            if i + 9 > len(data):
                return None
            h, w = struct.unpack_from(">HH", data, i + 5)
            return int(w), int(h)
        if length < 2:
            return None
        i += 2 + length
    return None


def png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk; None if it is not a PNG."""
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    w, h = struct.unpack_from(">II", data, 16)
    return int(w), int(h)


def frame_size(frame: images.Frame) -> tuple[int, int] | None:
    """(width, height) of a frame from its header (raw images: the array), None if unknown."""
    if isinstance(frame.data, np.ndarray):
        return int(frame.data.shape[1]), int(frame.data.shape[0])
    data = bytes(frame.data[:1 << 16]) if not isinstance(frame.data, bytes) else frame.data
    return jpeg_size(data) or png_size(data)


def is_oversized(size: tuple[int, int]) -> bool:
    """Beyond :data:`MAX_SIDE_PX` on a side or :data:`MAX_PIXELS` in total."""
    w, h = size
    return max(w, h) > MAX_SIDE_PX or w * h > MAX_PIXELS


def reduction_for_width(width_px: int, params: dict) -> int:
    """``[detect].decode_reduction``, or for ``"auto"`` the largest of 1, 2, 4, 8 that keeps
    the decoded width at least ``detect_width_px`` (JPEG decodes 2-8x smaller almost for free)."""
    r = params["decode_reduction"]
    if r != "auto":
        return int(r)
    return max([k for k in (1, 2, 4, 8) if width_px / k >= params["detect_width_px"]] or [1])


def decode_frame(frame: images.Frame, reduction: int) -> np.ndarray | None:
    """BGR image of a frame, decoded at 1/reduction size (DCT-domain for JPEG); None if
    undecodable (OpenCV errors included)."""
    try:
        if isinstance(frame.data, np.ndarray):
            img = frame.data
            return img if reduction == 1 else cv2.resize(img, None, fx=1 / reduction, fy=1 / reduction,
                                                         interpolation=cv2.INTER_AREA)
        buf = np.frombuffer(frame.data, np.uint8)
        if buf.size == 0:
            return None
        img = cv2.imdecode(buf, _REDUCED[reduction])
    except cv2.error:
        return None
    if img is None or img.ndim != 3 or img.shape[2] != 3 or img.shape[0] == 0 or img.shape[1] == 0:
        return None
    return img


def decode_reduction_for(frame: images.Frame | None, params: dict) -> int:
    """The decode reduction of one frame, from the size in its own header (1 if unknown)."""
    size = frame_size(frame) if frame is not None else None
    return reduction_for_width(size[0], params) if size else reduction_for_width(0, params)


def _camera_info(read: dict | None) -> dict | None:
    return (read or {}).get("camera_info")


@stage(version=3, sections=("topics", "rig", "localize", "detect"))
def detect(read, log, cfg) -> dict:
    """Detect plants in every frame. Outputs ``frames`` (one row per frame with its status:
    ``ok``, ``undecodable`` or ``oversized``, see :data:`FRAME_STATUSES`) and ``detections``
    (boxes in full-resolution pixels). Each frame is decoded at the reduction its own header
    size calls for."""
    params = cfg["detect"]
    topic = cfg["topics"]["frames"]
    roles.require(log, cfg["topics"], "frames")
    detectors: dict[int, Detector] = {}
    frame_rows, det_rows = [], []
    total = log.topics()[topic].message_count
    frames = images.iter_frames(log, topic, check_stamps=True)
    watch = None      # a sim-only CNN meeting real photos: one warning line (detection.detectors.DomainWatch)
    for frame in tqdm(frames, total=total, unit="frame", desc="detect", leave=False, disable=not sys.stderr.isatty()):
        if frame.stamp_problem:   # counted in data_quality.frames.skipped and signal_checks
            frame_rows.append((frame.index, frame.stamp_ns, frame.log_time_ns, 0, 0, frame.stamp_problem, 0))
            continue
        size = frame_size(frame)
        if size is not None and is_oversized(size):
            frame_rows.append((frame.index, frame.stamp_ns, frame.log_time_ns, size[0], size[1], "oversized", 0))
            continue
        reduction = reduction_for_width(size[0], params) if size else 1
        img = decode_frame(frame, reduction)
        if img is None:
            frame_rows.append((frame.index, frame.stamp_ns, frame.log_time_ns, 0, 0, "undecodable", 0))
            continue
        if reduction not in detectors:
            to_ground = detector_ground(cfg, _camera_info(read), reduction)
            detectors[reduction] = make_detector(params, 1.0 / reduction, to_ground)
        try:
            boxes = detectors[reduction](img)
        except cv2.error:
            frame_rows.append((frame.index, frame.stamp_ns, frame.log_time_ns, 0, 0, "undecodable", 0))
            continue
        if params["detector"] == "cnn":
            if watch is None:
                from ..detection.detectors import DomainWatch
                watch = DomainWatch(detectors[reduction], f"log {log.path}")
            watch.see(img, len(boxes))
        h, w = img.shape[:2]
        frame_rows.append((frame.index, frame.stamp_ns, frame.log_time_ns, w * reduction, h * reduction, "ok", len(boxes)))
        for b in boxes:
            x0, y0, x1, y1 = (float(c) * reduction - 0.5 for c in b[:4])
            det_rows.append((frame.index, frame.stamp_ns, x0, y0, x1, y1, float(b[4])))
    if watch is not None:
        watch.finish()
    frames_df = pd.DataFrame(frame_rows, columns=["frame_index", "stamp_ns", "log_time_ns", "width_px",
                                                  "height_px", "status", "n_detections"])
    frames_df = frames_df.astype({"frame_index": "int64", "stamp_ns": "int64", "log_time_ns": "int64",
                                  "width_px": "int64", "height_px": "int64", "n_detections": "int64"})
    detections = pd.DataFrame(det_rows, columns=["frame_index", "stamp_ns", "x_min_px", "y_min_px",
                                                 "x_max_px", "y_max_px", "score"])
    detections = detections.astype({"frame_index": "int64", "stamp_ns": "int64"})
    return {"frames": frames_df, "detections": detections}
