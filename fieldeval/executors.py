"""Executors: replay logs (or sweep points) in this process, in ``jobs`` local worker
processes (``jobs > 1``), or as one Dask task each on an existing dask.distributed cluster
(``scheduler``).

Results come back as :class:`~fieldeval.run.RunOutcome` or :class:`~fieldeval.run.RunFailure`
in input order and are identical for any executor; one task's failure never stops the
others. On an existing cluster every worker must see the log files, the output folders and
the cache folder under the same paths, and run the same fieldeval (docs/cluster.md).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import FieldevalError, one_line_warnings
from .run import RunFailure, RunOutcome, run_log

Result = RunOutcome | RunFailure
#: how long to try reaching a ``scheduler`` address
CONNECT_TIMEOUT = "10s"


@dataclass(frozen=True)
class Task:
    """One replay: a log into an output folder, with optional pipeline overrides."""

    log: str
    out: str
    pipeline: str | None = None
    cache_dir: str | None = None
    salvage: bool = False
    overrides: Mapping[str, Any] = field(default_factory=dict)


def output_dirs(logs: list[Path], out_dir: Path) -> list[Path]:
    """``out_dir`` for one log, ``out_dir/<log name>`` for several (names must differ)."""
    stems = [p.name.removesuffix(".mcap").removesuffix(".bag") for p in logs]
    if len(set(stems)) != len(stems):
        raise FieldevalError("several logs share a name; their output folders would collide: " + ", ".join(stems))
    return [out_dir] if len(logs) == 1 else [out_dir / s for s in stems]


def run_one(log: str, out: str, pipeline: str | None, cache_dir: str | None, salvage: bool = False,
            overrides: Mapping[str, Any] | None = None) -> Result:
    """One log, never raising: its outcome, or a :class:`RunFailure` with one line (a Dask
    task; its warnings print as one line in the worker too)."""
    try:
        with one_line_warnings():
            return run_log(log, out, pipeline=pipeline, cache_dir=cache_dir, salvage=salvage,
                           overrides=dict(overrides) if overrides else None)
    except FieldevalError as exc:
        return RunFailure(Path(log), Path(out), str(exc))
    except Exception as exc:  # a bug, not bad input: still one line per log, the others go on
        return RunFailure(Path(log), Path(out), f"internal error ({type(exc).__name__}: {exc}); please report it")


def _run_task(task: Task) -> Result:
    return run_one(task.log, task.out, task.pipeline, task.cache_dir, task.salvage, task.overrides)


def run_tasks(tasks: Sequence[Task], *, jobs: int = 1, scheduler: str | None = None,
              on_done: Callable[[int, Result], None] | None = None) -> list[Result]:
    """Run ``tasks``: in this process (``jobs <= 1`` and no scheduler, or a single task
    without one), in ``jobs`` local worker processes, or one Dask task each on
    the cluster at ``scheduler`` (``tcp://host:port``). ``on_done(index, result)`` is called
    as each finishes; results come back in task order."""
    if scheduler is None and (jobs <= 1 or len(tasks) <= 1):
        results = []
        for i, task in enumerate(tasks):
            results.append(_run_task(task))
            if on_done:
                on_done(i, results[-1])
        return results
    if scheduler is not None:
        from dask.distributed import Client

        tasks = [_absolute(t) for t in tasks]  # workers need not share this process's folder
        _check_reachable(scheduler)
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT)
        except Exception as exc:  # a refused or timed-out connection, or something else answering there
            raise FieldevalError(f"--scheduler {scheduler}: no Dask scheduler answered there "
                                 f"({type(exc).__name__}: {' '.join(str(exc).split())[:200]})") from None
        with client:
            return _submit(client, tasks, on_done)
    return _run_local(tasks, jobs, on_done)


def _run_local(tasks: Sequence[Task], jobs: int, on_done: Callable[[int, Result], None] | None) -> list[Result]:
    """``jobs`` worker processes on this machine (``-j``): a process pool whose workers are
    forked from a server that has imported fieldeval once (no cluster to start, so two logs
    with ``-j 2`` cost about one log more than one). Largest logs first; a worker that dies
    fails the tasks it held, each as its own :class:`RunFailure`."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["fieldeval.run"])
    else:
        ctx = multiprocessing.get_context("spawn")
    from .frames.workers import one_opencv_thread

    order = sorted(range(len(tasks)), key=lambda i: -_size(tasks[i].log))
    with ProcessPoolExecutor(max_workers=min(jobs, len(tasks)), mp_context=ctx, initializer=one_opencv_thread) as pool:
        futures = {pool.submit(_run_task, tasks[i]): i for i in order}
        return _gather(as_completed(futures), futures.__getitem__, tasks, on_done, "worker process failed")


def _check_reachable(address: str) -> None:
    """One FieldevalError line unless ``address`` is a Dask address whose host:port accepts
    a TCP connection (checked before a Client exists, which would linger on failure)."""
    import socket

    from dask.utils import parse_timedelta
    from distributed.comm import get_address_host_port

    try:
        host, port = get_address_host_port(address)
    except ValueError as exc:
        raise FieldevalError(f"--scheduler {address}: not a Dask scheduler address ({exc}); expected "
                             "tcp://HOST:PORT, e.g. tcp://10.0.0.5:8786") from None
    try:
        socket.create_connection((host, port), timeout=parse_timedelta(CONNECT_TIMEOUT)).close()
    except OSError as exc:
        raise FieldevalError(f"--scheduler {address}: cannot connect to a Dask scheduler there "
                             f"({exc.strerror or exc})") from None


def _size(path: str) -> int:
    """Bytes of a log file or bag folder (0 when it cannot be read: that task fails by itself)."""
    p = Path(path)
    try:
        return p.stat().st_size if p.is_file() else sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    except OSError:
        return 0


def _absolute(t: Task) -> Task:
    from dataclasses import replace
    from os.path import abspath

    pipeline = abspath(t.pipeline) if t.pipeline and Path(t.pipeline).exists() else t.pipeline
    return replace(t, log=abspath(t.log), out=abspath(t.out), pipeline=pipeline,
                   cache_dir=abspath(t.cache_dir) if t.cache_dir else None)


def _submit(client, tasks: Sequence[Task], on_done: Callable[[int, Result], None] | None) -> list[Result]:
    """One Dask task per task (never merged: ``pure=False``; larger logs get a higher
    priority), gathered as they finish; a task whose worker died is that task's
    :class:`RunFailure`."""
    from dask.distributed import as_completed

    sizes = [_size(t.log) for t in tasks]  # the largest logs first: fewer idle workers at the end
    futures = [client.submit(_run_task, t, key=f"fieldeval-run-{i}-{t.out}", pure=False, priority=sizes[i])
               for i, t in enumerate(tasks)]
    index = {f.key: i for i, f in enumerate(futures)}
    return _gather(as_completed(futures), lambda fut: index[fut.key], tasks, on_done,
                   "Dask task failed on the cluster")


def _gather(finished, index_of: Callable[[Any], int], tasks: Sequence[Task],
            on_done: Callable[[int, Result], None] | None, failed: str) -> list[Result]:
    """Results of futures in task order, taken as they finish; a future that raised (its
    worker died, or it could not be unpickled there) is that task's :class:`RunFailure`."""
    results: list[Result | None] = [None] * len(tasks)
    for fut in finished:
        i = index_of(fut)
        try:
            res = fut.result()
        except Exception as exc:
            res = RunFailure(Path(tasks[i].log), Path(tasks[i].out), f"{failed} ({type(exc).__name__}: {exc})")
        results[i] = res
        if on_done:
            on_done(i, res)
    return results  # type: ignore[return-value]


def run_logs(logs: list[str | Path], out_dir: str | Path, *, pipeline: str | None = None,
             cache_dir: str | Path | None = None, jobs: int = 1,
             on_done: Callable[[Path, Result], None] | None = None, salvage: bool = False,
             scheduler: str | None = None) -> list[Result]:
    """Replay several logs, in this process (``jobs=1``), one task per log in a
    pool of ``jobs`` local worker processes, or on the existing cluster at ``scheduler``.
    ``on_done(log, result)`` is called as each log finishes."""
    logs = [Path(p) for p in logs]
    outs = output_dirs(logs, Path(out_dir))
    tasks = [Task(str(lg), str(o), pipeline, str(cache_dir) if cache_dir else None, salvage)
             for lg, o in zip(logs, outs)]
    done = (lambda i, res: on_done(logs[i], res)) if on_done else None
    return run_tasks(tasks, jobs=jobs, scheduler=scheduler, on_done=done)
