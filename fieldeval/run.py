"""Replay one log through the stage graph and write its results.

``run_log`` is what ``fieldeval run`` calls for each log; it returns a :class:`RunOutcome`
(metrics, manifest, tables, the typed pipeline), which the CLI, the reports and the
executors (:mod:`fieldeval.executors`) use. Outputs in ``out_dir``: ``metrics.json``
(deterministic, apart from its ``performance`` section; checked against
``schemas/metrics.schema.json`` before it is written), ``manifest.json`` (resolved pipeline,
input hashes, package versions), and ``tables/<stage>.<table>.parquet``.
"""

from __future__ import annotations

import platform
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import pandas as pd

from . import __version__
from .config import load_pipeline
from .errors import FieldevalError
from .evaluation.survey_offset import disagreement
from .frames import workers
from .helper_process import helper_process
from .io import atomic_write_bytes, file_sha256, to_jsonable, write_json
from .logs.bindings import check_bindings
from .logs.detections import detections_topic
from .logs.reader import detect_format, open_log
from .metrics import METRICS_SCHEMA_ID, not_clean, validate_metrics
from .outputs import output_cache_folder, replace_folder
from .pipeline import run_stages
from .resources import resolve_pipeline_path, shipped_pipeline
from .sections import Pipeline
from .stages import STAGES

PACKAGES = ["numpy", "pandas", "pyarrow", "opencv-python-headless", "mcap", "mcap-ros2-support", "rosbags", "scipy"]


