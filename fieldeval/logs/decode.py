"""Frames before detection: sizes from their headers, decoding at a reduced size, skipping.

Frames that do not decode, or whose header announces more pixels than :data:`MAX_SIDE_PX` /
:data:`MAX_PIXELS`, are skipped (the detect stage counts them), never fatal.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

from ..sections import Detect
from .frame import Frame

_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}

#: Frames larger than this on a side, or in total, are skipped as ``oversized`` before any
#: decoding: 8192 px covers every machine-vision camera a sprayer carries (and 2x 4K);
#: 40 Mpx bounds the memory one decode may take (120 MB BGR).
MAX_SIDE_PX = 8192
MAX_PIXELS = 40_000_000

_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_STANDALONE = {0x01, 0xD8} | set(range(0xD0, 0xD8))


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's SOF marker, without decoding; None if there is none."""
    if len(data) < 4 or data[0] != 0xFF or data[1] != 0xD8:
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:        # fill byte
            i += 1
            continue
        if marker in _STANDALONE:
            i += 2
            continue
        if marker in (0xD9, 0xDA):   # end of image, start of scan: no frame header before it
            return None
        (length,) = struct.unpack_from(">H", data, i + 2)
        if marker in _SOF:
            if i + 9 > len(data):
                return None
            h, w = struct.unpack_from(">HH", data, i + 5)
            return int(w), int(h)
        if length < 2:
            return None
        i += 2 + length
    return None


def png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk; None if it is not a PNG."""
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    w, h = struct.unpack_from(">II", data, 16)
    return int(w), int(h)


def frame_size(frame: Frame) -> tuple[int, int] | None:
    """(width, height) of a frame from its header (raw images: the array), None if unknown."""
    if isinstance(frame.data, np.ndarray):
        return int(frame.data.shape[1]), int(frame.data.shape[0])
    data = bytes(frame.data[:1 << 16]) if not isinstance(frame.data, bytes) else frame.data
    return jpeg_size(data) or png_size(data)


def is_oversized(size: tuple[int, int]) -> bool:
    """Beyond :data:`MAX_SIDE_PX` on a side or :data:`MAX_PIXELS` in total."""
    w, h = size
    return max(w, h) > MAX_SIDE_PX or w * h > MAX_PIXELS


def reduction_for_width(width_px: int, detect: Detect) -> int:
    """``[detect].decode_reduction``, or for ``"auto"`` the largest of 1, 2, 4, 8 that keeps
    the decoded width at least ``detect_width_px`` (JPEG decodes 2-8x smaller almost for free)."""
    r = detect.decode_reduction
    if r != "auto":
        return int(r)
    return max([k for k in (1, 2, 4, 8) if width_px / k >= detect.detect_width_px] or [1])


def decode_frame(frame: Frame, reduction: int) -> np.ndarray | None:
    """BGR image of a frame, decoded at 1/reduction size (DCT-domain for JPEG); None if
    undecodable (OpenCV errors included)."""
    try:
        if isinstance(frame.data, np.ndarray):
            img = frame.data
            return img if reduction == 1 else cv2.resize(img, None, fx=1 / reduction, fy=1 / reduction,
                                                         interpolation=cv2.INTER_AREA)
        buf = np.frombuffer(frame.data, np.uint8)
        if buf.size == 0:
            return None
        img = cv2.imdecode(buf, _REDUCED[reduction])
    except cv2.error:
        return None
    if img is None or img.ndim != 3 or img.shape[2] != 3 or img.shape[0] == 0 or img.shape[1] == 0:
        return None
    return img


def decode_reduction_for(frame: Frame | None, detect: Detect) -> int:
    """The decode reduction of one frame, from the size in its own header (1 if unknown)."""
    size = frame_size(frame) if frame is not None else None
    return reduction_for_width(size[0] if size else 0, detect)
