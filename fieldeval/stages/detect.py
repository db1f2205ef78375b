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
from .graph import Output, Record, Table, stage

FRAME_STATUSES = ("ok", "undecodable", "oversized", "no_detections") + tuple(signals.REASONS[1:])   # + unusable stamps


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
    if params.detector == "recorded":
        raise FieldevalError("[detect].detector = 'recorded' replays a log's own boxes (role detections) in "
                             "fieldeval run; it is not a detector of images (use 'exg-otsu', 'exg-improved' or 'cnn')")
    raise FieldevalError(f"[detect].detector = {params.detector!r} is not built in this version "
                         "(available: 'exg-otsu', 'exg-improved', 'cnn', and 'recorded' in fieldeval run)")


#: What the stage returns (checked by the runner: fieldeval.stages.graph.Table).
OUTPUTS: dict[str, Output] = {
    "detections": Table({"frame_index": "int64", "stamp_ns": "int64", "x_min_px": "float64",
                         "y_min_px": "float64", "x_max_px": "float64", "y_max_px": "float64",
                         "score": "float64"}),
    "frames": Table({"frame_index": "int64", "stamp_ns": "int64", "log_time_ns": "int64", "width_px": "int64",
                     "height_px": "int64", "status": "str", "n_detections": "int64"}),
    "recorded": Record(optional=True),   # detector = "recorded": topic, layout, match counts (detection.recorded)
    "signal_checks": Record(),           # {frames topic: {reason: frames}} of unusable capture stamps
}


def stamp_checks(topic: str, frames: pd.DataFrame) -> dict:
    """``{topic: {reason: count}}`` of the frames skipped for an unusable capture stamp (the
    read stage's ``signal_checks`` for the other signals); empty when there are none."""
    counts = frames["status"][frames["status"].isin(signals.REASONS[1:])].value_counts()
    return {topic: {str(r): int(n) for r, n in sorted(counts.items())}} if len(counts) else {}


#: Row of the ``frames`` table without ``n_detections``: index, stamps, size, status.
FrameRow = tuple[int, int, int, int, int, str]


class FrameDetector:
    """The per-frame body of the stage: size check, decode at the frame's own reduction,
    detection, boxes converted to full-resolution pixel-centre coordinates. The same object
    runs in the stage's process or in a frame worker (:mod:`.detect_workers`)."""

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


@stage(version=7, sections=("topics", "rig", "localize", "detect"), outputs=OUTPUTS)
def detect(camera: dict, log, cfg: Pipeline) -> dict:
    """Detect plants in every frame. Outputs ``frames`` (one row per frame with its status:
    ``ok``, ``undecodable``, ``oversized`` or why its capture stamp is unusable, see
    :data:`FRAME_STATUSES`), ``detections`` (boxes in full-resolution pixels) and
    ``signal_checks`` (:func:`stamp_checks`). Each frame is decoded at the reduction its own
    header size calls for. With frame workers (:func:`.detect_workers.frame_workers`) frames are
    decoded and detected in worker processes, with the same result. ``detector = "recorded"``
    decodes and detects nothing: the log's own boxes (:mod:`fieldeval.detection.recorded`;
    frames without a detections message: status ``no_detections``), plus ``recorded``."""
    from .detect_workers import detect_frames

    topic = cfg.topics.frames
    roles.require(log, cfg.topics.to_dict(), "frames")
    if cfg.detect.detector == "recorded":
        from ..detection.recorded import recorded_detect

        out = recorded_detect(log, cfg.topics.to_dict(), images.iter_frames(log, topic, check_stamps=True))
        if cfg.rig.camera_matrix is None:
            check_frame_size(log, cfg.topics.camera_info, topic, camera.get("camera_info"), out["frames"])
        return {**out, "signal_checks": stamp_checks(topic, out["frames"])}
    total = log.topics()[topic].message_count
    # one pass over the frames: their stamps are checked afterwards, and a frame whose stamp is
    # unusable is then skipped (its boxes dropped) as if it had been skipped before detection
    results = list(tqdm(detect_frames(images.iter_frames(log, topic), FrameDetector(cfg, camera.get("camera_info"))),
                        total=total, unit="frame", desc="detect", leave=False, disable=not sys.stderr.isatty()))
    problems = images.stamp_problems(log, topic, np.array([row[1] for row, _, _ in results], np.int64))
    for k, reason in problems.items():   # counted in data_quality.frames.skipped and signal_checks
        results[k] = (FrameDetector.skipped(results[k][0], reason), np.zeros((0, 5)), None)
    watch = None      # a sim-only CNN meeting real photos: one warning line (detection.detectors.DomainWatch)
    if cfg.detect.detector == "cnn" and cfg.detect.model:
        from ..detection.detectors import DomainWatch
        watch = DomainWatch.of_model(cfg.detect.model, f"log {log.path}")
    frame_rows = []
    for row, boxes, green in results:
        frame_rows.append((*row, len(boxes)))
        if watch is not None and green is not None:
            watch.count(green, len(boxes))
    if watch is not None:
        watch.finish()
    frames_df = pd.DataFrame(frame_rows, columns=["frame_index", "stamp_ns", "log_time_ns", "width_px",
                                                  "height_px", "status", "n_detections"])
    frames_df = frames_df.astype({"frame_index": "int64", "stamp_ns": "int64", "log_time_ns": "int64",
                                  "width_px": "int64", "height_px": "int64", "n_detections": "int64"})
    n_boxes = frames_df["n_detections"].to_numpy()
    boxes = np.concatenate([np.zeros((0, 5))] + [b for _, b, _ in results]).astype(np.float64).reshape(-1, 5)
    detections = pd.DataFrame({"frame_index": np.repeat(frames_df["frame_index"].to_numpy(), n_boxes),
                               "stamp_ns": np.repeat(frames_df["stamp_ns"].to_numpy(), n_boxes),
                               **{c: boxes[:, k] for k, c in enumerate(["x_min_px", "y_min_px", "x_max_px",
                                                                        "y_max_px", "score"])}})
    if cfg.rig.camera_matrix is None:
        check_frame_size(log, cfg.topics.camera_info, topic, camera.get("camera_info"), frames_df)
    return {"frames": frames_df, "detections": detections, "signal_checks": stamp_checks(topic, frames_df)}


def check_frame_size(log, info_topic: str, topic: str, camera_info: dict | None, frames: pd.DataFrame) -> None:
    """The camera's frames (the size most decoded frames have, from their full-size headers)
    must be the size the CameraInfo intrinsics are for; else FieldevalError naming both."""
    ok = frames[frames["status"] == "ok"]
    if not camera_info or ok.empty:
        return
    sizes = ok.groupby(["width_px", "height_px"]).size()
    (w, h), n = sizes.idxmax(), int(sizes.max())
    if (w, h) != (camera_info["width"], camera_info["height"]):
        raise FieldevalError(f"log {log.path}: topic {info_topic}: CameraInfo is for {camera_info['width']}x"
                             f"{camera_info['height']} px but the frames on {topic} are {w}x{h} px ({n} of {len(ok)} "
                             "decoded frames); the intrinsics must be for the frames' size: fix the CameraInfo, or set "
                             "[rig].camera_matrix and [rig].image_size_px in the pipeline")
