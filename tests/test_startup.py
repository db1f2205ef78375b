"""Start-up: what a fresh process imports for ``fieldeval --help`` and for a classical replay
(a property of the import graph, checked in a subprocess; the time is measured in
benchmarks/bench_replay.py, not here)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
HEAVY = ("torch", "matplotlib", "dask", "rerun")
#: Submodules reported too: the replay filters the pressure without scipy.signal (a third of a
#: second to import) for the evaluation filter at the sample logs' rates, and tunes the
#: controllers and tabulates the pump curve without scipy.optimize / scipy.interpolate.
WATCHED = ("scipy.signal", "scipy.optimize", "scipy.interpolate")


def imported_after(code: str) -> set[str]:
    """Top-level packages in sys.modules after ``code`` runs in a fresh interpreter, and the
    few submodules :data:`WATCHED` of them."""
    probe = code + ("\nimport json, sys\nprint(json.dumps(sorted({m.split('.')[0] for m in sys.modules}"
                    f" | {{m for m in sys.modules if m in {WATCHED!r}}})))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def test_building_the_parser_imports_no_heavy_package():
    mods = imported_after("from fieldeval.cli import build_parser\nbuild_parser().format_help()")
    assert "fieldeval" in mods
    assert not mods & set(HEAVY), mods & set(HEAVY)
    assert "numba" not in mods            # the hydraulics kernels import it on first use only


def test_help_runs():
    out = subprocess.run([sys.executable, "-m", "fieldeval.cli", "--help"], capture_output=True, text=True,
                         cwd=ROOT, timeout=600)
    assert out.returncode == 0 and "simulate" in out.stdout and "inspect" in out.stdout


def test_a_classical_replay_imports_no_heavy_package(tmp_path):
    code = ("from fieldeval.run import run_log\n"
            f"run_log({str(ROOT / 'sample_logs' / 'zhou2021_E2.mcap')!r}, {str(tmp_path / 'out')!r})")
    mods = imported_after(code)
    assert (tmp_path / "out" / "metrics.json").exists()     # the replay ran (zhou2021: exg-otsu)
    assert not mods & set(HEAVY), mods & set(HEAVY)
    assert not mods & set(WATCHED), mods & set(WATCHED)
    assert "numba" not in mods                                  # a short log: the Python kernels
    assert "duckdb" not in mods                                 # run_log keeps no registry


def test_the_cli_run_imports_duckdb_only_to_write_the_registry(tmp_path):
    """``fieldeval run LOG``: duckdb is not imported until the run is done and its registry
    row is written (issue 22 item 2)."""
    out = tmp_path / "out"
    code = ("import sys\nimport fieldeval.runs.registry as reg\n"
            "seen = {}\n_record = reg.record_runs\n"
            "def record_runs(*a, **k):\n"                 # what is imported when the registry is written
            "    seen['before'] = sorted(m for m in sys.modules if m.split('.')[0] == 'duckdb')\n"
            "    return _record(*a, **k)\n"
            "reg.record_runs = record_runs\n"
            "from fieldeval.cli import main\n"
            f"assert main(['run', {str(ROOT / 'sample_logs' / 'zhou2021_E1.mcap')!r}, '--out', {str(out)!r}, '-q']) == 0\n"
            "assert seen['before'] == [], seen\n")
    mods = imported_after(code)
    assert "duckdb" in mods and (out / "runs.duckdb").is_file()     # written after the run


def test_cli_option_constants_equal_their_modules():
    """The sub-command modules copy a few choices and defaults so that building the parser
    imports no numpy or scipy; the copies must stay what the modules define."""
    pytest.importorskip("scipy")
    from fieldeval.commands import detection as dcli
    from fieldeval.commands import spray as scli
    from fieldeval.detection import detectors
    from fieldeval.spray import canopy, droplets, dynamics, hits, metrics, sweep

    assert scli.PATTERNS == droplets.PATTERNS and scli.DRAG_LAWS == dynamics.DRAG_LAWS
    assert scli.CRITERIA == hits.CRITERIA and scli.DEFAULT_POINTS_PER_AREA == metrics.DEFAULT_POINTS_PER_AREA
    assert scli.PAPER_SPACING_M == canopy.PAPER_SPACING_M and scli.PAPER_HEIGHTS_M == sweep.PAPER_HEIGHTS_M
    assert scli.PAPER_DROPLET_COUNTS == sweep.PAPER_DROPLET_COUNTS and scli.PAPER_REPEATS == sweep.PAPER_REPEATS
    assert dcli.PHOTO_METRES_PER_PX == detectors.PHOTO_METRES_PER_PX
