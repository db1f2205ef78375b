"""What-if sweeps: one log replayed over a grid of pipeline keys (``fieldeval sweep``).

``--set SECTION.KEY=V1,V2,...`` (values read as TOML scalars; a bare word is a string)
gives one axis; the grid is their cartesian product, the first ``--set`` varying slowest.
Point ``i`` is replayed into ``DIR/points/<iii>/`` by :func:`fieldeval.run.run_log` with its
overrides; all points share one stage cache, ``DIR/.fieldeval-cache``, so a point re-runs
only the stages whose pipeline sections its keys change (``[evaluate]`` keys: evaluate and
the summary after it). Outputs: ``DIR/sweep.csv`` and ``DIR/sweep.parquet`` (one row per point: its
swept values, :data:`HEADLINE` metrics, run id, error), registry rows in
``DIR/runs.duckdb``, and ``DIR/plots/<metric>--<key>.png`` per headline metric and swept key.
"""

from __future__ import annotations

import itertools
import math
import re
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ..errors import FieldevalError
from ..executors import Result, Task, run_tasks
from ..run import RunFailure
from .registry import DEFAULT_NAME, flatten_metrics, record_runs, run_id

HEADLINE = ["spray_deviation.pooled_mm.RMSE", "spray_deviation.pooled_mm.AE", "correct_spray.rate",
            "chemical.saving", "detection.f1"]
POINTS = "points"
_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*\.[A-Za-z_][A-Za-z0-9_]*$")
_BARE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-/]*$")


def parse_value(text: str, where: str) -> Any:
    """A TOML scalar (number, string, boolean); a bare word (``exg-otsu``) is a string."""
    text = text.strip()
    if not text:
        raise FieldevalError(f"{where}: empty value")
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if _BARE.match(text):
            return text
        raise FieldevalError(f"{where}: {text!r} is not a TOML number, string or boolean") from None
    if isinstance(value, (dict, list)) or (isinstance(value, float) and not math.isfinite(value)):
        raise FieldevalError(f"{where}: {text!r}: expected a finite number, a string or a boolean")
    if not isinstance(value, (int, float, str, bool)):
        raise FieldevalError(f"{where}: {text!r}: expected a number, a string or a boolean (got a TOML date/time)")
    return value


def parse_set(text: str) -> tuple[str, list[Any]]:
    """``SECTION.KEY=V1,V2,...`` -> (key, values)."""
    key, eq, values = text.partition("=")
    key = key.strip()
    if not eq or not _KEY.match(key):
        raise FieldevalError(f"--set {text!r}: expected SECTION.KEY=V1,V2,... (e.g. schedule.margin_m=0.01,0.02)")
    vals = [parse_value(v, f"--set {key}") for v in values.split(",")]
    if len(set(map(repr, vals))) != len(vals):
        raise FieldevalError(f"--set {key}: a value is repeated ({values})")
    return key, vals


def grid(sets: Sequence[str]) -> tuple[list[str], list[dict[str, Any]]]:
    """The swept keys and the grid points (dicts key -> value), cartesian product in
    ``--set`` order, the first varying slowest."""
    axes = [parse_set(s) for s in sets]
    if not axes:
        raise FieldevalError("fieldeval sweep needs at least one --set SECTION.KEY=V1,V2,...")
    keys = [k for k, _ in axes]
    if len(set(keys)) != len(keys):
        raise FieldevalError(f"--set: a key is given twice ({', '.join(keys)})")
    return keys, [dict(zip(keys, combo)) for combo in itertools.product(*(v for _, v in axes))]


def check_points(log: Path, pipeline: str | None, points: list[dict[str, Any]], salvage: bool = False) -> None:
    """Load the pipeline with every point's overrides before anything runs: a bad key or
    value is one FieldevalError line naming it."""
    from ..config import load_pipeline
    from ..logs.reader import open_log
    from ..run import pipeline_for_log

    with open_log(log, salvage=salvage) as lg:
        path = pipeline_for_log(lg, pipeline)
    for point in points:
        load_pipeline(path, point)


