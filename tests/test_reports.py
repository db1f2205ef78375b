"""reports/ must be what `fieldeval tables` makes from the committed sample logs today.

Tables (Markdown, LaTeX, CSV, tables.json) hold every figure rounded to what its
measurement supports (docs/metrics.md, "Precision of the reports"), so they come out the
same on any CPU; they are compared as text whose numbers may differ by one unit in their
last decimal (a figure on a rounding edge: tests/numeric.py), except the detector frames/s
of table5_fps (wall clock). Figures are regenerated too and must exist, but are not
compared (they are drawn from the same tables, and their pixels depend on the font stack).
Regenerate with ``fieldeval tables``. ``make test`` runs this file as another CPU would
compute (``make check-portable``: oneDNN limited to SSE4.1, numpy's optional CPU features
off, numba off); on this CPU, tests/test_readme_tour.py makes reports/ anew with the tour's
``fieldeval tables --runs out`` and compares it in the same way.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from numeric import assert_same_report_files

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
    assert_same_report_files(fresh, committed, [n for n in sorted(made) if Path(n).suffix in TEXT and n not in TIMING])
