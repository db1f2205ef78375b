"""The run registry: an embedded DuckDB file with one row per run (table ``runs``).

A row is read from a run folder (``metrics.json`` + ``manifest.json``, as written by
:func:`fieldeval.run.run_log`). Columns:

- identity: ``run_id`` (:func:`run_id`), ``log_path``, ``log_sha256``, ``pipeline_path``,
  ``pipeline_sha256``, ``overrides`` (canonical JSON text, ``{}`` when none),
  ``fieldeval_version``, ``run_dir`` (absolute; its ``tables/*.parquet`` are the run's
  tables) and ``started_at`` (UTC), the only wall-clock column apart from ``performance.*``.
- every scalar of metrics.json as a column named by its dotted path
  (``spray_deviation.pooled_mm.RMSE``); a list of scalars gives one column per element
  (``correct_spray.rate_ci95.0``, ``.1``); lists of records are left out (the per-switch
  control events are the stage table ``control.events``, and a run written before control
  stage version 2 kept them in metrics.json as ``control.*.events``). The wall-clock ``performance`` section keeps its ``performance.``
  prefix, so ``"performance.%"`` columns are the only ones that differ between two runs of
  the same inputs.

Column types follow the values (BOOLEAN, BIGINT, DOUBLE, VARCHAR) and widen in that order
when a later run needs it; a metric that appears in a later run adds its column
(``ALTER TABLE ... ADD COLUMN``), and older rows hold NULL there. Names with dots must be
quoted in SQL: ``SELECT "spray_deviation.pooled_mm.RMSE" FROM runs``.

Concurrency: DuckDB lets one process at a time open a file for writing. Every access here
opens the file, does its work in one transaction and closes it; a process that finds the
file locked by another retries with a growing back-off (50 ms doubling, at most 0.2 s
apart) for up to :data:`LOCK_TIMEOUT_S`, then stops with one line.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import time
from collections.abc import Iterable, Iterator, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ..errors import FieldevalError

TABLE = "runs"
DEFAULT_NAME = "runs.duckdb"
#: how long a process waits for another one holding the registry file (seconds)
LOCK_TIMEOUT_S = 60.0
ID_LENGTH = 16

IDENTITY_COLUMNS: dict[str, str] = {
    "run_id": "VARCHAR", "log_path": "VARCHAR", "log_sha256": "VARCHAR", "pipeline_path": "VARCHAR",
    "pipeline_sha256": "VARCHAR", "overrides": "VARCHAR", "fieldeval_version": "VARCHAR",
    "started_at": "TIMESTAMP", "run_dir": "VARCHAR",
}
_TYPE_ORDER = ["BOOLEAN", "BIGINT", "DOUBLE", "VARCHAR"]


def quote(name: str) -> str:
    """``name`` as a DuckDB identifier."""
    return '"' + name.replace('"', '""') + '"'


def flatten_metrics(metrics: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Every scalar of ``metrics`` by dotted path; a list of scalars by ``path.i``; lists
    holding records or lists are left out."""
    out: dict[str, Any] = {}
    for key, value in metrics.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten_metrics(value, name + "."))
        elif isinstance(value, (list, tuple)):
            if all(not isinstance(v, (Mapping, list, tuple)) for v in value):
                out.update({f"{name}.{i}": v for i, v in enumerate(value)})
        else:
            out[name] = value
    return out


def canonical_overrides(overrides: Mapping[str, Any] | None) -> str:
    """Overrides as canonical JSON text (sorted keys, no spaces)."""
    return json.dumps(dict(overrides or {}), sort_keys=True, separators=(",", ":"))


