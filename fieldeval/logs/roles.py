"""Topic roles (docs/conventions.md): which topic is which, and typed tables out of them.

The pipeline file's ``[topics]`` table binds roles to topics; :data:`DEFAULT_TOPICS` are
the defaults. Readers return plain data whatever the backend decoded (mcap_ros2 gives
``bytes`` and lists, rosbags numpy arrays and ROS 1 field names such as ``K``): frames as
:class:`Frame`, small roles as ``pandas.DataFrame`` in log order with strictly increasing
sample times (``header.stamp`` when the type has a header, else the log time; see the signal
checks below). Ground-truth JSON is validated against ``schemas/ground_truth_*.schema.json``.

Signal checks (DESIGN.md, "Trust at the edges"): the numeric readers drop samples that
cannot be a measurement and count them per topic and reason in an optional ``checks``
dict (``{topic: {reason: count}}``): a non-finite or implausible value (``non_finite``,
``out_of_range``), a stamp far outside the log's span (``stamp_outside_log``: more than
:data:`STAMP_TOLERANCE_S` before its first or after its last log time), and stamps that do
not increase in log order. For the last, the longest strictly increasing run of stamps is
kept (the earliest one on ties), so a single stamp that jumps ahead loses only itself and
after a jump back the samples earlier than the last kept stamp go (``stamp_went_back``,
``stamp_repeated``, ``stamp_jumped_ahead``). Where dropping cannot save the signal (no
sample left, fewer than two wheel samples) the reader stops with one line naming the log,
topic, time and what was expected.
"""

from __future__ import annotations

import json
import math
import struct
from array import array
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np
import pandas as pd

from ..errors import FieldevalError
from ..inputs import read_input_text
from .msgdefs import schemas_dir
from .reader import Log, iso_ns

DEFAULT_TOPICS: dict[str, str] = {
    "frames": "/camera/image/compressed",
    "camera_info": "/camera/camera_info",
    "wheels": "/wheel/joint_states",
    "pressure": "/boom/pressure",
    "pump": "/pump/command",
    "valves": "/valves/command",
    "gt_plants": "/ground_truth/plants",
    "gt_boxes": "/ground_truth/boxes",
    "gt_pose": "/ground_truth/boom_pose",
    "gt_stains": "/ground_truth/stains",
}

COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE = "sensor_msgs/msg/Image"
STRING = "std_msgs/msg/String"

#: Message types each role accepts.
ROLE_TYPES: dict[str, tuple[str, ...]] = {
    "frames": (COMPRESSED_IMAGE, IMAGE),
    "camera_info": ("sensor_msgs/msg/CameraInfo",),
    "wheels": ("sensor_msgs/msg/JointState",),
    "pressure": ("sensor_msgs/msg/FluidPressure",),
    "pump": ("std_msgs/msg/Float32", "std_msgs/msg/Float64"),
    "valves": ("fieldeval_msgs/msg/ValveCommand",),
    "gt_plants": (STRING,),
    "gt_boxes": (STRING,),
    "gt_pose": ("geometry_msgs/msg/PoseStamped",),
    "gt_stains": (STRING,),
}

#: A sample stamp further than this outside [first log time, last log time] is not a
#: sample time of this log (epoch 0, a clock a year ahead): the sample is dropped.
STAMP_TOLERANCE_S = 10.0
#: Plausible boom pressure (Pa, gauge): down to a full vacuum, up to 10 MPa.
PRESSURE_RANGE_PA = (-101_325.0, 10.0e6)
#: Pump command on Nasir's 0..255 PWM scale (docs/conventions.md).
PWM_RANGE = (0.0, 255.0)

#: ``{topic: {reason: count}}`` of dropped samples.
SignalChecks = dict[str, dict[str, int]]

GT_SCHEMAS = {
    "gt_plants": ("fieldeval/ground_truth_plants/1", "ground_truth_plants.schema.json"),
    "gt_boxes": ("fieldeval/ground_truth_boxes/1", "ground_truth_boxes.schema.json"),
    "gt_stains": ("fieldeval/ground_truth_stains/1", "ground_truth_stains.schema.json"),
}


# --------------------------------------------------------------------------------------
# role binding


def _topic_of(topics: Mapping[str, str] | None, role: str) -> str:
    if role not in ROLE_TYPES:
        raise FieldevalError(f"unknown role {role!r}; roles: {', '.join(ROLE_TYPES)}")
    return (topics or {}).get(role) or DEFAULT_TOPICS[role]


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
    msgtype = known[topic].msgtype
    if msgtype not in ROLE_TYPES[role]:
        return (f"log {log.path}: topic {topic!r} for role {role!r} (pipeline [topics].{role}) "
                f"carries {msgtype}; role {role!r} reads {' or '.join(ROLE_TYPES[role])}")
    return None


def require(log: Log, topics: Mapping[str, str] | None, role_name: str) -> str:
    """The topic bound to ``role_name`` by ``topics`` (the pipeline's ``[topics]`` table,
    role -> topic; roles it does not name use DEFAULT_TOPICS); FieldevalError if the log
    lacks that topic or its type is not one the role reads."""
    problem = role_problem(log, topics, role_name)
    if problem:
        raise FieldevalError(problem)
    return _topic_of(topics, role_name)


