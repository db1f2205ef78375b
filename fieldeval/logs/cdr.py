"""Serialized messages parsed without a generic decode.

- sensor_msgs CompressedImage and Image in plain CDR (ROS 2, either byte order) and ROS 1
  serialization; the image bytes are sliced, not copied field by field. Other encapsulations
  (XCDR2, ...) raise :class:`NotPlainCdr` so that the caller falls back to the log's decoder.
- fixed-layout messages (JointState, FluidPressure, Float32/64, PoseStamped, ValveCommand) of
  one topic decoded in a batch with numpy (:func:`decode_fixed`), where every message has the
  same layout (little-endian plain CDR, equal strings and sequence lengths); and std_msgs
  String (:func:`cdr_string`).
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

_LE_HDR, _BE_HDR = struct.Struct("<iII"), struct.Struct(">iII")
_LE_U32, _BE_U32 = struct.Struct("<I"), struct.Struct(">I")
_LE_U32X2, _BE_U32X2 = struct.Struct("<II"), struct.Struct(">II")
_R1_HDR = struct.Struct("<IIII")      # seq, sec, nsec, frame_id length


class NotPlainCdr(Exception):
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
        raise NotPlainCdr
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


# --------------------------------------------------------------------------------------
# fixed-layout messages decoded in batches

#: Field kinds of :func:`decode_fixed` specs: a header (stamp + frame_id), scalars, a string,
#: sequences. Little-endian plain CDR, alignment counted from after the 4-byte encapsulation.
_SCALARS = {"f64": ("<f8", 8), "f32": ("<f4", 4), "i32": ("<i4", 4), "u32": ("<u4", 4)}
_SEQUENCES = {"f64[]": ("<f8", 8), "bool[]": ("u1", 1)}

#: Specs of the fixed-layout types the signal readers batch: (field, kind) in message order.
JOINT_STATE = (("header", "header"), ("name", "str[]"), ("position", "f64[]"), ("velocity", "f64[]"),
               ("effort", "f64[]"))
FLUID_PRESSURE = (("header", "header"), ("fluid_pressure", "f64"), ("variance", "f64"))
FLOAT32 = (("data", "f32"),)
FLOAT64 = (("data", "f64"),)
POSE_STAMPED = (("header", "header"),
                *((f"pose.position.{c}", "f64") for c in "xyz"),
                *((f"pose.orientation.{c}", "f64") for c in "xyzw"))
VALVE_COMMAND = (("header", "header"), ("open", "bool[]"))


def _aligned(o: int, a: int) -> int:
    return 4 + ((o - 4 + a - 1) & ~(a - 1))


def _walk(buf, spec) -> tuple[dict[str, tuple[int, str, int | None]], list[tuple[int, int]], dict[str, Any], int]:
    """Layout of one little-endian plain-CDR message: value fields ``{name: (offset, dtype,
    count)}`` (count None: a scalar), the byte ranges of those values, the structure (strings, sequence lengths) as
    read, and the end offset. ValueError where the message is shorter than its layout."""
    fields: dict[str, tuple[int, str, int | None]] = {}
    values: list[tuple[int, int]] = []
    structure: dict[str, Any] = {}
    o = 4

    def u32(at: int) -> int:
        if at + 4 > len(buf):
            raise ValueError("message shorter than its layout")
        return _LE_U32.unpack_from(buf, at)[0]

    def string(at: int) -> tuple[str, int]:
        at = _aligned(at, 4)
        n = u32(at)
        if n < 1 or at + 4 + n > len(buf) or buf[at + 4 + n - 1] != 0:
            raise ValueError("not a NUL-terminated CDR string")
        return bytes(buf[at + 4:at + 3 + n]).decode("utf-8"), at + 4 + n

    for name, kind in spec:
        if kind == "header":
            o = _aligned(o, 4)
            fields["stamp.sec"], fields["stamp.nanosec"] = (o, "<i4", None), (o + 4, "<u4", None)
            values.append((o, o + 8))
            structure["frame_id"], o = string(o + 8)
        elif kind in _SCALARS:
            dt, size = _SCALARS[kind]
            o = _aligned(o, size)
            fields[name] = (o, dt, None)
            values.append((o, o + size))
            o += size
        elif kind == "str":
            structure[name], o = string(o)
        elif kind == "str[]":
            o = _aligned(o, 4)
            n = u32(o)
            o += 4
            names = []
            for _ in range(n):
                s, o = string(o)
                names.append(s)
            structure[name] = names
        elif kind in _SEQUENCES:
            dt, size = _SEQUENCES[kind]
            o = _aligned(o, 4)
            n = u32(o)
            o += 4
            if n:
                o = _aligned(o, size)
            fields[name] = (o, dt, n)
            values.append((o, o + n * size))
            o += n * size
        else:
            raise ValueError(f"unknown field kind {kind!r}")
    if o > len(buf):
        raise ValueError("message shorter than its layout")
    return fields, values, structure, o


def decode_fixed(payloads: list, spec) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
    """Decode serialized messages of one fixed-layout type in a batch: ``({field: array},
    structure)``, arrays of shape (n,) for scalars and (n, count) for sequences; the stamp as
    ``stamp_ns`` (int64). ``structure`` holds the strings and sequence lengths, which are the
    same in every message. None where the batch does not apply: not little-endian plain CDR,
    messages of different lengths, or any byte outside the value fields (string contents,
    sequence lengths, padding) that differs from the first message's; the caller then decodes
    message by message. Pure numpy over one (n, length) byte matrix (``np.frombuffer``)."""
    n = len(payloads)
    if n == 0:
        return None
    first = payloads[0]
    size = len(first)
    if size < 4 or first[0] != 0 or first[1] != 1 or any(len(p) != size for p in payloads):
        return None
    try:
        fields, values, structure, end = _walk(first, spec)
    except (ValueError, UnicodeDecodeError):
        return None
    if size - end > 3:                     # more than alignment padding after the last field
        return None
    rows = np.frombuffer(b"".join(payloads), np.uint8).reshape(n, size)
    fixed = np.ones(size, bool)
    for a, b in values:
        fixed[a:b] = False
    cols = rows[:, fixed]
    if n > 1 and not (cols == cols[0]).all():
        return None
    out: dict[str, np.ndarray] = {}
    for name, (o, dt, count) in fields.items():
        width = np.dtype(dt).itemsize * (1 if count is None else count)
        block = np.ascontiguousarray(rows[:, o:o + width]).view(dt)
        out[name] = block.reshape(n) if count is None else block.reshape(n, count)
    if "stamp.sec" in out:
        out["stamp_ns"] = out.pop("stamp.sec").astype(np.int64) * 1_000_000_000 + out.pop("stamp.nanosec")
    return out, structure


def cdr_string(buf) -> str | None:
    """The text of a serialized std_msgs String in little-endian plain CDR, or None where the
    message is not that (the caller decodes it with the log's decoder)."""
    if len(buf) < 9 or buf[0] != 0 or buf[1] != 1:
        return None
    (n,) = _LE_U32.unpack_from(buf, 4)
    if n < 1 or 8 + n > len(buf) or len(buf) - (8 + n) > 3 or buf[8 + n - 1] != 0:
        return None
    try:
        return bytes(buf[8:8 + n - 1]).decode("utf-8")
    except UnicodeDecodeError:
        return None
