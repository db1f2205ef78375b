"""Topic roles (docs/conventions.md): which topic of a log is which, and per-topic statistics.

The pipeline file's ``[topics]`` table binds roles to topics; :data:`DEFAULT_TOPICS` are
the defaults. The typed readers of the roles live in :mod:`.images` (frames), :mod:`.signals`
(the numeric roles and their checks) and :mod:`.ground_truth` (the ground-truth JSON).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from ..sections import DEFAULT_TOPICS, OPTIONAL_TOPICS, Binding
from .reader import Log

COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE = "sensor_msgs/msg/Image"
STRING = "std_msgs/msg/String"

_MULTIARRAYS = tuple(f"std_msgs/msg/{n}MultiArray" for n in ("UInt8", "Int8", "Byte", "Int16", "UInt16", "Int32",
                                                             "UInt32", "Int64", "UInt64"))

#: Message types each role accepts as a plain topic (the wheels, pressure and valves adapters
#: of :data:`fieldeval.logs.bindings.DEFAULT_ADAPTERS`; a binding table reaches more).
ROLE_TYPES: dict[str, tuple[str, ...]] = {
    "frames": (COMPRESSED_IMAGE, IMAGE),
    "camera_info": ("sensor_msgs/msg/CameraInfo",),
    "wheels": ("sensor_msgs/msg/JointState", "nav_msgs/msg/Odometry", "geometry_msgs/msg/TwistStamped",
               "sensor_msgs/msg/NavSatFix", "geometry_msgs/msg/PoseStamped"),
    "pressure": ("sensor_msgs/msg/FluidPressure",),
    "pump": ("std_msgs/msg/Float32", "std_msgs/msg/Float64"),
    "valves": ("fieldeval_msgs/msg/ValveCommand", *_MULTIARRAYS,
               *(f"std_msgs/msg/{n}" for n in ("UInt8", "UInt16", "UInt32", "UInt64", "Int32", "Int64"))),
    "gt_plants": (STRING,),
    "gt_boxes": (STRING,),
    "gt_pose": ("geometry_msgs/msg/PoseStamped",),
    "gt_stains": (STRING,),
}

#: Roles read only when the pipeline asks for them (default topics:
#: :data:`fieldeval.sections.OPTIONAL_TOPICS`); :func:`resolve_roles` and the read stage's
#: ``roles_found`` leave them out. ``detections``: the robot's own boxes, read by
#: ``[detect].detector = "recorded"`` (:mod:`.detections`).
OPTIONAL_ROLE_TYPES: dict[str, tuple[str, ...]] = {"detections": ("vision_msgs/msg/Detection2DArray",)}


def _topic_of(topics: Mapping[str, Any] | None, role: str) -> str:
    """The role's topic; of a binding table (``{"topic": ...}`` or ``{"topics": [...]}``) its first."""
    if role not in ROLE_TYPES and role not in OPTIONAL_ROLE_TYPES:
        raise FieldevalError(f"unknown role {role!r}; roles: {', '.join([*ROLE_TYPES, *OPTIONAL_ROLE_TYPES])}")
    value = (topics or {}).get(role) or DEFAULT_TOPICS.get(role) or OPTIONAL_TOPICS[role]
    if isinstance(value, str):
        return value
    if isinstance(value, Binding):
        return value.all_topics[0]
    return value.get("topic") or list(value.get("topics") or [DEFAULT_TOPICS[role]])[0]


def resolve_roles(log: Log, topics: Mapping[str, str] | None = None) -> dict[str, str | None]:
    """role -> its topic if the log has that topic, else None (every role of ROLE_TYPES;
    ``topics`` overrides DEFAULT_TOPICS role by role)."""
    known = log.topics()
    return {role: (t if (t := _topic_of(topics, role)) in known else None) for role in ROLE_TYPES}


def role_problem(log: Log, topics: Mapping[str, str] | None, role: str) -> str | None:
    """Why ``role`` cannot be read from ``log`` (missing topic, wrong type), or None."""
    topic = _topic_of(topics, role)
    known = log.topics()
    if topic not in known:
        listing = ", ".join(f"{t} ({i.msgtype})" for t, i in known.items()) or "(none)"
        return (f"log {log.path} has no topic {topic!r} for role {role!r} "
                f"(pipeline [topics].{role}); topics in the log: {listing}")
    value = (topics or {}).get(role)
    if value is not None and not isinstance(value, str):      # a binding table: checked as a whole
        from .bindings import binding_problem

        return binding_problem(log, value, role)
    msgtype = known[topic].msgtype
    types = ROLE_TYPES.get(role) or OPTIONAL_ROLE_TYPES[role]
    if msgtype not in types:
        return (f"log {log.path}: topic {topic!r} for role {role!r} (pipeline [topics].{role}) "
                f"carries {msgtype}; role {role!r} reads {' or '.join(types)}"
                + ("; other types take a binding table with field and unit (docs/conventions.md)"
                   if role in ("wheels", "pressure", "valves") else ""))
    return None


def require(log: Log, topics: Mapping[str, str] | None, role_name: str) -> str:
    """The topic bound to ``role_name`` by ``topics`` (the pipeline's ``[topics]`` table,
    role -> topic; roles it does not name use DEFAULT_TOPICS); FieldevalError if the log
    lacks that topic or its type is not one the role reads."""
    problem = role_problem(log, topics, role_name)
    if problem:
        raise FieldevalError(problem)
    return _topic_of(topics, role_name)


def checked_topic(log: Log, topic: str | None, role: str) -> str:
    """``topic`` (default: the role's default topic) after :func:`require` checked it for ``role``."""
    return require(log, None if topic is None else {role: topic}, role)


def topic_stats(log: Log, topics: list[str] | None = None) -> pd.DataFrame:
    """Per topic, from the log times of its messages (:meth:`Log.log_times`, payloads not read): count,
    first_ns, last_ns (nullable Int64: <NA> for a topic without messages), rate_hz
    (1 / median period), gaps (periods longer than 3x the median), longest_gap_s (longest
    period; NaN with fewer than two messages). Rows in topic-name order (or as given)."""
    known = log.topics()
    names = sorted(known) if topics is None else list(topics)
    times = log.log_times(names)
    rows = []
    for topic in names:
        ts = times[topic]
        d = np.diff(ts)
        med = float(np.median(d)) if d.size else float("nan")
        rate = 1e9 / med if d.size and med > 0 else float("nan")
        gaps = int(np.count_nonzero(d > 3 * med)) if d.size and med > 0 else 0
        rows.append({"topic": topic, "msgtype": known[topic].msgtype, "count": int(ts.size),
                     "first_ns": int(ts[0]) if ts.size else pd.NA, "last_ns": int(ts[-1]) if ts.size else pd.NA,
                     "rate_hz": rate, "gaps": gaps,
                     "longest_gap_s": float(d.max()) / 1e9 if d.size else float("nan")})
    cols = ["topic", "msgtype", "count", "first_ns", "last_ns", "rate_hz", "gaps", "longest_gap_s"]
    df = pd.DataFrame(rows, columns=cols)
    return df.astype({"count": np.int64, "first_ns": "Int64", "last_ns": "Int64",
                      "rate_hz": np.float64, "gaps": np.int64, "longest_gap_s": np.float64})