def _checked(log: Log, topic: str | None, role: str) -> str:
    return require(log, None if topic is None else {role: topic}, role)


# --------------------------------------------------------------------------------------
# frames


@dataclass(frozen=True, slots=True)
class Frame:
    index: int              # 0-based, log order
    stamp_ns: int           # header.stamp (capture time)
    log_time_ns: int
    encoding: str           # "jpeg" / "png" (CompressedImage) or the Image encoding ("rgb8", ...)
    data: Any               # bytes (compressed) or a read-only HxWx3 BGR uint8 array (Image)
    stamp_problem: str | None = None   # iter_frames(check_stamps=True): why the stamp is unusable


_LE_HDR, _BE_HDR = struct.Struct("<iII"), struct.Struct(">iII")
_LE_U32, _BE_U32 = struct.Struct("<I"), struct.Struct(">I")
_LE_U32X2, _BE_U32X2 = struct.Struct("<II"), struct.Struct(">II")
_R1_HDR = struct.Struct("<IIII")      # seq, sec, nsec, frame_id length


class _NotPlainCdr(Exception):
    """An encapsulation this fast parser does not handle (XCDR2, ...)."""


def _align4(o: int) -> int:
    return 4 + ((o - 4 + 3) & ~3)     # CDR alignment counts from after the 4-byte header


def _cdr_str(buf, o: int, u32) -> tuple[str, int]:
    o = _align4(o)
    (n,) = u32.unpack_from(buf, o)
    o += 4
    if o + n > len(buf):
        raise ValueError("string runs past the end of the message")
    s = bytes(buf[o:o + n]).rstrip(b"\x00").decode("utf-8")
    return s, o + n


def _cdr_bytes(buf, o: int, u32) -> memoryview:
    o = _align4(o)
    (n,) = u32.unpack_from(buf, o)
    o += 4
    if o + n > len(buf):
        raise ValueError(f"uint8[] of {n} bytes runs past the end of the message")
    return memoryview(buf)[o:o + n]


def _cdr_kind(buf):
    if len(buf) < 4 or buf[0] != 0 or buf[1] > 1:
        raise _NotPlainCdr
    return (_LE_HDR, _LE_U32, _LE_U32X2) if buf[1] == 1 else (_BE_HDR, _BE_U32, _BE_U32X2)


def parse_compressed_image(buf, serialization: str) -> tuple[int, str, memoryview]:
    """(stamp_ns, format, data) from a serialized sensor_msgs CompressedImage, no copy."""
    if serialization == "ros1":
        _, sec, nsec, n = _R1_HDR.unpack_from(buf, 0)
        o = 16 + n
        (n,) = _LE_U32.unpack_from(buf, o)
        fmt = bytes(buf[o + 4:o + 4 + n]).decode("utf-8")
        o += 4 + n
        (n,) = _LE_U32.unpack_from(buf, o)
        if o + 4 + n > len(buf):
            raise ValueError(f"uint8[] of {n} bytes runs past the end of the message")
        return sec * 1_000_000_000 + nsec, fmt, memoryview(buf)[o + 4:o + 4 + n]
    hdr, u32, _ = _cdr_kind(buf)
    sec, nsec, n = hdr.unpack_from(buf, 4)
    fmt, o = _cdr_str(buf, 16 + n, u32)
    return sec * 1_000_000_000 + nsec, fmt, _cdr_bytes(buf, o, u32)


def parse_image(buf, serialization: str) -> tuple[int, int, int, str, int, int, memoryview]:
    """(stamp_ns, height, width, encoding, is_bigendian, step, data) of a serialized
    sensor_msgs Image, no copy."""
    if serialization == "ros1":
        _, sec, nsec, n = _R1_HDR.unpack_from(buf, 0)
        o = 16 + n
        h, w, n = struct.unpack_from("<III", buf, o)
        o += 12
        enc = bytes(buf[o:o + n]).decode("utf-8")
        o += n
        big, step, n = struct.unpack_from("<BII", buf, o)
        o += 9
        if o + n > len(buf):
            raise ValueError(f"uint8[] of {n} bytes runs past the end of the message")
        return sec * 1_000_000_000 + nsec, h, w, enc, big, step, memoryview(buf)[o:o + n]
    hdr, u32, u32x2 = _cdr_kind(buf)
    sec, nsec, n = hdr.unpack_from(buf, 4)
    o = _align4(16 + n)
    h, w = u32x2.unpack_from(buf, o)
    enc, o = _cdr_str(buf, o + 8, u32)
    big = buf[o]
    o = _align4(o + 1)
    (step,) = u32.unpack_from(buf, o)
    return sec * 1_000_000_000 + nsec, h, w, enc, big, step, _cdr_bytes(buf, o + 4, u32)


def compressed_encoding(fmt: str) -> str:
    """'jpeg' / 'png' from a CompressedImage format ('jpeg', 'rgb8; jpeg compressed bgr8')."""
    f = fmt.lower()
    if "jpeg" in f or "jpg" in f:
        return "jpeg"
    if "png" in f:
        return "png"
    return fmt


_CHANNELS = {"bgr8": 3, "rgb8": 3, "mono8": 1, "bgra8": 4, "rgba8": 4}


