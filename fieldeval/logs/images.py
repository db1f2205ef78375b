"""Camera frames of a log (the ``frames`` role): :class:`Frame` in log order, streaming,
with the capture-stamp checks of :mod:`.signals` applied to the frame headers.
"""

from __future__ import annotations

from array import array
from collections.abc import Iterator

import numpy as np

from ..errors import FieldevalError
from .cdr import NotPlainCdr, parse_compressed_image, parse_image
from .fields import as_array, as_bytes, stamp_ns
from .frame import Frame
from .reader import Log, iso_ns
from .roles import COMPRESSED_IMAGE, checked_topic
from .signals import REASONS, SignalChecks, count_reasons, stamp_reasons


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
    stamp = stamp_ns(msg.header)
    if compressed:
        return stamp, msg.format, as_bytes(msg.data)
    return (stamp, int(msg.height), int(msg.width), msg.encoding, int(msg.is_bigendian), int(msg.step),
            as_bytes(msg.data))


def _frame_stamp_ns(log: Log, topic: str, t: int, buf, compressed: bool, ser: str) -> int:
    """header.stamp of one serialized frame, without touching its image bytes."""
    parse = parse_compressed_image if compressed else parse_image
    try:
        try:
            return int(parse(buf, ser)[0])
        except NotPlainCdr:
            return stamp_ns(log.decode(topic, buf, t).header)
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
    topic = checked_topic(log, topic, "frames")
    info = log.topics()[topic]
    compressed = info.msgtype == COMPRESSED_IMAGE
    ts = array("q")
    for _, t, buf in log.raw_messages([topic]):
        ts.append(_frame_stamp_ns(log, topic, t, buf, compressed, info.serialization))
    return stamp_problems(log, topic, as_array(ts, np.int64), checks)


def stamp_problems(log: Log, topic: str, stamps_ns: np.ndarray, checks: SignalChecks | None = None) -> dict[int, str]:
    """:func:`frame_stamp_problems` of the frames' capture stamps ``stamps_ns`` (log order),
    for a caller that has read them already."""
    reason = stamp_reasons(log, np.asarray(stamps_ns, np.int64), [])
    count_reasons(checks, topic, reason)
    return {int(i): REASONS[reason[i]] for i in np.flatnonzero(reason)}


def iter_frames(log: Log, topic: str | None = None, *, check_stamps: bool = False) -> Iterator[Frame]:
    """Frames of ``topic`` (default: the frames role's default topic) in log order,
    streaming. Serialized messages are parsed directly (no generic decode, the image bytes
    are sliced, not re-copied field by field); unusual encapsulations fall back to
    ``log.decode``. ``check_stamps``: a first pass over the headers
    (:func:`frame_stamp_problems`) sets ``Frame.stamp_problem`` on frames whose capture
    stamp is unusable (a swapped or repeated stamp, one far outside the log)."""
    topic = checked_topic(log, topic, "frames")
    info = log.topics()[topic]
    compressed = info.msgtype == COMPRESSED_IMAGE
    ser = info.serialization
    parse = parse_compressed_image if compressed else parse_image
    problems = frame_stamp_problems(log, topic) if check_stamps else {}
    for index, (_, t, buf) in enumerate(log.raw_messages([topic])):
        try:
            try:
                fields = parse(buf, ser)
            except NotPlainCdr:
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
