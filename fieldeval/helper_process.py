"""A helper process for the replay's long pure-Python loops (``fieldeval run LOG -j N``).

With ``-j N`` the stages whose inputs are ready run side by side on threads
(:func:`fieldeval.pipeline.run_stages`). A thread that runs a pure-Python loop holds the GIL,
so the stages beside it wait: the volume stage's two 1 kHz re-simulations of the boom
(:func:`fieldeval.hydraulics.kernels.boom_loop`) made evaluate and footprint, which run beside
them, take as long again. Within :func:`helper_process`, :func:`call` hands such a loop to one
helper process and waits for it without the GIL. The helper forks from the frame workers'
forkserver (numpy and OpenCV already imported, not pandas); the loop is the same code on the
same values, so its result is the same, bit for bit, wherever it runs.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextvars import ContextVar
from typing import Any


class _Helper:
    """The helper process of one :func:`helper_process` block, started on first use."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.pool: ProcessPoolExecutor | None = None

    def executor(self) -> ProcessPoolExecutor:
        with self.lock:
            if self.pool is None:
                self.pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("forkserver"))
            return self.pool


_HELPER: ContextVar[_Helper | None] = ContextVar("fieldeval_helper_process", default=None)


@contextlib.contextmanager
def helper_process(enabled: bool) -> Iterator[None]:
    """Within this block (and the threads that copy its context) :func:`call` runs its function
    in a helper process, if ``enabled`` and this platform has a forkserver; the helper starts on
    the first call and is stopped on leaving."""
    if not (enabled and "forkserver" in multiprocessing.get_all_start_methods()):
        yield
        return
    helper = _Helper()
    token = _HELPER.set(helper)
    try:
        yield
    finally:
        _HELPER.reset(token)
        if helper.pool is not None:
            helper.pool.shutdown(wait=True, cancel_futures=True)


def call(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)``: in the helper process within :func:`helper_process` (``fn`` and its
    arguments must pickle; ``fn`` a module-level function of a module that imports no more
    than numpy), in this thread otherwise or if the helper has died."""
    helper = _HELPER.get()
    if helper is None:
        return fn(*args)
    try:
        return helper.executor().submit(fn, *args).result()
    except BrokenProcessPool:          # the helper was killed (out of memory, a signal): here instead
        return fn(*args)