def image_to_bgr(h: int, w: int, encoding: str, step: int, data) -> np.ndarray:
    """A read-only HxWx3 BGR uint8 array from raw Image data (rgb8, bgr8, mono8; also
    rgba8/bgra8, alpha dropped). Rows may be padded (step >= width * channels)."""
    ch = _CHANNELS.get(encoding)
    if ch is None:
        raise ValueError(f"unsupported Image encoding {encoding!r} (supported: {', '.join(_CHANNELS)})")
    if step < w * ch or len(data) < h * step:
        raise ValueError(f"Image data of {len(data)} bytes does not hold {h} rows of step {step} "
                         f"for {w} px of {encoding}")
    arr = np.frombuffer(data, np.uint8, count=h * step).reshape(h, step)[:, :w * ch].reshape(h, w, ch)
    if encoding == "bgr8":
        out = arr if step == w * ch else np.ascontiguousarray(arr)
    elif encoding in ("rgb8", "rgba8"):
        out = np.ascontiguousarray(arr[:, :, 2::-1])
    elif encoding == "bgra8":
        out = np.ascontiguousarray(arr[:, :, :3])
    else:
        out = np.repeat(arr, 3, axis=2)
    out.flags.writeable = False
    return out


def _frame_fields_decoded(msg, compressed: bool):
    """The same tuple as the fast parsers, from a decoded message (fallback path)."""
    stamp = _stamp_ns(msg.header)
    if compressed:
        return stamp, msg.format, _as_bytes(msg.data)
    return stamp, int(msg.height), int(msg.width), msg.encoding, int(msg.is_bigendian), int(msg.step), _as_bytes(msg.data)


def _frame_stamp_ns(log: Log, topic: str, t: int, buf, compressed: bool, ser: str) -> int:
    """header.stamp of one serialized frame, without touching its image bytes."""
    parse = parse_compressed_image if compressed else parse_image
    try:
        try:
            return int(parse(buf, ser)[0])
        except _NotPlainCdr:
            return _stamp_ns(log.decode(topic, buf, t).header)
    except FieldevalError:
        raise
    except Exception as exc:
        raise FieldevalError(f"log {log.path}: frame on topic {topic} at log time {t} "
                             f"({iso_ns(t)}) does not decode as {log.topics()[topic].msgtype}: {exc}") from None


def frame_stamp_problems(log: Log, topic: str | None = None,
                         checks: SignalChecks | None = None) -> dict[int, str]:
    """Frames (by index, log order) whose capture stamp is unusable, with the reason: the
    same stamp checks as the other signals (outside the log's span, not increasing). One
    pass over the frame headers (the images are not decoded); counts go to ``checks``."""
    topic = _checked(log, topic, "frames")
    info = log.topics()[topic]
    compressed = info.msgtype == COMPRESSED_IMAGE
    ts = array("q")
    for _, t, buf in log.raw_messages([topic]):
        ts.append(_frame_stamp_ns(log, topic, t, buf, compressed, info.serialization))
    reason = stamp_reasons(log, _np(ts, np.int64), [])
    count_reasons(checks, topic, reason)
    return {int(i): REASONS[reason[i]] for i in np.flatnonzero(reason)}


def iter_frames(log: Log, topic: str | None = None, *, check_stamps: bool = False) -> Iterator[Frame]:
    """Frames of ``topic`` (default: the frames role's default topic) in log order,
    streaming. Serialized messages are parsed directly (no generic decode, the image bytes
    are sliced, not re-copied field by field); unusual encapsulations fall back to
    ``log.decode``. ``check_stamps``: a first pass over the headers
    (:func:`frame_stamp_problems`) sets ``Frame.stamp_problem`` on frames whose capture
    stamp is unusable (a swapped or repeated stamp, one far outside the log)."""
    topic = _checked(log, topic, "frames")
    info = log.topics()[topic]
    compressed = info.msgtype == COMPRESSED_IMAGE
    ser = info.serialization
    parse = parse_compressed_image if compressed else parse_image
    problems = frame_stamp_problems(log, topic) if check_stamps else {}
    for index, (_, t, buf) in enumerate(log.raw_messages([topic])):
        try:
            try:
                fields = parse(buf, ser)
            except _NotPlainCdr:
                fields = _frame_fields_decoded(log.decode(topic, buf, t), compressed)
            if compressed:
                stamp, fmt, data = fields
                yield Frame(index, stamp, t, compressed_encoding(fmt), bytes(data), problems.get(index))
            else:
                stamp, h, w, enc, _, step, data = fields
                yield Frame(index, stamp, t, enc, image_to_bgr(h, w, enc, step, data), problems.get(index))
        except FieldevalError:
            raise
        except Exception as exc:
            raise FieldevalError(f"log {log.path}: frame on topic {topic} at log time {t} "
                                 f"({iso_ns(t)}) does not decode as {info.msgtype}: {exc}") from None


# --------------------------------------------------------------------------------------
# field access that hides the backend


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _as_bytes(x) -> bytes:
    if isinstance(x, np.ndarray):
        return x.astype(np.uint8, copy=False).tobytes()
    return bytes(x)


def _field(msg, *names):
    """The first of ``names`` the message has (ROS 2 lower-case, ROS 1 upper-case)."""
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise AttributeError(f"message has none of the fields {names}")


