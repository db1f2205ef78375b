"""Stage graph, content-addressed cache and the in-process executor.

A stage is a plain function decorated with :func:`stage`. Its parameters name its inputs:
``log`` (the log being replayed), ``cfg`` (the typed pipeline, :class:`~fieldeval.sections.Pipeline`,
in which only the sections the stage declares can be read; they alone enter its cache key)
and the names of upstream stages, whose outputs arrive as
``dict[str, DataFrame | dict]``. The graph is derived from the signatures (Hamilton-style),
not hand-wired. Each stage's outputs are stored under a key = sha256(stage name, stage
version, fieldeval's source code, its pipeline sections, the keys of its inputs); a stage
whose key is unchanged is loaded from the cache instead of run (DVC-style). Each entry's index
records the sha256 of its files, checked on every load, so a flipped bit, a truncated file
or a garbled index is recomputed (with a one-line warning), never served. With several
threads (``fieldeval run LOG -j N``) the stages whose inputs are done run side by side, with
the outputs of one thread. The runner knows nothing about sprayers.
"""

from __future__ import annotations

import contextvars
import errno
import hashlib
import inspect
import io
import json
import os
import shutil
import socket
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import pandas as pd

from .io import compact_json_bytes, dumps_json, file_sha256, parquet_bytes, unique_name, write_new_file  # noqa: F401 - file_sha256 re-exported
from .sections import Pipeline
from .stages.graph import Outputs, Stage, stage, topological  # noqa: F401 - re-exported


@lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """sha256 of fieldeval's own source files: any code change invalidates cached stage
    outputs, so a forgotten version bump can never serve stale results."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


def stage_key(s: Stage, cfg: Pipeline, input_keys: dict[str, str]) -> str:
    payload = {"stage": s.name, "version": s.version, "code": code_fingerprint(),
               "params": {sec: cfg.section(sec).to_dict() for sec in s.sections}, "inputs": input_keys}
    return hashlib.sha256(dumps_json(payload).encode()).hexdigest()


CACHE_SCHEMA = "fieldeval/cache-entry/1"
Encoded = dict[str, tuple[str, bytes]]  # output name -> (kind "parquet" | "json", file bytes)


class CacheEntryDamaged(Exception):
    """A cache entry that exists but cannot be trusted; the message says why."""


def warn(message: str) -> None:
    """One line on stderr: what went wrong and what fieldeval does instead."""
    print(f"fieldeval: {message}", file=sys.stderr, flush=True)


def _encode(outputs: Outputs) -> Encoded:
    """A stage's outputs as the exact bytes stored in the cache (and decoded for later stages,
    cache or not, so a cold run, a warm run and a run without cache see the same values)."""
    return {name: ("parquet", parquet_bytes(value)) if isinstance(value, pd.DataFrame)
            else ("json", compact_json_bytes(value)) for name, value in sorted(outputs.items())}


def _decode(encoded: Encoded) -> Outputs:
    return {name: pd.read_parquet(io.BytesIO(data)) if kind == "parquet" else json.loads(data)
            for name, (kind, data) in encoded.items()}


def _brief(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:120]}" if text else type(exc).__name__


def _read_index(folder: Path, stage_name: str, key: str) -> dict[str, dict]:
    try:
        raw = (folder / "_index.json").read_bytes()
    except FileNotFoundError:
        raise CacheEntryDamaged("_index.json is missing") from None
    except OSError as exc:
        raise CacheEntryDamaged(f"_index.json cannot be read: {exc.strerror}") from None
    if not raw.strip():
        raise CacheEntryDamaged("_index.json is empty")
    try:
        index = json.loads(raw)
    except ValueError as exc:
        raise CacheEntryDamaged(f"_index.json is not valid JSON: {_brief(exc)}") from None
    if not (isinstance(index, dict) and index.get("schema") == CACHE_SCHEMA
            and index.get("stage") == stage_name and index.get("key") == key
            and isinstance(index.get("outputs"), dict)):
        raise CacheEntryDamaged(f"_index.json is not a {CACHE_SCHEMA} index of {stage_name}/{key[:12]}")
    return index["outputs"]


def _load(folder: Path, stage_name: str, key: str) -> Outputs | None:
    """The outputs of a verified cache entry (:func:`_load_entry`), None when there is none."""
    entry = _load_entry(folder, stage_name, key)
    return None if entry is None else entry[0]


def _load_entry(folder: Path, stage_name: str, key: str) -> tuple[Outputs, Encoded] | None:
    """A verified cache entry, decoded and as stored: None when there is none;
    ``CacheEntryDamaged`` when the folder exists but its index is missing or garbled, or a
    file is missing, unreadable, differs from the sha256 recorded when it was written, or
    fails to decode."""
    if not folder.is_dir():
        return None
    encoded: Encoded = {}
    for name, entry in sorted(_read_index(folder, stage_name, key).items()):
        if not (isinstance(entry, dict) and entry.get("kind") in ("parquet", "json")
                and entry.get("file") == f"{name}.{entry.get('kind')}" and isinstance(entry.get("sha256"), str)):
            raise CacheEntryDamaged(f"_index.json has a malformed record for {name!r}")
        try:
            data = (folder / entry["file"]).read_bytes()
        except FileNotFoundError:
            raise CacheEntryDamaged(f"{entry['file']} is missing") from None
        except OSError as exc:
            raise CacheEntryDamaged(f"{entry['file']} cannot be read: {exc.strerror}") from None
        if hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise CacheEntryDamaged(f"{entry['file']} does not match its recorded sha256 "
                                    f"({len(data)} bytes, {entry.get('bytes')} written)")
        encoded[name] = (entry["kind"], data)
    try:
        return _decode(encoded), encoded
    except Exception as exc:  # noqa: BLE001 - any decoder failure means the entry is unusable
        raise CacheEntryDamaged(f"an output fails to load: {_brief(exc)}") from None


def _index_bytes(encoded: Encoded, stage_name: str, key: str) -> bytes:
    outputs = {name: {"kind": kind, "file": f"{name}.{kind}", "sha256": hashlib.sha256(data).hexdigest(),
                      "bytes": len(data)} for name, (kind, data) in encoded.items()}
    return dumps_json({"schema": CACHE_SCHEMA, "stage": stage_name, "key": key, "outputs": outputs}).encode()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def _remove_stale_temps(stage_dir: Path, key: str) -> None:
    """Temporary folders of this entry left by writers on this host that no longer run."""
    prefix = f"{key}.tmp-{socket.gethostname()}-"
    for p in stage_dir.glob(f"{key}.tmp-*"):
        pid = p.name[len(prefix):].split("-")[0] if p.name.startswith(prefix) else ""
        if pid.isdigit() and not _pid_alive(int(pid)):
            shutil.rmtree(p, ignore_errors=True)


def _discard(folder: Path) -> None:
    """Move a damaged entry aside (atomic, so a concurrent reader never sees half of it), delete it."""
    aside = folder.with_name(unique_name(f"{folder.name}.damaged"))
    try:
        os.rename(folder, aside)
    except OSError:
        return
    shutil.rmtree(aside, ignore_errors=True)


def _save(encoded: Encoded, folder: Path, stage_name: str, key: str) -> None:
    """Store an entry: every file and an index with their sha256 go into a temporary folder
    with a unique name, which is renamed into place in one step. When another writer got
    there first and its entry verifies, that one is kept; a damaged one is replaced."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temps(folder.parent, key)
    tmp = folder.with_name(unique_name(f"{key}.tmp-{socket.gethostname()}"))
    try:
        os.mkdir(tmp)  # not mkdtemp: the entry keeps the umask's mode, not 0700
        for name, (kind, data) in encoded.items():
            write_new_file(tmp / f"{name}.{kind}", data)
        write_new_file(tmp / "_index.json", _index_bytes(encoded, stage_name, key))
        for _ in range(3):
            try:
                os.rename(tmp, folder)
                return
            except OSError as exc:
                if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                    raise
            try:
                if _load(folder, stage_name, key) is not None:
                    return  # a concurrent writer stored the same entry first
            except CacheEntryDamaged:
                _discard(folder)
        # still contested: leave the entry to the other writers, this run keeps its own result
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


