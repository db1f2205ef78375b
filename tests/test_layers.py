"""The one-way layers of pyproject.toml's [tool.importlinter] contract hold (issue 14):
``lint-imports`` builds the real import graph of the installed package and checks it."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_import_layers_contract_is_kept():
    exe = Path(sys.executable).with_name("lint-imports")
    cmd = [str(exe)] if exe.exists() else [shutil.which("lint-imports") or "lint-imports"]
    if not (exe.exists() or shutil.which("lint-imports")):
        pytest.fail("lint-imports is not installed (pip install -e '.[test]' installs import-linter)")
    res = subprocess.run(cmd + ["--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
    assert "1 kept, 0 broken" in res.stdout


def test_ruff_is_clean():
    """The lint configuration of pyproject.toml ([tool.ruff]) holds over the package, the tests
    and the benchmarks."""
    exe = Path(sys.executable).with_name("ruff")
    cmd = [str(exe)] if exe.exists() else [shutil.which("ruff") or "ruff"]
    res = subprocess.run(cmd + ["check", "fieldeval", "tests", "benchmarks"], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