def _each(log: Log, topic: str, fn) -> None:
    """``fn(log_time_ns, message)`` for every message of ``topic``. A message without the
    fields its type should have (e.g. a damaged schema in the log) is a FieldevalError
    naming topic and log time, not an AttributeError."""
    msgtype = log.topics()[topic].msgtype
    for _, t, msg in log.messages([topic]):
        try:
            fn(t, msg)
        except FieldevalError:
            raise
        except (AttributeError, TypeError, ValueError, IndexError, KeyError, OverflowError) as exc:
            raise FieldevalError(f"{_where(log, topic, t)}: unusable {msgtype} message "
                                 f"({type(exc).__name__}: {exc})") from None


def _where(log: Log, topic: str, t: int) -> str:
    return f"log {log.path} topic {topic} at log time {t} ({iso_ns(t)})"


def _table(columns: dict[str, tuple[Any, str]], sort_by: str | None = "t_ns") -> pd.DataFrame:
    df = pd.DataFrame({k: np.asarray(v, dtype=d) for k, (v, d) in columns.items()})
    if sort_by is not None and len(df):
        df = df.sort_values(sort_by, kind="stable").reset_index(drop=True)
    return df


def _np(a: array, dtype) -> np.ndarray:
    return np.asarray(a, dtype=dtype) if len(a) else np.zeros(0, dtype)


# --------------------------------------------------------------------------------------
# signal checks

#: Reason codes of :func:`stamp_reasons` (0 = sample kept).
REASONS = ("", "non_finite", "out_of_range", "stamp_outside_log", "stamp_went_back", "stamp_repeated",
           "stamp_jumped_ahead")
_CODE = {r: i for i, r in enumerate(REASONS)}


def stamp_span_ns(log: Log) -> tuple[int, int]:
    """The stamps a sample of ``log`` may carry: its log-time span widened by
    :data:`STAMP_TOLERANCE_S` on both sides."""
    tol = round(STAMP_TOLERANCE_S * 1e9)
    if log.start_ns is None or log.end_ns is None:
        return 0, -1
    return int(log.start_ns) - tol, int(log.end_ns) + tol


def increasing_run(t: np.ndarray) -> np.ndarray:
    """Mask of the longest strictly increasing subsequence of ``t`` (in array order); of
    several, the one with the earliest samples (lexicographically smallest indices), so a
    jump back drops the samples after it, not the ones before. O(n log n)."""
    n = int(t.size)
    keep = np.ones(n, bool)
    if n < 2 or bool(np.all(np.diff(t) > 0)):
        return keep
    from bisect import bisect_left

    vals = t.tolist()
    longest = [0] * n            # longest strictly increasing run starting at i
    tails: list[int] = []        # tails[k]: -(largest first value of a run of length k + 1)
    for i in range(n - 1, -1, -1):
        y = -vals[i]
        k = bisect_left(tails, y)
        if k == len(tails):
            tails.append(y)
        else:
            tails[k] = y
        longest[i] = k + 1
    need, last = len(tails), None
    keep[:] = False
    for i in range(n):
        if need and longest[i] == need and (last is None or vals[i] > last):
            keep[i] = True
            last = vals[i]
            need -= 1
    return keep


def stamp_reasons(log: Log, t_ns: np.ndarray, value_checks: list[tuple[str, np.ndarray]]) -> np.ndarray:
    """Per sample (log order) the code in :data:`REASONS` of why it is dropped, 0 if kept:
    first the value checks (``(reason, bad mask)``, in order), then the stamp outside the
    log's span, then stamps that do not increase (:func:`increasing_run` of the rest)."""
    n = int(t_ns.size)
    code = np.zeros(n, np.int8)
    for reason, bad in value_checks:
        code[(code == 0) & np.asarray(bad, bool)] = _CODE[reason]
    lo, hi = stamp_span_ns(log)
    code[(code == 0) & ((t_ns < lo) | (t_ns > hi))] = _CODE["stamp_outside_log"]
    rest = np.flatnonzero(code == 0)
    t = t_ns[rest]
    run = increasing_run(t)
    if run.all():
        return code
    kept_t = t[run]
    pos = np.cumsum(run) - 1                       # index in kept_t of the last kept at or before
    for j in np.flatnonzero(~run):
        prev = kept_t[pos[j]] if pos[j] >= 0 else None
        nxt = kept_t[pos[j] + 1] if pos[j] + 1 < kept_t.size else None
        if t[j] == prev or t[j] == nxt:
            reason = "stamp_repeated"
        elif prev is not None and t[j] < prev:
            reason = "stamp_went_back"
        else:
            reason = "stamp_jumped_ahead"
        code[rest[j]] = _CODE[reason]
    return code


def count_reasons(checks: SignalChecks | None, topic: str, code: np.ndarray) -> None:
    """Add the dropped samples of ``code`` (:func:`stamp_reasons`) to ``checks[topic]``."""
    if checks is None:
        return
    for c, n in zip(*np.unique(code[code > 0], return_counts=True)):
        entry = checks.setdefault(topic, {})
        entry[REASONS[c]] = entry.get(REASONS[c], 0) + int(n)