class StageCache:
    """The stage cache of one run. Damaged entries are reported, discarded and recomputed; a
    cache folder that cannot be used (not a folder, not writable, disk full) is reported once
    and the run goes on without it. Never raises for anything the cache folder holds."""

    def __init__(self, root: Path | None, warn: Callable[[str], None] = warn) -> None:
        self.root, self.warn = root, warn
        self._lock = threading.Lock()   # stages may save from several threads (run_stages)
        if root is not None:
            try:
                root.mkdir(parents=True, exist_ok=True)
                write_new_file(root / unique_name(".probe"), b"").unlink()
            except OSError as exc:
                self._give_up(exc)

    def _give_up(self, exc: OSError) -> None:
        with self._lock:
            if self.root is None:
                return          # another thread's save gave up first and said so
            where = f": {exc.filename}" if exc.filename and str(exc.filename) != str(self.root) else ""
            self.warn(f"cache folder {self.root} cannot be used ({exc.strerror or exc}{where}); "
                      "running without the cache")
            self.root = None

    def load(self, stage_name: str, key: str) -> tuple[Outputs, Encoded] | None:
        """A stage's outputs and their stored bytes, or None (no entry, or a damaged one)."""
        root = self.root   # once: another thread may give the cache up meanwhile
        if root is None:
            return None
        folder = root / stage_name / key
        try:
            return _load_entry(folder, stage_name, key)
        except CacheEntryDamaged as exc:
            self.warn(f"cache entry {stage_name}/{key} is damaged ({exc}); recomputing")
            _discard(folder)
            return None
        except OSError as exc:  # e.g. a file where the stage folder should be
            self.warn(f"cache entry {stage_name}/{key} cannot be read ({exc.strerror or exc}); recomputing")
            return None

    def save(self, stage_name: str, key: str, encoded: Encoded) -> None:
        root = self.root
        if root is None:
            return
        try:
            _save(encoded, root / stage_name / key, stage_name, key)
        except OSError as exc:
            self._give_up(exc)


