"""Stage graph, content-addressed cache and the in-process executor.

A stage is a plain function decorated with :func:`stage`. Its parameters name its inputs:
``log`` (the log being replayed), ``cfg`` (the resolved pipeline; only the sections the
stage declares are hashed) and the names of upstream stages, whose outputs arrive as
``dict[str, DataFrame | dict]``. The graph is derived from the signatures (Hamilton-style),
not hand-wired. Each stage's outputs are stored under a key = sha256(stage name, stage
version, fieldeval's source code, its pipeline sections, the keys of its inputs); a stage
whose key is unchanged is loaded from the cache instead of run (DVC-style). The runner knows nothing about sprayers.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import shutil
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

import pandas as pd

from .io import dumps_json, write_json, write_parquet

Outputs = dict[str, Any]  # table name -> DataFrame, or a JSON-able dict


@dataclass(frozen=True)
class Stage:
    name: str
    version: int
    sections: tuple[str, ...]
    func: Callable[..., Outputs]
    inputs: tuple[str, ...]  # upstream stage names


def stage(version: int, sections: tuple[str, ...] = ()):
    """Declare a pipeline stage. ``sections`` = the pipeline sections its result depends on."""

    def wrap(func: Callable[..., Outputs]) -> Stage:
        names = tuple(p for p in inspect.signature(func).parameters if p not in ("log", "cfg"))
        return Stage(func.__name__, version, tuple(sections), func, names)

    return wrap


def topological(stages: list[Stage]) -> list[Stage]:
    """Order stages so that every stage comes after its inputs (stable for ties)."""
    by_name = {s.name: s for s in stages}
    done: list[Stage] = []
    seen: set[str] = set()

    def visit(s: Stage, trail: tuple[str, ...] = ()) -> None:
        if s.name in seen:
            return
        if s.name in trail:
            raise ValueError(f"stage cycle: {' -> '.join(trail + (s.name,))}")
        for dep in s.inputs:
            if dep not in by_name:
                raise ValueError(f"stage {s.name} needs unknown input {dep!r}")
            visit(by_name[dep], trail + (s.name,))
        seen.add(s.name)
        done.append(s)

    for s in stages:
        visit(s)
    return done


def file_sha256(path: Path) -> str:
    """sha256 of a file, or of a folder's files (relative names and contents, sorted)."""
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for p in files:
        if path.is_dir():
            h.update(str(p.relative_to(path)).encode() + b"\0")
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


@lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """sha256 of fieldeval's own source files: any code change invalidates cached stage
    outputs, so a forgotten version bump can never serve stale results."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


def stage_key(s: Stage, cfg: dict, input_keys: dict[str, str]) -> str:
    payload = {"stage": s.name, "version": s.version, "code": code_fingerprint(),
               "params": {sec: cfg.get(sec) for sec in s.sections}, "inputs": input_keys}
    return hashlib.sha256(dumps_json(payload).encode()).hexdigest()


def _save(outputs: Outputs, folder: Path) -> None:
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    index = {}
    for name, value in sorted(outputs.items()):
        if isinstance(value, pd.DataFrame):
            write_parquet(tmp / f"{name}.parquet", value)
            index[name] = "parquet"
        else:
            write_json(tmp / f"{name}.json", value)
            index[name] = "json"
    write_json(tmp / "_index.json", index)
    shutil.rmtree(folder, ignore_errors=True)
    tmp.rename(folder)


def _load(folder: Path) -> Outputs | None:
    index_path = folder / "_index.json"
    if not index_path.is_file():
        return None
    out: Outputs = {}
    for name, kind in json.loads(index_path.read_text()).items():
        if kind == "parquet":
            out[name] = pd.read_parquet(folder / f"{name}.parquet")
        else:
            out[name] = json.loads((folder / f"{name}.json").read_text())
    return out


@dataclass
class RunResult:
    outputs: dict[str, Outputs]
    keys: dict[str, str]
    cached: dict[str, bool]
    seconds: dict[str, float] = field(default_factory=dict)


def run_stages(stages: list[Stage], *, log: Any, log_key: str, cfg: dict, cache_dir: Path | None,
               progress: Callable[[str, str], None] | None = None) -> RunResult:
    """Run (or load from ``cache_dir``) every stage in dependency order."""
    outputs: dict[str, Outputs] = {}
    keys: dict[str, str] = {}
    cached: dict[str, bool] = {}
    seconds: dict[str, float] = {}
    for s in topological(stages):
        input_keys = {"log": log_key, **{d: keys[d] for d in s.inputs}}
        key = keys[s.name] = stage_key(s, cfg, input_keys)
        folder = cache_dir / s.name / key if cache_dir else None
        t0 = time.perf_counter()
        loaded = _load(folder) if folder else None
        if loaded is not None:
            outputs[s.name], cached[s.name] = loaded, True
        else:
            if progress:
                progress(s.name, "running")
            kwargs = {d: outputs[d] for d in s.inputs}
            params = inspect.signature(s.func).parameters
            if "log" in params:
                kwargs["log"] = log
            if "cfg" in params:
                kwargs["cfg"] = cfg
            result = s.func(**kwargs)
            if folder:
                _save(result, folder)
                result = _load(folder)  # what later stages see is exactly what a warm run sees
            outputs[s.name], cached[s.name] = result, False
        seconds[s.name] = time.perf_counter() - t0
        if progress:
            progress(s.name, "cached" if cached[s.name] else f"done in {seconds[s.name]:.2f} s")
    return RunResult(outputs, keys, cached, seconds)
