"""The per-frame body of the detect stage: size check, decode, detection, boxes in the camera
model's pixels (:class:`FrameDetector`), and the detector a pipeline names (:func:`make_detector`).

It imports neither pandas nor the log readers, so that a frame worker process
(:mod:`.workers`) starts in a fraction of a second; the detect stage
(:mod:`fieldeval.stages.detect`) runs the same object in its own process.
"""

from __future__ import annotations

import cv2
import numpy as np

from .. import geometry
from ..detection.exg import Detector, ToGround, exg_otsu_detector
from ..errors import FieldevalError
from ..logs.decode import decode_frame, frame_size, is_oversized, reduction_for_width
from ..sections import Detect, Pipeline


def camera_intrinsics(cfg: Pipeline, camera_info: dict | None) -> tuple[np.ndarray, int, int]:
    """K and image size: ``[rig].camera_matrix`` if given, else the log's CameraInfo."""
    rig = cfg.rig
    if rig.camera_matrix is not None:
        fx, fy, cx, cy = rig.camera_matrix
        w, h = rig.image_size_px or (int(2 * cx + 1), int(2 * cy + 1))
        return geometry.intrinsic_matrix(fx, fy, cx, cy), int(w), int(h)
    if not camera_info:
        raise FieldevalError("no camera intrinsics: the log has no CameraInfo message on the pipeline's "
                             "[topics].camera_info topic and the pipeline sets no [rig].camera_matrix")
    ci = camera_info
    return geometry.intrinsic_matrix(ci["fx"], ci["fy"], ci["cx"], ci["cy"]), int(ci["width"]), int(ci["height"])


def ground_model(cfg: Pipeline, camera_info: dict | None, reduction: int) -> ToGround:
    """:data:`ToGround` for images decoded at 1/``reduction`` of the camera's resolution:
    the pipeline's camera model (``[localize].camera_model``; intrinsics from
    ``[rig].camera_matrix`` or the log's CameraInfo, height and tilt from ``[rig]``)."""
    K, _, _ = camera_intrinsics(cfg, camera_info)
    rig, loc = cfg.rig, cfg.localize
    if loc.camera_model == "pixel_per_mm":
        if loc.pixels_per_mm is None:
            raise FieldevalError("[localize].camera_model = 'pixel_per_mm' needs [localize].pixels_per_mm")

        def to_ground(u, v):
            return geometry.pixel_per_mm_to_ground(np.asarray(u) * reduction - 0.5, np.asarray(v) * reduction - 0.5,
                                                   loc.pixels_per_mm, K[0, 2], K[1, 2])
        return to_ground
    R = geometry.camera_rotation(np.radians(rig.camera_tilt_deg))
    C = geometry.camera_centre(rig.camera_height_m)

    def to_ground(u, v):
        return geometry.pixel_to_ground(np.asarray(u) * reduction - 0.5, np.asarray(v) * reduction - 0.5, K, R, C)
    return to_ground


def detector_ground(cfg: Pipeline, camera_info: dict | None, reduction: int) -> ToGround | None:
    """The camera model for the classical detectors: ``exg-otsu`` needs it (no intrinsics is
    an error); ``exg-improved`` uses it where there are intrinsics (else its pixel sizes are
    taken as given); None for the others."""
    if cfg.detect.detector == "exg-otsu":
        return ground_model(cfg, camera_info, reduction)
    if cfg.detect.detector == "exg-improved" and (camera_info or cfg.rig.camera_matrix is not None):
        return ground_model(cfg, camera_info, reduction)
    return None