def pipeline_for_log(log, explicit: str | None) -> Path:
    """The pipeline file (absolute path): ``explicit`` (``--pipeline``) by
    :func:`~fieldeval.resources.resolve_pipeline_path`, else the shipped ``pipelines/`` file
    the log's ``fieldeval`` metadata names by bare name (:func:`~fieldeval.resources.shipped_pipeline`;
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


@dataclass(frozen=True)
class RunOutcome:
    """One replayed log, as written to ``out_dir``: ``metrics`` (metrics.json), ``manifest``
    (manifest.json), the typed ``pipeline`` it ran with, and its tables by ``stage.table`` name
    (:meth:`table` reads one from ``tables/``)."""

    log_path: Path
    out_dir: Path
    pipeline_path: Path
    pipeline: Pipeline
    metrics: dict[str, Any]
    manifest: dict[str, Any]
    table_files: dict[str, Path] = field(default_factory=dict)

    def table(self, name: str) -> pd.DataFrame:
        """A stage table, e.g. ``evaluate.plant_deviations``."""
        if name not in self.table_files:
            raise FieldevalError(f"run {self.out_dir} has no table {name!r} (tables: {', '.join(self.table_files)})")
        return pd.read_parquet(self.table_files[name])

    def pipeline_line(self) -> str:
        """``pipeline PATH (sha256 …)``: which pipeline file the run used."""
        return f"pipeline {self.pipeline_path} (sha256 {self.metrics['pipeline']['sha256'][:12]})"


@dataclass(frozen=True)
class RunFailure:
    """A log that could not be replayed: the one-line reason (the executors' other result)."""

    log_path: Path
    out_dir: Path
    error: str


def run_log(log_path: str | Path, out_dir: str | Path, *, pipeline: str | None = None,
            cache_dir: str | Path | None = None, progress: Callable[[str, str], None] | None = None,
            salvage: bool = False, overrides: Mapping[str, Any] | None = None,
            keep: Sequence[Path] = (), frame_workers: int = 1) -> RunOutcome:
    """Replay and evaluate one log. A damaged log stops with one FieldevalError line before
    any stage runs (cached or not) unless ``salvage``: then only what survives is evaluated
    (``log.damage_report()``). ``overrides`` set pipeline keys (``{"schedule.margin_m": 0.02}``)
    over the file's; they are recorded in metrics.json and manifest.json. ``keep``: files or
    folders inside ``out_dir`` that the new results must not replace (a run registry there).
    ``frame_workers``: processes that decode and detect frames (:mod:`.frames.workers`),
    and threads on which stages whose inputs are ready run at the same time
    (:func:`~fieldeval.pipeline.run_stages`), and above one a helper process for the long
    pure-Python loops (:mod:`.helper_process`); the results do not depend on it."""
    log_path = Path(log_path)
    out_dir = Path(out_dir)
    cache = output_cache_folder(out_dir, cache_dir)  # OUT checked first: one line, before the replay
    t_start = time.perf_counter()
    # the log's sha256 on a thread beside the check at open (hashlib lets go of the GIL), once the
    # path is known to be a regular file or a bag folder (a FIFO would block it); a log refused
    # at open gives its one line without waiting for the hash
    detect_format(log_path)
    hashing = ThreadPoolExecutor(max_workers=1)
    log_sha_soon = hashing.submit(file_sha256, log_path)
    hashing.shutdown(wait=False)
    with open_log(log_path, salvage=salvage) as log:
        pipe_path = pipeline_for_log(log, pipeline)
        cfg = load_pipeline(pipe_path, overrides)
        with workers.frame_workers(frame_workers), helper_process(frame_workers > 1):
            if cfg.detect.detector != "recorded":
                workers.start_early(frame_workers)              # (fieldeval run starts it sooner)
            check_bindings(log, cfg.topics.to_dict(), cfg.rig.n_nozzles)   # before any stage, cached or not
            if cfg.detect.detector == "recorded":                      # the robot's own boxes: topic, type, layout
                detections_topic(log, cfg.topics.to_dict())
            log_sha = log_sha_soon.result()
            result = run_stages(STAGES, log=log, log_key=log_sha, cfg=cfg, cache_dir=cache, progress=progress,
                                threads=frame_workers)
        log_format = log.format
    wall_s = time.perf_counter() - t_start
    n_frames = int(len(result.outputs["detect"]["frames"]))
    detect_s = result.seconds["detect"]
    pipeline_meta = {"name": cfg.info.name, "file": pipe_path.name, "sha256": file_sha256(pipe_path)}
    if cfg.overrides:
        pipeline_meta["overrides"] = dict(cfg.overrides)
    metrics = {
        "schema": METRICS_SCHEMA_ID,
        "log": {"file": log_path.name, "sha256": log_sha, "format": log_format},
        "pipeline": pipeline_meta,
        **result.outputs["summary"]["metrics"],
        "performance": {
            "note": "wall-clock figures of this run; the only section that differs between runs",
            "frames": n_frames,
            "frames_per_s": (n_frames / detect_s) if detect_s > 0 and not result.cached["detect"] else None,
            "stage_seconds": result.seconds,
            "stages_from_cache": result.cached,
            "total_seconds": wall_s,
        },
    }
    metrics = to_jsonable(metrics)   # once: the schema check and the file see the same document
    validate_metrics(metrics, f"{out_dir / 'metrics.json'} (about to be written)")
    manifest = {
        "fieldeval_version": __version__,
        "command": " ".join(Path(a).name if i == 0 else a for i, a in enumerate(sys.argv)),
        "log": {"path": str(Path(log_path).resolve()), "sha256": log_sha, "format": log_format},
        "pipeline": {"path": str(pipe_path), "sha256": pipeline_meta["sha256"], "resolved": cfg.to_dict(),
                     **({"overrides": dict(cfg.overrides)} if cfg.overrides else {})},
        "stage_keys": result.keys,
        "packages": package_versions(),
    }
    tables = result.parquet       # the stage cache's bytes: each table is encoded once
    # staged next to OUT, then swapped in whole (fieldeval/outputs.py); the cache moves along
    with replace_folder(out_dir, keep=[cache, *keep]) as staged:
        for name, data in tables.items():
            atomic_write_bytes(staged / "tables" / f"{name}.parquet", data)
        write_json(staged / "manifest.json", manifest)
        write_json(staged / "metrics.json", metrics)
    _warn_what_the_metrics_say(log_path, out_dir, metrics)
    return RunOutcome(log_path, out_dir, pipe_path, cfg, metrics, manifest,
                      {name: out_dir / "tables" / f"{name}.parquet" for name in tables})


def _warn_what_the_metrics_say(log_path: Path, out_dir: Path, metrics: dict) -> None:
    """One warning line each, cached run or not: samples dropped or frames skipped
    (``data_quality``), a survey origin the registered plants disagree with (``survey_offset``)."""
    parts = not_clean(metrics)[2]
    if parts:
        warnings.warn(f"log {log_path}: {'; '.join(parts)}; counted in {out_dir / 'metrics.json'} data_quality "
                      "(signal_checks, frames.skipped)", stacklevel=2)
    line = disagreement(metrics.get("survey_offset", {"available": False}))
    if line:
        warnings.warn(f"log {log_path}: {line}", stacklevel=2)
