"""Serialized image messages parsed without a generic decode: sensor_msgs CompressedImage and
Image in plain CDR (ROS 2, either byte order) and ROS 1 serialization; the image bytes are
sliced, not copied field by field. Other encapsulations (XCDR2, ...) raise :class:`NotPlainCdr`
so that the caller falls back to the log's decoder.
"""

from __future__ import annotations

import struct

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
