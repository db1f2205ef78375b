"""Frame workers: one long log's frames decoded and detected in several processes.

Decoding and detection are per frame and independent, so the detect stage may hand them
to worker processes (``fieldeval run LOG -j N``, :func:`frame_workers`). The stage's
process reads the log and sends frames in batches of :data:`BATCH_FRAMES`; each worker
runs the same :class:`~fieldeval.frames.detector.FrameDetector` and the results come back in
log order, so the outputs are those of one process, byte for byte. At most
``2 x workers`` batches are in flight: memory does not grow with the log.

Every detector can run in workers; a CNN then runs in each on ``[detect].threads`` torch
threads, and the workers send back ExG's verdict per frame for the stage's domain watch.
Workers fork from a forkserver that has imported :mod:`fieldeval.frames.detector` (numpy, OpenCV
and the detectors; not pandas, not the log readers: about 0.3 s), and torch too when the run's
detector is the CNN; :func:`start_early` starts it when ``fieldeval run`` starts, so that its
import overlaps the run's own.
The number of workers is a property of the run, not of the pipeline: it never enters a
cache key.
"""

from __future__ import annotations

import contextlib
import multiprocessing
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextvars import ContextVar
from itertools import islice

#: Frames per task sent to a worker (about 30 KB of JPEG each at 640 x 480).
BATCH_FRAMES = 16

_WORKERS: ContextVar[int] = ContextVar("fieldeval_frame_workers", default=1)
_body = None   # the worker process's FrameDetector


@contextlib.contextmanager
def frame_workers(n: int) -> Iterator[None]:
    """Within this block the detect stage uses ``n`` frame worker processes (1: none)."""
    token = _WORKERS.set(max(1, int(n)))
    try:
        yield
    finally:
        _WORKERS.reset(token)


def one_opencv_thread() -> None:
    """One OpenCV thread in this process: each process of ``fieldeval run`` (the command, its
    frame workers, its log workers) uses one core, and ``-j N`` uses N. OpenCV's own pool of
    one thread per core would oversubscribe them, and even alone it gains almost no wall time
    (the decode is serial) for a third more CPU (one 16x log: 14 core-seconds in 9.9 s)."""
    import cv2

    cv2.setNumThreads(1)


def _init(body) -> None:
    global _body
    one_opencv_thread()
    _body = body


def _work(frames: list) -> list:
    """One batch in a worker: ``FrameDetector.watched`` of each frame (no image goes back)."""
    return [_body.watched(f) for f in frames]


def _batches(frames: Iterable, size: int) -> Iterator[list]:
    it = iter(frames)
    while batch := list(islice(it, size)):
        yield batch


#: What the forkserver imports before it forks a worker (see the module doc).
PRELOAD = ("fieldeval.frames.detector",)


def _context(preload: tuple[str, ...] = PRELOAD):
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(list(preload))     # read when the server starts, once per process
        return ctx
    return multiprocessing.get_context("spawn")


def start_early(workers: int, *, cnn: bool = False) -> None:
    """Start the forkserver that ``workers`` (> 1) frame workers fork from, now: its import
    then runs on another core while this process imports and checks the log. ``cnn``: the
    run's detector is the CNN, so the server imports torch too (1.3 s, once, instead of once
    in every worker inside the detect phase). Returns at once; a server already running is
    kept; with one worker it starts nothing."""
    if workers > 1 and "forkserver" in multiprocessing.get_all_start_methods():
        from multiprocessing import forkserver

        _context(PRELOAD + ("torch",) if cnn else PRELOAD)
        forkserver.ensure_running()


def detect_frames(frames: Iterable, body) -> Iterator[tuple]:
    """``body.watched(frame)`` for every frame, in order: in this process, or in the frame
    workers set by :func:`frame_workers`."""
    workers = _WORKERS.get()
    if workers <= 1:
        yield from map(body.watched, frames)
        return
    with ProcessPoolExecutor(max_workers=workers, mp_context=_context(), initializer=_init,
                             initargs=(body,)) as pool:
        pending: deque = deque()
        for batch in _batches(frames, BATCH_FRAMES):
            pending.append(pool.submit(_work, batch))
            if len(pending) >= 2 * workers:
                yield from pending.popleft().result()
        while pending:
            yield from pending.popleft().result()
