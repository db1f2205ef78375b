"""detect: plant boxes in pixels for every frame (Zhou et al. 2021, Eq 1-3).

The detectors live in :mod:`fieldeval.detection` (the classical ExG-Otsu one in
:mod:`fieldeval.detection.exg`, the improved one in :mod:`~fieldeval.detection.classical`, the
CNN in :mod:`~fieldeval.detection.detectors`); frames are sized and decoded by
:mod:`fieldeval.logs.decode`. The body that runs for each frame, here or in a frame worker
(:mod:`fieldeval.frames.detector`), picks the detector of ``[detect]``, gives it the camera
model, and converts its boxes (pixel edges of the image it was given) to the camera
model's convention, where pixel centres sit at integers, at full resolution:
``u = r * edge - 0.5`` for a decode reduction r. Frames that do not decode, or whose header
announces more pixels than :data:`~fieldeval.logs.decode.MAX_SIDE_PX` /
:data:`~fieldeval.logs.decode.MAX_PIXELS`, are skipped and counted in the ``frames`` table
(``status``), never fatal.
"""

from __future__ import annotations

import sys

import numpy as np
import pandas as pd
from tqdm import tqdm

from ..errors import FieldevalError
from ..frames.detector import FrameDetector
from ..logs import images, roles, signals
from ..sections import Pipeline
from .graph import Output, Record, Table, stage

FRAME_STATUSES = ("ok", "undecodable", "oversized", "no_detections") + tuple(signals.REASONS[1:])   # + unusable stamps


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


@stage(version=7, sections=("topics", "rig", "localize", "detect"), outputs=OUTPUTS)
def detect(camera: dict, log, cfg: Pipeline) -> dict:
    """Detect plants in every frame. Outputs ``frames`` (one row per frame with its status:
    ``ok``, ``undecodable``, ``oversized`` or why its capture stamp is unusable, see
    :data:`FRAME_STATUSES`), ``detections`` (boxes in full-resolution pixels) and
    ``signal_checks`` (:func:`stamp_checks`). Each frame is decoded at the reduction its own
    header size calls for. With frame workers (:func:`fieldeval.frames.workers.frame_workers`) frames are
    decoded and detected in worker processes, with the same result. ``detector = "recorded"``
    decodes and detects nothing: the log's own boxes (:mod:`fieldeval.detection.recorded`;
    frames without a detections message: status ``no_detections``), plus ``recorded``."""
    from ..frames.workers import detect_frames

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
