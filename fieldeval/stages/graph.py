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
