"""Executors: replay several logs in this process or as one Dask task per log.

Results come back as :class:`~fieldeval.run.RunOutcome` or :class:`~fieldeval.run.RunFailure`
in input order and are identical for any executor; one log's failure never stops the others.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from .errors import FieldevalError, one_line_warnings
from .run import RunFailure, RunOutcome, run_log

Result = RunOutcome | RunFailure


def output_dirs(logs: list[Path], out_dir: Path) -> list[Path]:
    """``out_dir`` for one log, ``out_dir/<log name>`` for several (names must differ)."""
    stems = [p.name.removesuffix(".mcap").removesuffix(".bag") for p in logs]
    if len(set(stems)) != len(stems):
        raise FieldevalError("several logs share a name; their output folders would collide: " + ", ".join(stems))
    return [out_dir] if len(logs) == 1 else [out_dir / s for s in stems]


def run_one(log: str, out: str, pipeline: str | None, cache_dir: str | None, salvage: bool = False) -> Result:
    """One log, never raising: its outcome, or a :class:`RunFailure` with one line (a Dask
    task; its warnings print as one line in the worker too)."""
    try:
        with one_line_warnings():
            return run_log(log, out, pipeline=pipeline, cache_dir=cache_dir, salvage=salvage)
    except FieldevalError as exc:
        return RunFailure(Path(log), Path(out), str(exc))
    except Exception as exc:  # a bug, not bad input: still one line per log, the others go on
        return RunFailure(Path(log), Path(out), f"internal error ({type(exc).__name__}: {exc}); please report it")


def run_logs(logs: list[str | Path], out_dir: str | Path, *, pipeline: str | None = None,
             cache_dir: str | Path | None = None, jobs: int = 1,
             on_done: Callable[[Path, Result], None] | None = None, salvage: bool = False) -> list[Result]:
    """Replay several logs, in this process (``jobs=1``) or as one Dask task per log on a
    local cluster of ``jobs`` worker processes. ``on_done(log, result)`` is called as each
    log finishes."""
    logs = [Path(p) for p in logs]
    outs = output_dirs(logs, Path(out_dir))
    args = [(str(lg), str(o), pipeline, str(cache_dir) if cache_dir else None, salvage) for lg, o in zip(logs, outs)]
    results: list[Result | None] = [None] * len(logs)
    if jobs <= 1 or len(logs) == 1:
        for i, a in enumerate(args):
            results[i] = run_one(*a)
            if on_done:
                on_done(logs[i], results[i])
        return results  # type: ignore[return-value]
    from dask.distributed import Client, LocalCluster, as_completed

    with LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        futures = [client.submit(run_one, *a, key=f"fieldeval-run-{i}-{a[0]}", pure=False) for i, a in enumerate(args)]
        index = {f.key: i for i, f in enumerate(futures)}
        for fut, res in as_completed(futures, with_results=True):
            i = index[fut.key]
            results[i] = res
            if on_done:
                on_done(logs[i], res)
    return results  # type: ignore[return-value]