def _kept(log: Log, topic: str, what: str, t_ns: np.ndarray, log_time_ns: np.ndarray,
          value_checks: list[tuple[str, np.ndarray]], checks: SignalChecks | None,
          min_keep: int = 1) -> np.ndarray:
    """Mask of the usable samples of one signal (see :func:`stamp_reasons`), counted into
    ``checks``; FieldevalError when dropping leaves fewer than ``min_keep``."""
    code = stamp_reasons(log, t_ns, value_checks)
    count_reasons(checks, topic, code)
    keep = code == 0
    n_keep = int(keep.sum())
    if n_keep < min_keep and n_keep < code.size:
        first = int(np.flatnonzero(~keep)[0])
        codes, counts = np.unique(code[~keep], return_counts=True)
        reasons = ", ".join(f"{int(n)} {REASONS[c].replace('_', ' ')}" for c, n in zip(codes, counts))
        lo, hi = stamp_span_ns(log)
        hint = ""
        if codes.tolist() == [_CODE["stamp_outside_log"]]:
            hint = ("; the stamps come from another clock than the recorder's (simulation time?), "
                    f"e.g. {int(t_ns[first])} ns ({iso_ns(int(t_ns[first]))})")
        raise FieldevalError(
            f"{_where(log, topic, int(log_time_ns[first]))}: only {n_keep} of {code.size} {what} samples "
            f"usable, need at least {min_keep} with finite, plausible values and stamps that increase and lie "
            f"within {iso_ns(lo)} .. {iso_ns(hi)} (the log's span +- {STAMP_TOLERANCE_S:g} s); dropped: "
            f"{reasons}, the first one at this log time{hint}")
    return keep


# --------------------------------------------------------------------------------------
# small roles


def _intrinsics_problem(info: dict[str, Any]) -> str | None:
    """What is wrong with CameraInfo intrinsics, or None: fx, fy > 0, cx, cy and the
    distortion coefficients finite, width and height > 0."""
    for key in ("fx", "fy"):
        if not (math.isfinite(info[key]) and info[key] > 0):
            return f"{key} = {info[key]}, expected a finite focal length > 0 px"
    for key in ("cx", "cy"):
        if not math.isfinite(info[key]):
            return f"{key} = {info[key]}, expected a finite principal point (px)"
    for key in ("width", "height"):
        if info[key] <= 0:
            return f"{key} = {info[key]}, expected an image size > 0 px"
    if not all(math.isfinite(v) for v in info["distortion_coeffs"]):
        return f"distortion coefficients {info['distortion_coeffs']} are not all finite"
    return None


def read_camera_info(log: Log, topic: str | None = None) -> dict[str, Any]:
    """Intrinsics from the first CameraInfo message: width, height, fx, fy, cx, cy (px),
    distortion_model, distortion_coeffs, frame_id, stamp_ns. Intrinsics that cannot be a
    camera (fx <= 0, a NaN, an empty image) are a FieldevalError naming topic and time."""
    topic = _checked(log, topic, "camera_info")
    for _, t, msg in log.messages([topic]):
        try:
            k = np.asarray(_field(msg, "k", "K"), dtype=np.float64)
            d = np.asarray(_field(msg, "d", "D"), dtype=np.float64)
            if k.shape != (9,):
                raise ValueError(f"k has {k.size} entries, expected 9")
            info = {"width": int(msg.width), "height": int(msg.height),
                    "fx": float(k[0]), "fy": float(k[4]), "cx": float(k[2]), "cy": float(k[5]),
                    "distortion_model": str(msg.distortion_model),
                    "distortion_coeffs": [float(v) for v in d],
                    "frame_id": str(msg.header.frame_id), "stamp_ns": _stamp_ns(msg.header)}
        except Exception as exc:
            raise FieldevalError(f"{_where(log, topic, t)}: unusable CameraInfo: {exc}") from None
        problem = _intrinsics_problem(info)
        if problem:
            raise FieldevalError(f"{_where(log, topic, t)}: unusable CameraInfo: {problem}")
        return info
    raise FieldevalError(f"log {log.path}: topic {topic} (role 'camera_info') has no messages")


def read_wheels(log: Log, topic: str | None = None,
                joints: list[str] | tuple[str, str] = ("wheel_left_joint", "wheel_right_joint"),
                checks: SignalChecks | None = None) -> pd.DataFrame:
    """Wheel angles: t_ns (header stamp), left_rad, right_rad, selected by joint name.
    Samples with a non-finite angle or an unusable stamp are dropped (module doc); fewer
    than two left of a non-empty topic is a FieldevalError."""
    topic = _checked(log, topic, "wheels")
    if len(joints) != 2:
        raise FieldevalError(f"wheel joints must be [left, right], got {list(joints)}")
    left, right = joints
    ts, lts, ls, rs = array("q"), array("q"), array("d"), array("d")
    cache: list = [None, 0, 0]          # joint names of the last message, left, right index

    def row(t, msg):
        names = tuple(msg.name)
        if cache[0] != names:
            missing = [j for j in (left, right) if j not in names]
            if missing:
                raise FieldevalError(f"{_where(log, topic, t)}: no joint {missing[0]!r}; joints in "
                                     f"the message: {', '.join(names) or '(none)'}")
            cache[:] = [names, names.index(left), names.index(right)]
        pos = msg.position
        if len(pos) != len(names):
            raise FieldevalError(f"{_where(log, topic, t)}: {len(names)} joint names but "
                                 f"{len(pos)} positions")
        ts.append(_stamp_ns(msg.header))
        lts.append(t)
        ls.append(float(pos[cache[1]]))
        rs.append(float(pos[cache[2]]))

    _each(log, topic, row)
    t, lt, lv, rv = _np(ts, np.int64), _np(lts, np.int64), _np(ls, np.float64), _np(rs, np.float64)
    keep = _kept(log, topic, "wheel", t, lt, [("non_finite", ~(np.isfinite(lv) & np.isfinite(rv)))],
                 checks, min_keep=2)
    return _table({"t_ns": (t[keep], np.int64), "left_rad": (lv[keep], np.float64),
                   "right_rad": (rv[keep], np.float64)})