def run_id(log_sha256: str, pipeline_sha256: str, overrides: Mapping[str, Any] | None, version: str) -> str:
    """The first 16 hex digits of sha256 over the log's sha256, the pipeline file's sha256,
    the canonical overrides JSON and the fieldeval version, NUL separated: the same inputs
    give the same id wherever and whenever they ran (a rerun replaces its row)."""
    text = "\0".join([log_sha256, pipeline_sha256, canonical_overrides(overrides), version])
    return hashlib.sha256(text.encode()).hexdigest()[:ID_LENGTH]


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FieldevalError(f"{path} does not exist (expected a run folder written by `fieldeval run`)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FieldevalError(f"{path}: cannot read it as JSON ({exc})") from None


def _started_at(run_dir: Path, manifest: Mapping[str, Any], metrics: Mapping[str, Any]) -> datetime:
    """``manifest["started_at"]`` (ISO 8601) when the run recorded one, else the time
    metrics.json was written less the run's ``performance.total_seconds``."""
    if manifest.get("started_at"):
        t = datetime.fromisoformat(str(manifest["started_at"]))
        return (t if t.tzinfo else t.replace(tzinfo=UTC)).astimezone(UTC).replace(tzinfo=None)
    total = (metrics.get("performance") or {}).get("total_seconds") or 0.0
    written = (run_dir / "metrics.json").stat().st_mtime
    return datetime.fromtimestamp(written - float(total), tz=UTC).replace(tzinfo=None)


def run_row(run_dir: str | Path) -> dict[str, Any]:
    """The registry row of one run folder (identity columns, then the flattened metrics)."""
    run_dir = Path(run_dir).resolve()
    metrics = _read_json(run_dir / "metrics.json")
    manifest = _read_json(run_dir / "manifest.json")
    try:
        log, pipe, version = manifest["log"], manifest["pipeline"], manifest["fieldeval_version"]
        overrides = pipe.get("overrides") or {}
        row = {
            "run_id": run_id(log["sha256"], pipe["sha256"], overrides, version),
            "log_path": str(log["path"]), "log_sha256": log["sha256"],
            "pipeline_path": str(pipe["path"]), "pipeline_sha256": pipe["sha256"],
            "overrides": canonical_overrides(overrides), "fieldeval_version": version,
            "started_at": _started_at(run_dir, manifest, metrics), "run_dir": str(run_dir),
        }
    except (KeyError, TypeError) as exc:
        raise FieldevalError(f"{run_dir / 'manifest.json'}: not a fieldeval manifest (missing {exc})") from None
    row.update({k: v for k, v in flatten_metrics(metrics).items() if k not in IDENTITY_COLUMNS})
    return row


def _sql_type(value: Any) -> str | None:
    if value is None:
        return None
    if isinstance(value, bool):
        return "BOOLEAN"
    if isinstance(value, int):
        return "BIGINT"
    if isinstance(value, float):
        return "DOUBLE"
    return "VARCHAR"


def _is_lock_error(exc: Exception) -> bool:
    text = str(exc).lower()
    return "lock" in text and ("conflicting" in text or "could not set lock" in text)


@contextlib.contextmanager
def connect(path: str | Path, *, read_only: bool = False, timeout_s: float = LOCK_TIMEOUT_S) -> Iterator[Any]:
    """A DuckDB connection to the registry file, retried while another process holds it
    (back-off 50 ms doubling to 0.2 s); closed on leaving."""
    import duckdb

    path = Path(path)
    if read_only and not path.is_file():
        raise FieldevalError(f"run registry {path} does not exist (written by `fieldeval run`, `fieldeval sweep` "
                             "or record_run; pass --registry FILE)")
    if not read_only:
        path.parent.mkdir(parents=True, exist_ok=True)
    delay, deadline = 0.05, time.monotonic() + timeout_s
    while True:
        try:
            con = duckdb.connect(str(path), read_only=read_only)
            break
        except duckdb.Error as exc:
            if not _is_lock_error(exc):
                raise FieldevalError(f"run registry {path}: cannot open it as a DuckDB file ({exc})") from None
            if time.monotonic() > deadline:
                raise FieldevalError(f"run registry {path}: still locked by another process after "
                                     f"{timeout_s:.0f} s") from None
            time.sleep(delay)
            delay = min(2 * delay, 0.2)
    try:
        yield con
    finally:
        con.close()


def _columns(con) -> dict[str, str]:
    rows = con.execute("SELECT column_name, data_type FROM information_schema.columns WHERE table_name = ? "
                       "ORDER BY ordinal_position", [TABLE]).fetchall()
    return {name: dtype for name, dtype in rows}


def _needed_types(rows: list[dict[str, Any]], cols: Mapping[str, str]) -> dict[str, str]:
    """Columns that ``rows`` add, or whose type must widen to hold them (BOOLEAN < BIGINT <
    DOUBLE < VARCHAR); a column seen only as NULL is DOUBLE."""
    need: dict[str, str] = {}
    for row in rows:
        for name, value in row.items():
            if name in IDENTITY_COLUMNS:
                continue
            t = _sql_type(value)
            have = need.get(name) or cols.get(name)
            if have is None:
                need[name] = t or "DOUBLE"
            elif t is not None and have in _TYPE_ORDER and _TYPE_ORDER.index(t) > _TYPE_ORDER.index(have):
                need[name] = t
    return need


def _evolve(con, rows: list[dict[str, Any]]) -> None:
    """Create the table (with every column ``rows`` need), or add the columns they bring
    (``ALTER TABLE ADD COLUMN``) and widen those whose type cannot hold a new value."""
    cols = _columns(con)
    need = _needed_types(rows, cols)
    if not cols:
        spec = {**IDENTITY_COLUMNS, **need}
        con.execute(f"CREATE TABLE {TABLE} (" + ", ".join(f"{quote(c)} {t}" for c, t in spec.items()) + ")")
        return
    for name, t in need.items():
        if name not in cols:
            con.execute(f"ALTER TABLE {TABLE} ADD COLUMN {quote(name)} {t}")
        else:
            con.execute(f"ALTER TABLE {TABLE} ALTER COLUMN {quote(name)} TYPE {t}")


def upsert_rows(rows: Iterable[dict[str, Any]], registry_path: str | Path) -> int:
    """Insert ``rows`` (``run_row`` dicts), replacing any row with the same ``run_id``, in
    one transaction; returns the number of rows written."""
    rows = list(rows)
    if not rows:
        return 0
    with connect(registry_path) as con:
        con.execute("BEGIN TRANSACTION")
        try:
            _evolve(con, rows)
            ids = list(dict.fromkeys(r["run_id"] for r in rows))
            con.execute(f"DELETE FROM {TABLE} WHERE run_id IN ({', '.join('?' * len(ids))})", ids)
            latest = {r["run_id"]: r for r in rows}            # the last row of an id wins
            batch = _arrow_rows(list(latest.values()), _columns(con))  # noqa: F841 (read by DuckDB by name)
            con.execute(f"INSERT INTO {TABLE} BY NAME SELECT * FROM batch")
            con.execute("COMMIT")
        except BaseException:
            con.execute("ROLLBACK")
            raise
    return len(latest)


_ARROW = {"BOOLEAN": ("bool_", bool), "BIGINT": ("int64", int), "DOUBLE": ("float64", float),
          "VARCHAR": ("string", str), "TIMESTAMP": ("timestamp", None)}


def _arrow_rows(rows: list[dict[str, Any]], cols: Mapping[str, str]):
    """``rows`` as a pyarrow Table typed like the registry's columns (a bulk insert; one
    INSERT per row is about 100 times slower at 400 columns)."""
    import pyarrow as pa

    names = list(dict.fromkeys(n for r in rows for n in r))
    arrays = []
    for name in names:
        kind, cast = _ARROW[cols[name]]
        typ = pa.timestamp("us") if kind == "timestamp" else getattr(pa, kind)()
        values = [r.get(name) for r in rows]
        arrays.append(pa.array([None if v is None or (isinstance(v, float) and not math.isfinite(v))
                                else (cast(v) if cast else v) for v in values], type=typ))
    return pa.Table.from_arrays(arrays, names=names)


def record_run(run_dir: str | Path, registry_path: str | Path) -> str:
    """Read one run folder (metrics.json + manifest.json) and upsert its row; returns its run id."""
    row = run_row(run_dir)
    upsert_rows([row], registry_path)
    return row["run_id"]


def record_runs(outcomes: Iterable[Any], registry_path: str | Path) -> list[str]:
    """Record every :class:`~fieldeval.run.RunOutcome` of ``outcomes`` (a
    :class:`~fieldeval.run.RunFailure` has no folder to record and is skipped), in one
    transaction; returns their run ids in order."""
    rows = [run_row(o.out_dir) for o in outcomes if hasattr(o, "metrics")]
    upsert_rows(rows, registry_path)
    return [r["run_id"] for r in rows]


def fetch(registry_path: str | Path, sql: str, params: list | None = None) -> tuple[list[str], list[tuple]]:
    """Run ``sql`` on the registry (read-only): its column names and rows, values as DuckDB
    gives them (NULL is None)."""
    import duckdb

    with connect(registry_path, read_only=True) as con:
        try:
            cur = con.execute(sql, params or [])
            rows = cur.fetchall()
        except duckdb.Error as exc:
            raise FieldevalError(f"run registry {registry_path}: {' '.join(str(exc).split())}") from None
        return [d[0] for d in (cur.description or [])], rows


def query(registry_path: str | Path, sql: str, params: list | None = None):
    """:func:`fetch` as a pandas DataFrame."""
    import pandas as pd

    names, rows = fetch(registry_path, sql, params)
    return pd.DataFrame.from_records(rows, columns=names)


def find_run(registry_path: str | Path, prefix: str) -> dict[str, Any]:
    """The row whose ``run_id`` starts with ``prefix`` (one line naming the candidates when
    none or several match)."""
    names, rows = fetch(registry_path, f"SELECT * FROM {TABLE} WHERE starts_with(run_id, ?) ORDER BY run_id",
                        [prefix])
    if len(rows) != 1:
        what = "no run" if not rows else f"{len(rows)} runs ({', '.join(r[0] for r in rows[:5])})"
        raise FieldevalError(f"run registry {registry_path}: {what} with an id starting {prefix!r}")
    return dict(zip(names, rows[0]))
