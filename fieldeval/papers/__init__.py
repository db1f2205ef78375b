"""``fieldeval tables``: the papers' tables and figures regenerated from logs, one module per
paper (:mod:`.zhou2021`, :mod:`.nasir2023`).

Each table is written as Markdown, LaTeX and CSV, and all of a paper's tables together as
``tables.json``; every caption points at docs/metrics.md for the columns. Each log is
replayed into ``RUNS/<log name>`` (what ``fieldeval run LOGS --out RUNS`` writes), so
``--runs out`` after ``fieldeval run sample_logs/*.mcap --out out`` takes every stage from
that run's cache. Nothing timed goes into the tables unless asked (``timings=True``: Nasir
Table 5's frames per second, ``table5_fps``), so ``reports/`` regenerates bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ..errors import FieldevalError
from . import nasir2023, zhou2021

PAPERS: dict[str, Callable[..., list[Path]]] = {"zhou2021": zhou2021.build, "nasir2023": nasir2023.build}


def build_paper_tables(paper: str, out_dir: str | Path, *, logs: list[str] | None = None,
                       runs_dir: str | Path | None = None, progress: bool = True,
                       timings: bool = False) -> list[Path]:
    """Run the paper's logs (default: the committed sample logs) into ``runs_dir/<log name>``
    (default ``<out_dir>/../.runs/<paper>``) and write its tables/figures to ``out_dir``.
    ``timings``: also the wall-clock tables (Nasir ``table5_fps``), which differ between runs."""
    if paper not in PAPERS:
        raise FieldevalError(f"unknown paper {paper!r} (known: {', '.join(PAPERS)})")
    out_dir = Path(out_dir)
    runs = Path(runs_dir) if runs_dir else out_dir.parent / ".runs" / paper
    return PAPERS[paper](out_dir, logs, runs, progress, timings)