def read_pressure(log: Log, topic: str | None = None, checks: SignalChecks | None = None) -> pd.DataFrame:
    """Boom pressure: t_ns (header stamp), pressure_pa. Samples that are not finite, outside
    :data:`PRESSURE_RANGE_PA` or with an unusable stamp are dropped (module doc)."""
    topic = _checked(log, topic, "pressure")
    ts, lts, ps = array("q"), array("q"), array("d")

    def row(t, msg):
        ps.append(float(msg.fluid_pressure))
        ts.append(_stamp_ns(msg.header))
        lts.append(t)

    _each(log, topic, row)
    t, lt, p = _np(ts, np.int64), _np(lts, np.int64), _np(ps, np.float64)
    lo, hi = PRESSURE_RANGE_PA
    with np.errstate(invalid="ignore"):
        keep = _kept(log, topic, "pressure", t, lt,
                     [("non_finite", ~np.isfinite(p)), ("out_of_range", (p < lo) | (p > hi))], checks)
    return _table({"t_ns": (t[keep], np.int64), "pressure_pa": (p[keep], np.float64)})


def read_pump(log: Log, topic: str | None = None, checks: SignalChecks | None = None) -> pd.DataFrame:
    """Pump command: t_ns (log time; std_msgs has no header), pwm (Nasir's 0..255 scale).
    Values that are not finite or outside :data:`PWM_RANGE`, and repeated log times, are
    dropped (module doc)."""
    topic = _checked(log, topic, "pump")
    ts, vs = array("q"), array("d")

    def row(t, msg):
        vs.append(float(msg.data))
        ts.append(t)

    _each(log, topic, row)
    t, v = _np(ts, np.int64), _np(vs, np.float64)
    lo, hi = PWM_RANGE
    with np.errstate(invalid="ignore"):
        keep = _kept(log, topic, "pump", t, t,
                     [("non_finite", ~np.isfinite(v)), ("out_of_range", (v < lo) | (v > hi))], checks)
    return _table({"t_ns": (t[keep], np.int64), "pwm": (v[keep], np.float64)})


def read_valves(log: Log, topic: str | None = None, checks: SignalChecks | None = None,
                n_nozzles: int | None = None) -> pd.DataFrame:
    """Valve commands: t_ns (header stamp = issue time), log_time_ns, open_0..open_{N-1}.
    Every message must carry the same number of states, ``n_nozzles`` when given (the
    pipeline's nozzle count): else a FieldevalError. Commands with an unusable stamp are
    dropped (module doc)."""
    topic = _checked(log, topic, "valves")
    ts, lts, rows = array("q"), array("q"), []

    def row(t, msg):
        states = [bool(v) for v in msg.open]
        if n_nozzles is not None and len(states) != n_nozzles:
            raise FieldevalError(f"{_where(log, topic, t)}: expected {n_nozzles} valve states (one per "
                                 f"nozzle of the pipeline's [rig].nozzle_x_m), got {len(states)}")
        if rows and len(states) != len(rows[0]):
            raise FieldevalError(f"{_where(log, topic, t)}: {len(states)} valve states, earlier "
                                 f"messages had {len(rows[0])}")
        ts.append(_stamp_ns(msg.header))
        lts.append(t)
        rows.append(states)

    _each(log, topic, row)
    n_states = len(rows[0]) if rows else (n_nozzles or 0)
    t, lt = _np(ts, np.int64), _np(lts, np.int64)
    keep = _kept(log, topic, "valve command", t, lt, [], checks)
    opened = np.asarray(rows, dtype=bool).reshape(len(rows), n_states)[keep]
    cols = {"t_ns": (t[keep], np.int64), "log_time_ns": (lt[keep], np.int64)}
    cols.update({f"open_{i}": (opened[:, i], bool) for i in range(n_states)})
    return _table(cols)


