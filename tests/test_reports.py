"""reports/ must be what `fieldeval tables` makes from the committed sample logs today.

Tables (Markdown, LaTeX, CSV, tables.json) are compared byte for byte, except the
detector frames/s of table5_fps (wall clock); figures are regenerated too and must exist,
but are not compared (they are drawn from the same tables,
and their pixels depend on the font stack). Regenerate with ``fieldeval tables``.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from fieldeval.papers import PAPERS, build_paper_tables

REPORTS = Path(__file__).resolve().parent.parent / "reports"
TEXT = {".md", ".tex", ".csv", ".json"}
#: wall-clock figures (detector frames/s): regenerated, not compared
TIMING = {"table5_fps.md", "table5_fps.tex", "table5_fps.csv"}


@pytest.mark.parametrize("paper", list(PAPERS))
def test_reports_are_current(tmp_path, paper):
    fresh = tmp_path / paper
    build_paper_tables(paper, fresh, runs_dir=tmp_path / "runs", progress=False)
    committed = REPORTS / paper
    made = {p.name for p in fresh.iterdir() if p.is_file()}
    have = {p.name for p in committed.iterdir() if p.is_file()} if committed.is_dir() else set()
    assert made == have, f"reports/{paper} is stale (files differ): run `fieldeval tables`"
    stale = [n for n in sorted(made) if Path(n).suffix in TEXT and n not in TIMING
             and (fresh / n).read_bytes() != (committed / n).read_bytes()]
    assert not stale, f"reports/{paper} is stale ({', '.join(stale)}): run `fieldeval tables`"
