"""detect: plant boxes in pixels for every frame (Zhou et al. 2021, Eq 1-3).

The detectors live in :mod:`fieldeval.detection` (the classical ExG-Otsu one in
:mod:`fieldeval.detection.exg`, the improved one in :mod:`~fieldeval.detection.classical`, the
CNN in :mod:`~fieldeval.detection.detectors`); frames are sized and decoded by
:mod:`fieldeval.logs.decode`. This stage picks the detector of ``[detect]``, gives it the
camera model, and converts its boxes (pixel edges of the image it was given) to the camera
model's convention, where pixel centres sit at integers, at full resolution:
``u = r * edge - 0.5`` for a decode reduction r. Frames that do not decode, or whose header
announces more pixels than :data:`~fieldeval.logs.decode.MAX_SIDE_PX` /
:data:`~fieldeval.logs.decode.MAX_PIXELS`, are skipped and counted in the ``frames`` table
(``status``), never fatal.
"""

from __future__ import annotations

import sys

import cv2
import numpy as np
import pandas as pd
from tqdm import tqdm

from .. import geometry
from ..detection.exg import Detector, ToGround, exg_otsu_detector
from ..errors import FieldevalError
from ..logs import images, roles, signals
from ..logs.decode import decode_frame, frame_size, is_oversized, reduction_for_width
from ..sections import Detect, Pipeline
from .graph import Output, Table, stage

FRAME_STATUSES = ("ok", "undecodable", "oversized") + tuple(signals.REASONS[1:])   # + unusable stamps


def ground_model(cfg: Pipeline, camera_info: dict | None, reduction: int) -> ToGround:
    """:data:`ToGround` for images decoded at 1/``reduction`` of the camera's resolution:
    the pipeline's camera model (``[localize].camera_model``; intrinsics from
    ``[rig].camera_matrix`` or the log's CameraInfo, height and tilt from ``[rig]``)."""
    from .localize import camera_intrinsics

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
    raise FieldevalError(f"[detect].detector = {params.detector!r} is not built in this version "
                         "(available: 'exg-otsu', 'exg-improved', 'cnn')")


def _camera_info(read: dict | None) -> dict | None:
    return (read or {}).get("camera_info")


#: What the stage returns (checked by the runner: fieldeval.stages.graph.Table).
OUTPUTS: dict[str, Output] = {
    "detections": Table({"frame_index": "int64", "stamp_ns": "int64", "x_min_px": "float64",
                         "y_min_px": "float64", "x_max_px": "float64", "y_max_px": "float64",
                         "score": "float64"}),
    "frames": Table({"frame_index": "int64", "stamp_ns": "int64", "log_time_ns": "int64", "width_px": "int64",
                     "height_px": "int64", "status": "str", "n_detections": "int64"}),
}


@stage(version=3, sections=("topics", "rig", "localize", "detect"), outputs=OUTPUTS)
def detect(read, log, cfg: Pipeline) -> dict:
    """Detect plants in every frame. Outputs ``frames`` (one row per frame with its status:
    ``ok``, ``undecodable`` or ``oversized``, see :data:`FRAME_STATUSES`) and ``detections``
    (boxes in full-resolution pixels). Each frame is decoded at the reduction its own header
    size calls for."""
    params = cfg.detect
    topic = cfg.topics.frames
    roles.require(log, cfg.topics.to_dict(), "frames")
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
        if params.detector == "cnn":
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
