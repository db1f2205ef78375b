"""Replay one log through the stage graph and write its results.

``run_log`` is what ``fieldeval run`` calls for each log. Outputs in ``out_dir``:
``metrics.json`` (deterministic, apart from its ``performance`` section), ``manifest.json``
(resolved pipeline, input hashes, package versions), and ``tables/<stage>.<table>.parquet``.
"""

from __future__ import annotations

import platform
import sys
import time
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, Callable

from . import __version__
from .config import load_pipeline, resolve_pipeline_path, shipped_pipeline
from .errors import FieldevalError, one_line_warnings
from .io import write_json, write_parquet
from .logs.reader import open_log
from .outputs import output_cache_folder, replace_folder
from .pipeline import file_sha256, run_stages
from .stages import STAGES

PACKAGES = ["numpy", "pandas", "pyarrow", "opencv-python-headless", "mcap", "mcap-ros2-support", "rosbags", "scipy"]
METRICS_SCHEMA = "fieldeval/metrics/1"


def pipeline_for_log(log, explicit: str | None) -> Path:
    """The pipeline file (absolute path): ``explicit`` (``--pipeline``) by
    :func:`~fieldeval.config.resolve_pipeline_path`, else the shipped ``pipelines/`` file
    the log's ``fieldeval`` metadata names by bare name (:func:`~fieldeval.config.shipped_pipeline`;
    the current folder never shadows it)."""
    if explicit:
        return resolve_pipeline_path(explicit)
    name = log.metadata().get("fieldeval", {}).get("pipeline")
    if not name:
        raise FieldevalError(f"{log.path}: the log names no pipeline (no 'fieldeval' metadata record with a "
                             "'pipeline' key); pass --pipeline FILE, e.g. --pipeline pipelines/zhou2021.toml")
    return shipped_pipeline(str(name), str(log.path))


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "fieldeval": __version__}
    for name in PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def run_log(log_path: str | Path, out_dir: str | Path, *, pipeline: str | None = None,
            cache_dir: str | Path | None = None, progress: Callable[[str, str], None] | None = None,
            salvage: bool = False) -> dict[str, Any]:
    """Replay and evaluate one log; returns the metrics dict that was written. A damaged log
    stops with one FieldevalError line before any stage runs (cached or not) unless
    ``salvage``: then only what survives is evaluated (``log.damage_report()``)."""
    log_path = Path(log_path)
    out_dir = Path(out_dir)
    cache = output_cache_folder(out_dir, cache_dir)  # OUT checked first: one line, before the replay
    t_start = time.perf_counter()
    with open_log(log_path, salvage=salvage) as log:
        pipe_path = pipeline_for_log(log, pipeline)
        cfg = load_pipeline(pipe_path)
        log_sha = file_sha256(log_path)
        result = run_stages(STAGES, log=log, log_key=log_sha, cfg=cfg, cache_dir=cache, progress=progress)
        log_format = log.format
    wall_s = time.perf_counter() - t_start
    evaluation = result.outputs["evaluate"]
    n_frames = int(len(result.outputs["detect"]["frames"]))
    detect_s = result.seconds["detect"]
    metrics = {
        "schema": METRICS_SCHEMA,
        "log": {"file": log_path.name, "sha256": log_sha, "format": log_format},
        "pipeline": {"name": cfg["pipeline"]["name"], "file": pipe_path.name, "sha256": file_sha256(pipe_path)},
        **evaluation["metrics"],
        "performance": {
            "note": "wall-clock figures of this run; the only section that differs between runs",
            "frames": n_frames,
            "frames_per_s": (n_frames / detect_s) if detect_s > 0 and not result.cached["detect"] else None,
            "stage_seconds": result.seconds,
            "stages_from_cache": result.cached,
            "total_seconds": wall_s,
        },
    }
    # staged next to OUT, then swapped in whole (fieldeval/outputs.py); the cache moves along
    with replace_folder(out_dir, keep=[cache]) as staged:
        tables = staged / "tables"
        for stage_name, outputs in result.outputs.items():
            for name, value in outputs.items():
                if hasattr(value, "to_parquet"):
                    write_parquet(tables / f"{stage_name}.{name}.parquet", value)
        write_json(staged / "manifest.json", {
            "fieldeval_version": __version__,
            "command": " ".join(Path(a).name if i == 0 else a for i, a in enumerate(sys.argv)),
            "log": {"path": str(log_path), "sha256": log_sha, "format": log_format},
            "pipeline": {"path": str(pipe_path), "sha256": metrics["pipeline"]["sha256"],
                         "resolved": {k: v for k, v in cfg.items() if not k.startswith("_")}},
            "stage_keys": result.keys,
            "packages": package_versions(),
        })
        write_json(staged / "metrics.json", metrics)
    return metrics


def output_dirs(logs: list[Path], out_dir: Path) -> list[Path]:
    """``out_dir`` for one log, ``out_dir/<log name>`` for several (names must differ)."""
    stems = [p.name.removesuffix(".mcap").removesuffix(".bag") for p in logs]
    if len(set(stems)) != len(stems):
        raise FieldevalError("several logs share a name; their output folders would collide: " + ", ".join(stems))
    return [out_dir] if len(logs) == 1 else [out_dir / s for s in stems]


def _run_one(log: str, out: str, pipeline: str | None, cache_dir: str | None, salvage: bool = False) -> dict:
    """One log, never raising: ``{"metrics": ...}`` or ``{"error": one line}`` (Dask task;
    its warnings print as one line in the worker too)."""
    try:
        with one_line_warnings():
            return {"metrics": run_log(log, out, pipeline=pipeline, cache_dir=cache_dir, salvage=salvage)}
    except FieldevalError as exc:
        return {"error": str(exc)}
    except Exception as exc:  # a bug, not bad input: still one line per log, the others go on
        return {"error": f"internal error ({type(exc).__name__}: {exc}); please report it"}


def run_logs(logs: list[str | Path], out_dir: str | Path, *, pipeline: str | None = None,
             cache_dir: str | Path | None = None, jobs: int = 1,
             on_done: Callable[[Path, dict], None] | None = None, salvage: bool = False) -> list[dict]:
    """Replay several logs, in this process (``jobs=1``) or as one Dask task per log on a
    local cluster of ``jobs`` worker processes. Results (``{"metrics"}`` or ``{"error"}``)
    come back in input order and are identical for any executor; one log's failure never
    stops the others. ``on_done(log, result)`` is called as each log finishes."""
    logs = [Path(p) for p in logs]
    outs = output_dirs(logs, Path(out_dir))
    args = [(str(lg), str(o), pipeline, str(cache_dir) if cache_dir else None, salvage) for lg, o in zip(logs, outs)]
    results: list[dict | None] = [None] * len(logs)
    if jobs <= 1 or len(logs) == 1:
        for i, a in enumerate(args):
            results[i] = _run_one(*a)
            if on_done:
                on_done(logs[i], results[i])
        return results  # type: ignore[return-value]
    from dask.distributed import Client, LocalCluster, as_completed

    with LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        futures = [client.submit(_run_one, *a, key=f"fieldeval-run-{i}-{a[0]}", pure=False) for i, a in enumerate(args)]
        index = {f.key: i for i, f in enumerate(futures)}
        for fut, res in as_completed(futures, with_results=True):
            i = index[fut.key]
            results[i] = res
            if on_done:
                on_done(logs[i], res)
    return results  # type: ignore[return-value]
