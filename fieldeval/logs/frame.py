"""One camera frame of a log, as :func:`fieldeval.logs.images.iter_frames` yields it.

Its own module, importing nothing, so that a frame worker process
(:mod:`fieldeval.frames.workers`) can unpickle frames without the log readers (and pandas).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True, slots=True)
class Frame:
    index: int              # 0-based, log order
    stamp_ns: int           # header.stamp (capture time)
    log_time_ns: int
    encoding: str           # "jpeg" / "png" (CompressedImage) or the Image encoding ("rgb8", ...)
    data: Any               # bytes (compressed) or a read-only HxWx3 BGR uint8 array (Image)
    stamp_problem: str | None = None   # iter_frames(check_stamps=True): why the stamp is unusable