def point_dir(out: Path, i: int) -> Path:
    return out / POINTS / f"{i:03d}"


def run_sweep(log: str | Path, sets: Sequence[str], out: str | Path, *, pipeline: str | None = None,
              jobs: int = 1, scheduler: str | None = None, salvage: bool = False,
              on_done: Callable[[int, Result], None] | None = None, plots: bool = True,
              cache_dir: str | Path | None = None) -> list[dict[str, Any]]:
    """Run the grid and write the sweep outputs (module docstring; ``cache_dir`` instead of
    ``DIR/.fieldeval-cache``); returns the table rows.
    On several workers (``jobs > 1`` or ``scheduler``) point 0 runs first, alone (in this
    process, or on the cluster), so that the others find the stages they share with it in
    the cache."""
    log, out = Path(log), Path(out)
    keys, points = grid(sets)
    check_points(log, pipeline, points, salvage)
    cache = Path(cache_dir) if cache_dir else out / ".fieldeval-cache"
    tasks = [Task(str(log), str(point_dir(out, i)), pipeline, str(cache), salvage, p) for i, p in enumerate(points)]
    parallel = scheduler is not None or (jobs > 1 and len(tasks) > 1)
    results: list[Result] = []
    if parallel:
        results += run_tasks(tasks[:1], scheduler=scheduler, on_done=on_done)
        results += run_tasks(tasks[1:], jobs=jobs, scheduler=scheduler,
                             on_done=(lambda i, r: on_done(i + 1, r)) if on_done else None)
    else:
        results = run_tasks(tasks, on_done=on_done)
    rows = sweep_rows(keys, points, results, out)
    write_sweep_table(rows, out)
    record_runs([r for r in results if not isinstance(r, RunFailure)], out / DEFAULT_NAME)
    if plots:
        plot_sweep(rows, keys, out / "plots")
    return rows


def sweep_rows(keys: list[str], points: list[dict[str, Any]], results: list[Result], out: Path) -> list[dict[str, Any]]:
    """One row per point: point, swept values, headline metrics, run id, folder, error."""
    rows = []
    for i, (point, res) in enumerate(zip(points, results)):
        row: dict[str, Any] = {"point": i, **{k: point[k] for k in keys}}
        failed = isinstance(res, RunFailure)
        flat = {} if failed else flatten_metrics(res.metrics)
        row.update({m: flat.get(m) for m in HEADLINE})
        row["run_id"] = None if failed else run_id(res.manifest["log"]["sha256"], res.manifest["pipeline"]["sha256"],
                                                     res.manifest["pipeline"].get("overrides") or {},
                                                     res.manifest["fieldeval_version"])
        row["run_dir"] = f"{POINTS}/{i:03d}" if not failed else None
        row["error"] = res.error if failed else None
        rows.append(row)
    return rows


def write_sweep_table(rows: list[dict[str, Any]], out: Path) -> None:
    """``sweep.csv`` and ``sweep.parquet`` (deterministic: no wall-clock column)."""
    import pandas as pd

    from ..io import atomic_write_text, write_parquet

    df = pd.DataFrame(rows)
    for col in df.columns:  # a swept key holding numbers and strings: strings throughout
        kinds = {type(v) for v in df[col] if v is not None}
        if len(kinds) > 1 and str in kinds:
            df[col] = df[col].map(lambda v: None if v is None else str(v))
    write_parquet(out / "sweep.parquet", df)
    atomic_write_text(out / "sweep.csv", df.to_csv(index=False, lineterminator="\n"))


def plot_sweep(rows: list[dict[str, Any]], keys: list[str], out: Path) -> list[Path]:
    """One PNG per headline metric and swept key: the metric against the key, one line
    per combination of the other swept keys (:mod:`fieldeval.report.figures` style)."""
    from .plots import plot_metric_against
    written = []
    for key in keys:
        others = [k for k in keys if k != key]
        for metric in HEADLINE:
            written.append(plot_metric_against(rows, key, metric, others, out / f"{metric}--{key}.png"))
    return written
