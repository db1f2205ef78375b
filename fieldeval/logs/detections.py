"""The robot's own detections (role ``detections``): ``vision_msgs/msg/Detection2DArray`` boxes in pixels.

Two layouts of vision_msgs are read, told apart by the message definition the log itself
carries (MCAP schema, bag connection record; :func:`fieldeval.logs.bindings.topic_msgdefs`),
so nothing needs to be installed:

- 4.x (ROS 2 Humble and later): ``BoundingBox2D.center`` is ``vision_msgs/Pose2D``
  ``{position: Point2D {x, y}, theta}``, a result is ``ObjectHypothesisWithPose``
  ``{hypothesis: {class_id, score}, pose}``;
- 3.x and older (Foxy, Noetic): ``center`` is ``geometry_msgs/Pose2D {x, y, theta}``, a result
  is ``{id, score, pose}``.

A box is its centre and size in pixels; a rotated one (``theta`` != 0) becomes the
axis-aligned hull of its corners. Its score is the best hypothesis' score, 1.0 when the
detection has no result. The sample time of a message is ``header.stamp``; an array whose
stamp is zero takes its first detection's ``header.stamp`` (some publishers stamp only those).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import pandas as pd
from rosbags.typesys.base import Nodetype

from ..errors import FieldevalError
from .bindings import FieldPath, MsgDefs, check_field_path, format_field_path, get_field, topic_msgdefs
from .fields import stamp_ns, where_in_log
from .reader import Log
from .roles import require

DETECTION2D_ARRAY = "vision_msgs/msg/Detection2DArray"
DETECTION2D = "vision_msgs/msg/Detection2D"
HYPOTHESIS = "vision_msgs/msg/ObjectHypothesisWithPose"

#: Columns of :func:`read_detections`' tables.
MESSAGE_COLUMNS = ["msg_index", "log_time_ns", "stamp_ns", "n_boxes"]
BOX_COLUMNS = ["msg_index", "x_min_px", "y_min_px", "x_max_px", "y_max_px", "score"]
_SEQUENCES = (Nodetype.SEQUENCE, Nodetype.ARRAY)


@dataclass(frozen=True)
class Layout:
    """Where a Detection2D keeps its box and a result its score (paths from the Detection2D,
    resp. the hypothesis), and which vision_msgs layout that is."""

    name: str                        # "vision_msgs 4.x" or "vision_msgs 3.x"
    center_x: FieldPath
    center_y: FieldPath
    theta: FieldPath | None
    size_x: FieldPath
    size_y: FieldPath
    score: FieldPath | None          # in one element of Detection2D.results; None: no results field
    stamped: bool                    # Detection2D has a header of its own


def _first(defs: MsgDefs, candidates: tuple[FieldPath, ...]) -> FieldPath | None:
    for path in candidates:
        try:
            return check_field_path(defs, path)[0]
        except FieldevalError:
            continue
    return None


def _centre(det: MsgDefs) -> tuple[str, FieldPath, FieldPath] | None:
    """(layout name, centre x path, centre y path) of a Detection2D definition, or None."""
    for name, prefix in (("vision_msgs 4.x", ("bbox", "center", "position")), ("vision_msgs 3.x", ("bbox", "center"))):
        x, y = _first(det, ((*prefix, "x"),)), _first(det, ((*prefix, "y"),))
        if x and y:
            return name, x, y
    return None


def detections_layout(log: Log, topic: str) -> Layout:
    """The layout of ``topic``'s Detection2DArray, from the log's own definition of it;
    FieldevalError (one line naming log, topic, field and what was expected) where the
    definition lacks what a box needs."""
    defs = topic_msgdefs(log, topic)
    at = f"log {log.path}: topic {topic} ({defs.root}) for role 'detections'"
    try:
        check_field_path(defs, ("header", "stamp"))
        _, leaf = check_field_path(defs, ("detections",))
    except FieldevalError as exc:
        raise FieldevalError(f"{at}: {exc}; expected header.stamp and detections (Detection2D[])") from None
    if leaf[0] not in _SEQUENCES or leaf[1][0][0] != Nodetype.NAME:
        raise FieldevalError(f"{at}, field 'detections': expected a sequence of vision_msgs/msg/Detection2D")
    det = MsgDefs(leaf[1][0][1], defs.fields)
    centre = _centre(det)
    if centre is None:
        raise FieldevalError(f"{at}, field 'detections[].bbox.center': {det.root} has neither center.position.x/y "
                             "(vision_msgs 4.x) nor center.x/y (3.x); expected a BoundingBox2D centre in pixels")
    sizes = _first(det, (("bbox", "size_x"),)), _first(det, (("bbox", "size_y"),))
    if not all(sizes):
        raise FieldevalError(f"{at}, field 'detections[].bbox.size_x': {det.root} has no bbox.size_x / size_y; "
                             "expected a BoundingBox2D size in pixels")
    theta = _first(det, (("bbox", "center", "theta"),))
    score = None
    results = _first(det, (("results",),))
    if results is not None:
        _, res_leaf = check_field_path(det, results)
        if res_leaf[0] in _SEQUENCES and res_leaf[1][0][0] == Nodetype.NAME:
            score = _first(MsgDefs(res_leaf[1][0][1], defs.fields), (("hypothesis", "score"), ("score",)))
        if score is None:
            raise FieldevalError(f"{at}, field 'detections[].results': no hypothesis.score (4.x) or score (3.x); "
                                 "expected ObjectHypothesisWithPose[]")
    return Layout(*centre, theta, sizes[0], sizes[1], score, _first(det, (("header", "stamp"),)) is not None)


def detections_topic(log: Log, topics: Mapping[str, Any] | None) -> tuple[str, Layout]:
    """The ``detections`` role's topic (pipeline ``[topics].detections``, default
    ``/camera/detections``) and its layout, checked before any stage runs: a missing topic,
    another type or a definition without boxes is one FieldevalError line."""
    try:
        topic = require(log, topics, "detections")
    except FieldevalError as exc:
        raise FieldevalError(f"{exc}; [detect].detector = 'recorded' replays the robot's own boxes from it") from None
    return topic, detections_layout(log, topic)


def _boxes(msg: Any, layout: Layout) -> list[tuple[float, float, float, float, float]]:
    out = []
    for det in msg.detections:
        cx, cy = float(get_field(det, layout.center_x)), float(get_field(det, layout.center_y))
        sx, sy = float(get_field(det, layout.size_x)), float(get_field(det, layout.size_y))
        th = float(get_field(det, layout.theta)) if layout.theta else 0.0
        c, s = abs(math.cos(th)), abs(math.sin(th))
        hw, hh = (sx * c + sy * s) / 2.0, (sx * s + sy * c) / 2.0     # hull of the rotated box
        scores = [float(get_field(h, layout.score)) for h in get_field(det, ("results",))] if layout.score else []
        out.append((cx - hw, cy - hh, cx + hw, cy + hh, max(scores) if scores else 1.0))
    return out


def _stamp(msg: Any, layout: Layout) -> int:
    t = stamp_ns(msg.header)
    if t == 0 and layout.stamped and len(msg.detections):
        t = stamp_ns(msg.detections[0].header)
    return t


def read_detections(log: Log, topic: str, layout: Layout) -> tuple[pd.DataFrame, pd.DataFrame, int]:
    """``(messages, boxes, n_invalid)`` of ``topic`` in log order: ``messages`` = msg_index,
    log_time_ns, stamp_ns, n_boxes; ``boxes`` = msg_index, x_min_px, y_min_px, x_max_px,
    y_max_px, score (pixels as the message gives them). Boxes with a non-finite value or a
    negative size are dropped and counted (``n_invalid``). A message that does not decode as
    the layout says is one FieldevalError line naming the topic and its log time."""
    msgs: list[tuple[int, int, int, int]] = []
    boxes: list[tuple] = []
    n_invalid = 0
    for i, (_, t, payload) in enumerate(log.raw_messages([topic])):
        msg = log.decode(topic, payload, t)
        try:
            stamp, got = _stamp(msg, layout), _boxes(msg, layout)
        except (AttributeError, TypeError, ValueError, IndexError, KeyError, OverflowError) as exc:
            raise FieldevalError(f"{where_in_log(log, topic, t)}: unusable {DETECTION2D_ARRAY} message as "
                                 f"{layout.name} ({type(exc).__name__}: {exc})") from None
        good = [b for b in got if all(math.isfinite(v) for v in b) and b[2] >= b[0] and b[3] >= b[1]]
        n_invalid += len(got) - len(good)
        msgs.append((i, t, stamp, len(good)))
        boxes += [(i, *b) for b in good]
    m = pd.DataFrame(msgs, columns=MESSAGE_COLUMNS).astype(dict.fromkeys(MESSAGE_COLUMNS, "int64"))
    b = pd.DataFrame(boxes, columns=BOX_COLUMNS).astype({"msg_index": "int64", **dict.fromkeys(BOX_COLUMNS[1:], "float64")})
    return m, b, n_invalid


def describe(layout: Layout) -> str:
    """One line: the layout and the fields a box is read from."""
    fields = [layout.center_x, layout.center_y, layout.size_x, layout.size_y] + ([layout.score] if layout.score else [])
    return f"{layout.name}: " + ", ".join(format_field_path(f) for f in fields)