def read_gt_pose(log: Log, topic: str | None = None, checks: SignalChecks | None = None) -> pd.DataFrame:
    """True boom pose: t_ns (header stamp), x_m (lateral offset), y_m (= b(t)), z_m (nozzle
    height). Samples with a non-finite coordinate or an unusable stamp are dropped."""
    topic = _checked(log, topic, "gt_pose")
    ts, lts, xs, ys, zs = array("q"), array("q"), array("d"), array("d"), array("d")

    def row(t, msg):
        p = msg.pose.position
        x, y, z = float(p.x), float(p.y), float(p.z)
        ts.append(_stamp_ns(msg.header))
        lts.append(t)
        xs.append(x)
        ys.append(y)
        zs.append(z)

    _each(log, topic, row)
    t, lt = _np(ts, np.int64), _np(lts, np.int64)
    x, y, z = _np(xs, np.float64), _np(ys, np.float64), _np(zs, np.float64)
    keep = _kept(log, topic, "pose", t, lt,
                 [("non_finite", ~(np.isfinite(x) & np.isfinite(y) & np.isfinite(z)))], checks)
    return _table({"t_ns": (t[keep], np.int64), "x_m": (x[keep], np.float64), "y_m": (y[keep], np.float64),
                   "z_m": (z[keep], np.float64)})


# --------------------------------------------------------------------------------------
# ground-truth JSON


@lru_cache(maxsize=None)
def _validator(role: str):
    from jsonschema import Draft202012Validator

    schema = json.loads((schemas_dir() / GT_SCHEMAS[role][1]).read_text())
    return Draft202012Validator(schema)


@lru_cache(maxsize=None)
def _fast_check(role: str):
    """The same schema compiled to Python by fastjsonschema (tens of times faster than
    jsonschema, which matters for one boxes message per frame); jsonschema only runs to
    word the error when this one rejects an object."""
    import fastjsonschema

    return fastjsonschema.compile(json.loads((schemas_dir() / GT_SCHEMAS[role][1]).read_text()))


def validate_gt(obj: Any, role: str, where: str) -> dict:
    """Check a parsed ground-truth object against its schema and the orderings a schema
    cannot express; FieldevalError naming ``where`` and the JSON path."""
    import fastjsonschema
    from jsonschema.exceptions import best_match

    try:
        _fast_check(role)(obj)
        err = None
    except fastjsonschema.JsonSchemaException:
        err = best_match(_validator(role).iter_errors(obj))
    if err is not None:
        raise FieldevalError(f"{where}: ground truth does not match {GT_SCHEMAS[role][1]} at "
                             f"{err.json_path}: {err.message}")
    pairs = {"gt_plants": ("plants", [("x_min_m", "x_max_m"), ("y_min_m", "y_max_m")]),
             "gt_boxes": ("boxes", [("x_min_px", "x_max_px"), ("y_min_px", "y_max_px")]),
             "gt_stains": ("stains", [("y_start_m", "y_end_m")])}[role]
    key, checks = pairs
    for i, item in enumerate(obj[key]):
        for lo, hi in checks:
            if item[lo] > item[hi]:
                raise FieldevalError(f"{where}: ground truth at $.{key}[{i}]: {lo} = {item[lo]} "
                                     f"is larger than {hi} = {item[hi]}")
    if role == "gt_plants":
        seen: set[int] = set()
        for i, item in enumerate(obj["plants"]):
            if item["id"] in seen:
                raise FieldevalError(f"{where}: ground truth at $.plants[{i}].id: plant id "
                                     f"{item['id']} appears twice")
            seen.add(item["id"])
    return obj


def _no_constant(name: str):
    raise json.JSONDecodeError(f"{name} is not a JSON number", name, 0)


def _finite_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):   # 1e400: valid JSON, but no length
        raise json.JSONDecodeError(f"{text} is not a finite number", text, 0)
    return v


def _loads(text: str) -> Any:
    """json.loads that rejects NaN, Infinity and numbers beyond float range (not a length),
    and nesting too deep to parse (a JSONDecodeError, not a RecursionError)."""
    try:
        return json.loads(text, parse_constant=_no_constant, parse_float=_finite_float)
    except RecursionError:
        raise json.JSONDecodeError("nested too deeply", "", 0) from None


def _json_error(exc: json.JSONDecodeError) -> str:
    if exc.doc in ("NaN", "Infinity", "-Infinity", "") or exc.msg.endswith("is not a finite number"):
        return exc.msg
    return f"{exc.msg} at line {exc.lineno} column {exc.colno}"


def _parse_gt(text: str, role: str, where: str) -> dict:
    try:
        obj = _loads(text)
    except json.JSONDecodeError as exc:
        raise FieldevalError(f"{where}: ground truth is not JSON ({_json_error(exc)})") from None
    return validate_gt(obj, role, where)


def _gt_objects(log: Log, topic: str | None, role: str) -> list[tuple[int, dict]]:
    topic = _checked(log, topic, role)
    out: list[tuple[int, dict]] = []
    _each(log, topic, lambda t, msg: out.append((t, _parse_gt(msg.data, role, _where(log, topic, t)))))
    return out


def _plants_table(objs: list[dict]) -> pd.DataFrame:
    plants = [p for o in objs for p in o["plants"]]
    return _table({"plant_id": ([p["id"] for p in plants], np.int64),
                   "row": ([p["row"] for p in plants], np.int64),
                   **{k: ([p[k] for p in plants], np.float64)
                      for k in ("x_min_m", "x_max_m", "y_min_m", "y_max_m")}}, sort_by="plant_id")


def _boxes_table(objs: list[dict]) -> pd.DataFrame:
    rows = [(o["frame_stamp_ns"], b) for o in objs for b in o["boxes"]]
    return _table({"frame_stamp_ns": ([s for s, _ in rows], np.int64),
                   "plant_id": ([b["plant_id"] for _, b in rows], np.int64),
                   **{k: ([b[k] for _, b in rows], np.float64)
                      for k in ("x_min_px", "y_min_px", "x_max_px", "y_max_px")},
                   "truncated": ([b["truncated"] for _, b in rows], bool)}, sort_by="frame_stamp_ns")