@dataclass
class RunResult:
    outputs: dict[str, Outputs]
    keys: dict[str, str]
    cached: dict[str, bool]
    seconds: dict[str, float] = field(default_factory=dict)
    #: "stage.table" -> the table's Parquet bytes, as the cache stores them (written once)
    parquet: dict[str, bytes] = field(default_factory=dict)


def _run_stage(s: Stage, res: RunResult, *, log: Any, cfg: Pipeline, cache: StageCache,
               progress: Callable[[str, str], None] | None) -> None:
    """Load one stage's outputs from the cache or run it on its inputs' outputs, into ``res``."""
    key = res.keys[s.name]
    t0 = time.perf_counter()
    off = [sec for sec in s.sections if getattr(cfg.section(sec), "enabled", True) is False]
    loaded = cache.load(s.name, key)
    if loaded is not None:
        decoded, encoded = loaded
        s.check_outputs(decoded)
        res.cached[s.name] = True
    else:
        if progress and not off:
            progress(s.name, "running")
        kwargs = {d: res.outputs[d] for d in s.inputs}
        params = inspect.signature(s.func).parameters
        if "log" in params:
            kwargs["log"] = log
        if "cfg" in params:
            kwargs["cfg"] = cfg.only(s.sections)
        encoded = _encode(s.func(**kwargs))
        # later stages see exactly what a warm run loads, with or without a cache
        decoded = _decode(encoded)
        s.check_outputs(decoded)   # before it is stored: a broken contract is a bug
        cache.save(s.name, key, encoded)
        res.cached[s.name] = False
    res.outputs[s.name] = decoded
    res.parquet.update((f"{s.name}.{name}", data) for name, (kind, data) in encoded.items() if kind == "parquet")
    res.seconds[s.name] = time.perf_counter() - t0
    if progress:
        progress(s.name, f"off ([{off[0]}].enabled = false)" if off else
                 "cached" if res.cached[s.name] else f"done in {res.seconds[s.name]:.2f} s")


def _one_at_a_time(progress: Callable[[str, str], None]) -> Callable[[str, str], None]:
    """``progress`` called by one thread at a time (its lines never interleave)."""
    lock = threading.Lock()

    def report(stage_name: str, state: str) -> None:
        with lock:
            progress(stage_name, state)
    return report


def _run_concurrently(order: list[Stage], run_one: Callable[[Stage], None], threads: int) -> None:
    """``run_one`` of every stage on ``threads`` threads, each stage as soon as its inputs are
    done and a thread is free (in ``order`` among those ready). The first stage to fail stops
    the run: no stage starts after it, those running finish, and its exception is raised (a
    later failure of a running stage is dropped). Each stage runs in a copy of this thread's
    context (the frame workers' setting is a ContextVar)."""
    waiting, done = list(order), set()
    running: dict[Future, Stage] = {}
    failure: BaseException | None = None
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="fieldeval-stage") as pool:
        while True:
            ready = [s for s in waiting if all(d in done for d in s.inputs)] if failure is None else []
            for s in ready[:threads - len(running)]:
                waiting.remove(s)
                running[pool.submit(contextvars.copy_context().run, run_one, s)] = s
            if not running:
                break
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in sorted(finished, key=lambda f: order.index(running[f])):
                s = running.pop(fut)
                if fut.exception() is None:
                    done.add(s.name)
                elif failure is None:
                    failure = fut.exception()
    if failure is not None:
        raise failure


def run_stages(stages: list[Stage], *, log: Any, log_key: str, cfg: Pipeline, cache_dir: Path | None,
               progress: Callable[[str, str], None] | None = None, threads: int = 1) -> RunResult:
    """Run (or load from ``cache_dir``) every stage after its inputs. Cache entries are
    verified on load (see :class:`StageCache`); a bad cache never stops a run. Each stage's
    ``cfg`` is ``cfg.only(stage.sections)``: it can read no section its cache key misses.
    ``threads > 1``: stages whose inputs are done run at the same time, on that many threads
    (:func:`_run_concurrently`; ``fieldeval run LOG -j N``), with the same outputs as one."""
    order = topological(stages)
    res = RunResult({}, {}, {}, {})
    for s in order:   # keys need only the inputs' keys: all of them before any stage runs
        res.keys[s.name] = stage_key(s, cfg, {"log": log_key, **{d: res.keys[d] for d in s.inputs}})
    cache = StageCache(cache_dir)
    if progress is not None and threads > 1:
        progress = _one_at_a_time(progress)

    def run_one(s: Stage) -> None:
        _run_stage(s, res, log=log, cfg=cfg, cache=cache, progress=progress)

    if threads > 1:
        _run_concurrently(order, run_one, threads)
    else:
        for s in order:
            run_one(s)
    res.outputs = {s.name: res.outputs[s.name] for s in order}   # in stage order, however they finished
    res.cached = {s.name: res.cached[s.name] for s in order}
    res.seconds = {s.name: res.seconds[s.name] for s in order}
    res.parquet = {f"{s.name}.{n}": res.parquet[f"{s.name}.{n}"] for s in order for n in res.outputs[s.name]
                   if f"{s.name}.{n}" in res.parquet}
    return res