def make_detector(params: Detect, scale: float = 1.0, to_ground: ToGround | None = None) -> Detector:
    """The detector named by ``[detect].detector``; pixel thresholds are given at full
    resolution and scaled by ``scale`` (decode reduction). ``exg-otsu`` needs ``to_ground``
    (:func:`ground_model`, or :func:`fieldeval.detection.exg.flat_ground` for an image without a camera model);
    ``exg-improved`` converts its built-in sizes to the ground scale of ``to_ground`` if given."""
    if params.detector == "exg-otsu":
        if to_ground is None:
            raise FieldevalError("[detect].detector = 'exg-otsu' merges boxes by ground distance and needs a "
                                 "camera model (intrinsics from CameraInfo or [rig].camera_matrix)")
        return exg_otsu_detector(min_area_px=max(1, int(round(params.min_area_px * scale * scale))),
                                 min_exg=params.min_exg, min_contrast_exg=params.min_contrast_exg,
                                 max_vegetation_fraction=params.max_vegetation_fraction,
                                 merge_distance_m=params.merge_distance_m,
                                 merge_min_fill=params.merge_min_fill, to_ground=to_ground)
    if params.detector == "exg-improved":
        # with the camera model, the built-in sizes follow the ground scale (classical.params_from)
        from ..detection.classical import exg_improved_detector, ground_scaled_detector, params_from

        if to_ground is not None:
            return ground_scaled_detector(params.to_dict(), to_ground, scale)
        return exg_improved_detector(**params_from(params.to_dict(), scale))
    if params.detector == "cnn":
        # the network letterboxes whatever it is given: no pixel thresholds to scale
        from ..detection.detectors import pipeline_cnn

        return pipeline_cnn(params.to_dict())
    if params.detector == "recorded":
        raise FieldevalError("[detect].detector = 'recorded' replays a log's own boxes (role detections) in "
                             "fieldeval run; it is not a detector of images (use 'exg-otsu', 'exg-improved' or 'cnn')")
    raise FieldevalError(f"[detect].detector = {params.detector!r} is not built in this version "
                         "(available: 'exg-otsu', 'exg-improved', 'cnn', and 'recorded' in fieldeval run)")


#: Row of the ``frames`` table without ``n_detections``: index, stamps, size, status.
FrameRow = tuple[int, int, int, int, int, str]


class FrameDetector:
    """The per-frame body of the stage: size check, decode at the frame's own reduction,
    detection, boxes converted to full-resolution pixel-centre coordinates. The same object
    runs in the stage's process or in a frame worker (:mod:`.workers`)."""

    def __init__(self, cfg: Pipeline, camera_info: dict | None):
        self.cfg, self.camera_info = cfg, camera_info
        self.detectors: dict[int, Detector] = {}

    def __call__(self, frame) -> tuple[FrameRow, np.ndarray, np.ndarray | None]:
        """``(row, boxes (n, 5), image)``: the frame's row, its boxes (``x_min, y_min,
        x_max, y_max, score``) and the decoded image (None when it was skipped)."""
        none = np.zeros((0, 5))
        head = (frame.index, frame.stamp_ns, frame.log_time_ns)
        if frame.stamp_problem:   # counted in data_quality.frames.skipped and signal_checks
            return self.skipped(head, frame.stamp_problem), none, None
        size = frame_size(frame)
        if size is not None and is_oversized(size):
            return (*head, size[0], size[1], "oversized"), none, None
        reduction = reduction_for_width(size[0], self.cfg.detect) if size else 1
        img = decode_frame(frame, reduction)
        if img is None:
            return (*head, 0, 0, "undecodable"), none, None
        if reduction not in self.detectors:
            to_ground = detector_ground(self.cfg, self.camera_info, reduction)
            self.detectors[reduction] = make_detector(self.cfg.detect, 1.0 / reduction, to_ground)
        try:
            boxes = np.asarray(self.detectors[reduction](img), float).reshape(-1, 5)
        except cv2.error:
            return (*head, 0, 0, "undecodable"), none, None
        h, w = img.shape[:2]
        full = np.column_stack([boxes[:, :4] * reduction - 0.5, boxes[:, 4]])
        width, height = size or (w * reduction, h * reduction)   # the full-size header, not the reduced decode
        return (*head, width, height, "ok"), full, img

    @staticmethod
    def skipped(row: tuple, reason: str) -> FrameRow:
        """The row of a frame skipped for an unusable stamp: ``reason``, no size."""
        return (*row[:3], 0, 0, reason)

    def watched(self, frame) -> tuple[FrameRow, np.ndarray, bool | None]:
        """``(row, boxes, green)``: :meth:`__call__` with, for a sim-only CNN, ExG's verdict on
        whether the frame shows vegetation (:class:`~fieldeval.detection.detectors.DomainWatch`);
        None for other detectors and skipped frames."""
        row, boxes, img = self(frame)
        if img is None or not any(getattr(d, "domain", None) == "sim" for d in self.detectors.values()):
            return row, boxes, None
        from ..detection.detectors import has_vegetation

        return row, boxes, has_vegetation(img)