def _stains_table(objs: list[dict]) -> pd.DataFrame:
    stains = [s for o in objs for s in o["stains"]]
    df = _table({"nozzle": ([s["nozzle"] for s in stains], np.int64),
                 "y_start_m": ([s["y_start_m"] for s in stains], np.float64),
                 "y_end_m": ([s["y_end_m"] for s in stains], np.float64)}, sort_by=None)
    return df.sort_values(["nozzle", "y_start_m"], kind="stable").reset_index(drop=True)


def read_gt_plants(log: Log, topic: str | None = None) -> pd.DataFrame:
    """Target plants: plant_id, row, x_min_m, x_max_m, y_min_m, y_max_m (field frame),
    sorted by plant_id. From the first message; a later message must repeat it exactly."""
    first = None
    for t, obj in _gt_objects(log, topic, "gt_plants"):
        if first is None:
            first = obj
        elif obj["plants"] != first["plants"]:
            raise FieldevalError(f"{_where(log, topic or DEFAULT_TOPICS['gt_plants'], t)}: a second "
                                 "plants message that differs from the first")
    return _plants_table([first] if first else [])


def read_gt_boxes(log: Log, topic: str | None = None) -> pd.DataFrame:
    """Image boxes of the target plants, one row per box: frame_stamp_ns, plant_id,
    x_min_px, y_min_px, x_max_px, y_max_px, truncated; sorted by frame_stamp_ns."""
    return _boxes_table([obj for _, obj in _gt_objects(log, topic, "gt_boxes")])


def read_gt_stains(log: Log, topic: str | None = None) -> pd.DataFrame:
    """Sprayed bands: nozzle, y_start_m, y_end_m (field frame), from the last message,
    sorted by (nozzle, y_start_m)."""
    last = None
    for _, obj in _gt_objects(log, topic, "gt_stains"):
        last = obj
    return _stains_table([last] if last else [])


def read_gt_sidecar(path: str | Path) -> tuple[str, pd.DataFrame]:
    """Ground truth from a sidecar file: (role, table), the role ("gt_plants", "gt_boxes",
    "gt_stains") taken from the objects' "schema" key. The file holds one object, a JSON
    array of objects, or JSON Lines (one object per line, suffix .jsonl)."""
    p = Path(path)
    if not p.exists():
        raise FieldevalError(f"ground-truth file {p}: no such file")
    text = read_input_text(p, "ground-truth file")
    if p.suffix == ".jsonl":
        items = [(f"{p} line {i + 1}", line) for i, line in enumerate(text.splitlines()) if line.strip()]
        raw = []
        for where, line in items:
            try:
                raw.append((where, _loads(line)))
            except json.JSONDecodeError as exc:
                raise FieldevalError(f"{where}: ground truth is not JSON ({_json_error(exc)})") from None
    else:
        try:
            doc = _loads(text)
        except json.JSONDecodeError as exc:
            raise FieldevalError(f"ground-truth file {p}: not JSON ({_json_error(exc)})") from None
        raw = ([(f"ground-truth file {p} item {i}", o) for i, o in enumerate(doc)]
               if isinstance(doc, list) else [(f"ground-truth file {p}", doc)])
    if not raw:
        raise FieldevalError(f"ground-truth file {p}: no ground-truth object in it")
    by_id = {ident: role for role, (ident, _) in GT_SCHEMAS.items()}
    roles = set()
    objs = []
    for where, obj in raw:
        ident = obj.get("schema") if isinstance(obj, dict) else None
        if ident not in by_id:
            raise FieldevalError(f"{where}: ground truth at $.schema: {ident!r} is not one of "
                                 f"{', '.join(sorted(by_id))}")
        roles.add(by_id[ident])
        objs.append(validate_gt(obj, by_id[ident], where))
    if len(roles) > 1:
        raise FieldevalError(f"ground-truth file {p} mixes {', '.join(sorted(roles))}; one kind per file")
    role = roles.pop()
    table = {"gt_plants": _plants_table, "gt_boxes": _boxes_table, "gt_stains": _stains_table}[role](objs)
    return role, table


# --------------------------------------------------------------------------------------
# data quality


def topic_stats(log: Log, topics: list[str] | None = None) -> pd.DataFrame:
    """Per topic, from one streaming pass over log times (payloads not decoded): count,
    first_ns, last_ns (nullable Int64: <NA> for a topic without messages), rate_hz
    (1 / median period), gaps (periods longer than 3x the median), longest_gap_s (longest
    period; NaN with fewer than two messages). Rows in topic-name order (or as given)."""
    known = log.topics()
    names = sorted(known) if topics is None else list(topics)
    times: dict[str, array] = {t: array("q") for t in names}
    if names:
        for topic, t, _ in log.raw_messages(names):
            times[topic].append(t)
    rows = []
    for topic in names:
        ts = np.frombuffer(times[topic], dtype=np.int64) if len(times[topic]) else np.zeros(0, np.int64)
        ts = np.sort(ts)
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
