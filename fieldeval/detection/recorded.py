"""``[detect].detector = "recorded"``: the robot's own boxes as the detect stage's tables.

Nothing is decoded or detected: each ``vision_msgs/msg/Detection2DArray`` of the
``detections`` role (:mod:`fieldeval.logs.detections`) is matched to the frame whose
``header.stamp`` it carries, and its boxes become that frame's detections, so that every
stage downstream replays the stack as it ran on the machine.

- Matching: the frame with the nearest capture stamp, within :data:`STAMP_TOLERANCE_NS`
  (1 ms). A detector copies its image's header, so the stamps are equal; the tolerance
  only absorbs a stamp that went through float seconds (about 0.2 us at 1.7e9 s) or was
  truncated to microseconds, and stays far below a frame period (33 ms at 30 fps), so a
  message never fits two frames. A message with no frame that close is ``unmatched``; a
  second message for a frame is a ``duplicate`` (the first, in log order, is kept); one for
  a frame that is skipped for its stamp (see the read stage's checks) is ``on_skipped_frames``.
- Frames: their full size comes from the JPEG / PNG header (:func:`fieldeval.logs.decode.frame_size`),
  never from the pixels. A frame without a detections message has status
  ``no_detections``: the machine's detector did not report on it (it ran slower than the
  camera, or dropped it), which is not the same as seeing no plant, so it is skipped like an
  undecodable frame (not used for detection scores or coverage) and counted in
  ``data_quality.frames.skipped``. A frame whose header gives no size is ``undecodable``.
- Boxes: ``x_min = cx - w/2`` ... in the message's pixels, taken to be the full-resolution
  frame's with pixel centres at integers (docs/conventions.md; the convention of
  image_geometry and of CameraInfo's K), so no shift is applied. A box whose centre lies
  outside the frame ([-0.5, W - 0.5] x [-0.5, H - 0.5]) cannot be of that frame: dropped and
  counted (``boxes_outside_image``), as are non-finite or negative-size ones (``invalid_boxes``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import pandas as pd

from ..logs.decode import frame_size
from ..logs.detections import describe, detections_topic, read_detections
from ..logs.images import Frame
from ..logs.reader import Log

#: Largest |message stamp - frame stamp| that still matches (module doc).
STAMP_TOLERANCE_NS = 1_000_000
NO_DETECTIONS = "no_detections"

FRAME_COLUMNS = ["frame_index", "stamp_ns", "log_time_ns", "width_px", "height_px", "status", "n_detections"]
DETECTION_COLUMNS = ["frame_index", "stamp_ns", "x_min_px", "y_min_px", "x_max_px", "y_max_px", "score"]


def match_to_frames(frame_stamps_ns: np.ndarray, msg_stamps_ns: np.ndarray,
                    tolerance_ns: int = STAMP_TOLERANCE_NS) -> np.ndarray:
    """Per message, the position in ``frame_stamps_ns`` of the frame with the nearest stamp
    if it is within ``tolerance_ns`` (the earlier frame on a tie), else -1."""
    frames = np.asarray(frame_stamps_ns, np.int64)
    msgs = np.asarray(msg_stamps_ns, np.int64)
    if not len(frames) or not len(msgs):
        return np.full(len(msgs), -1, np.int64)
    order = np.argsort(frames, kind="stable")
    ordered = frames[order]
    right = np.clip(np.searchsorted(ordered, msgs), 0, len(ordered) - 1)
    left = np.clip(right - 1, 0, len(ordered) - 1)
    d_left, d_right = np.abs(msgs - ordered[left]), np.abs(msgs - ordered[right])
    best = np.where(d_left <= d_right, left, right)
    return np.where(np.minimum(d_left, d_right) <= tolerance_ns, order[best], -1).astype(np.int64)


def _frame_rows(frames: Iterable[Frame]) -> pd.DataFrame:
    """Index, stamps, full size (from the header) and a provisional status of every frame."""
    rows = []
    for f in frames:
        size = frame_size(f) if not f.stamp_problem else None
        status = f.stamp_problem or ("" if size else "undecodable")
        rows.append((f.index, f.stamp_ns, f.log_time_ns, *(size or (0, 0)), status))
    return pd.DataFrame(rows, columns=FRAME_COLUMNS[:-1]).astype(
        {c: "int64" for c in FRAME_COLUMNS[:-2]} | {"status": "object"})


def recorded_tables(frames: pd.DataFrame, messages: pd.DataFrame, boxes: pd.DataFrame,
                    tolerance_ns: int = STAMP_TOLERANCE_NS) -> tuple[pd.DataFrame, pd.DataFrame, dict[str, int]]:
    """``(frames, detections, counts)``: the detect stage's tables from the frame rows of
    :func:`_frame_rows` (status "" = usable) and :func:`~fieldeval.logs.detections.read_detections`'
    messages and boxes (module doc)."""
    pos = match_to_frames(frames["stamp_ns"].to_numpy(), messages["stamp_ns"].to_numpy(), tolerance_ns)
    usable = (frames["status"] == "").to_numpy()
    matched = pos >= 0
    on_skipped = matched & ~usable[np.where(matched, pos, 0)]
    kept = matched & ~on_skipped
    first = kept & ~pd.Series(np.where(kept, pos, -1 - np.arange(len(pos)))).duplicated().to_numpy()
    frame_of_msg = pd.Series(pos[first], index=messages["msg_index"].to_numpy()[first])
    b = boxes[boxes["msg_index"].isin(frame_of_msg.index)]
    at = frame_of_msg.loc[b["msg_index"]].to_numpy()
    w, h = frames["width_px"].to_numpy()[at], frames["height_px"].to_numpy()[at]
    cx, cy = (b["x_min_px"] + b["x_max_px"]).to_numpy() / 2, (b["y_min_px"] + b["y_max_px"]).to_numpy() / 2
    inside = (cx >= -0.5) & (cx <= w - 0.5) & (cy >= -0.5) & (cy <= h - 0.5)
    b, at = b[inside], at[inside]
    det = pd.DataFrame({"frame_index": frames["frame_index"].to_numpy()[at], "stamp_ns": frames["stamp_ns"].to_numpy()[at],
                        **{c: b[c].to_numpy(float) for c in DETECTION_COLUMNS[2:]}}, columns=DETECTION_COLUMNS)
    det = det.astype({"frame_index": "int64", "stamp_ns": "int64"})
    det = det.sort_values("frame_index", kind="stable").reset_index(drop=True)
    status = frames["status"].to_numpy(object).copy()
    has_msg = np.zeros(len(frames), bool)
    has_msg[pos[first]] = True
    status[usable] = np.where(has_msg[usable], "ok", NO_DETECTIONS)
    n_det = np.bincount(at, minlength=len(frames)).astype(np.int64)
    out = frames.assign(status=status, n_detections=n_det)[FRAME_COLUMNS]
    counts = {"messages": int(len(messages)), "matched": int(first.sum()), "unmatched": int((~matched).sum()),
              "duplicate": int((kept & ~first).sum()), "on_skipped_frames": int(on_skipped.sum()),
              "frames_without_message": int((usable & ~has_msg).sum()), "boxes": int(len(det)),
              "boxes_outside_image": int((~inside).sum())}
    return out, det, counts


def recorded_detect(log: Log, topics: Mapping[str, Any], frames: Iterable[Frame]) -> dict[str, Any]:
    """The detect stage's outputs for ``[detect].detector = "recorded"``: ``frames``,
    ``detections`` and ``recorded`` (the topic, its vision_msgs layout, the stamp tolerance
    and the counts of :func:`recorded_tables`, which go to ``data_quality.recorded_detections``)."""
    topic, layout = detections_topic(log, topics)
    messages, boxes, n_invalid = read_detections(log, topic, layout)
    table, det, counts = recorded_tables(_frame_rows(frames), messages, boxes)
    summary = {"topic": topic, "layout": describe(layout), "stamp_tolerance_ns": STAMP_TOLERANCE_NS,
               **counts, "invalid_boxes": n_invalid}
    return {"frames": table, "detections": det, "recorded": summary}
