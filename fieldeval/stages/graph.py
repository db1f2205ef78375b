"""The stage graph: :func:`stage` declares a stage, :func:`topological` orders them.

A stage is a plain function whose parameters name its inputs: ``log`` (the log being
replayed), ``cfg`` (the typed pipeline, in which only the sections the stage declares can be
read) and the names of upstream stages, whose outputs arrive as
``dict[str, DataFrame | dict]``. The graph is derived from the signatures (Hamilton-style),
not hand-wired; :mod:`fieldeval.pipeline` runs it with its cache.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pandas as pd

Outputs = dict[str, Any]  # table name -> DataFrame, or a JSON-able dict


@dataclass(frozen=True)
class Table:
    """A declared table output: its columns in order with their pandas dtypes ("" = any); columns whose
    name starts with ``prefix`` may follow, one per nozzle (dtype ``prefix_dtype``)."""

    columns: dict[str, str]
    optional: bool = False
    prefix: str = ""
    prefix_dtype: str = ""

    def problem(self, df: pd.DataFrame) -> str | None:
        """Why ``df`` breaks the declaration, or None. Dtypes are checked on non-empty tables
        (an empty table may not know them)."""
        names = list(df.columns)
        fixed, extra = names[:len(self.columns)], names[len(self.columns):]
        if fixed != list(self.columns) or (extra and not self.prefix) or any(
                not str(c).startswith(self.prefix) for c in extra):
            return f"columns {names}, declared {list(self.columns)}" + (f" + {self.prefix}*" if self.prefix else "")
        if len(df):
            want = {**self.columns, **dict.fromkeys(extra, self.prefix_dtype)}
            wrong = [f"{c}: {df[c].dtype} (declared {t})" for c, t in want.items() if t and str(df[c].dtype) != t]
            if wrong:
                return "dtypes " + ", ".join(wrong)
        return None


@dataclass(frozen=True)
class Record:
    """A declared JSON-able output (a dict)."""

    optional: bool = False


Output = Table | Record


@dataclass(frozen=True)
class Stage:
    name: str
    version: int
    sections: tuple[str, ...]
    func: Callable[..., Outputs]
    inputs: tuple[str, ...]  # upstream stage names
    outputs: dict[str, Output]

    def check_outputs(self, outputs: Outputs) -> None:
        """Raise StageContractError when ``outputs`` break the stage's declaration (a bug)."""
        if not self.outputs:
            return
        missing = [n for n, o in self.outputs.items() if not o.optional and n not in outputs]
        unknown = [n for n in outputs if n not in self.outputs]
        problems = [f"missing {missing}"] if missing else []
        problems += [f"undeclared {unknown}"] if unknown else []
        for name, value in outputs.items():
            decl = self.outputs.get(name)
            if isinstance(decl, Table):
                why = decl.problem(value) if isinstance(value, pd.DataFrame) else f"a {type(value).__name__}"
            elif isinstance(decl, Record):
                why = None if isinstance(value, dict) else f"a {type(value).__name__}, declared a record"
            else:
                continue
            if why:
                problems.append(f"{name}: {why}")
        if problems:
            raise StageContractError(f"stage {self.name} broke its declared outputs: " + "; ".join(problems))


class StageContractError(RuntimeError):
    """A stage returned outputs other than it declares: a bug in fieldeval, not in the input."""


def stage(version: int, sections: tuple[str, ...] = (), outputs: dict[str, Output] | None = None):
    """Declare a pipeline stage. ``sections`` = the pipeline sections its result depends on;
    ``outputs`` = its tables (:class:`Table`, columns and dtypes) and records, checked by the
    runner on every run and cache load."""

    def wrap(func: Callable[..., Outputs]) -> Stage:
        names = tuple(p for p in inspect.signature(func).parameters if p not in ("log", "cfg"))
        return Stage(func.__name__, version, tuple(sections), func, names, dict(outputs or {}))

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
