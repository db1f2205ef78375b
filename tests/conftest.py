"""Shared test set-up: where the real field photos live.

The real ARAL tobacco photos are not in the repository. ``$FIELDEVAL_SHARED_DATA`` names
the folder holding ``aral-tobacco/`` (default: ``<repo>/../shared/data``, the layout of a
clone beside the shared folder); tests that need them take the ``aral_tobacco`` fixture,
which skips visibly, naming the folder it looked in, when they are absent.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED_DATA_ENV = "FIELDEVAL_SHARED_DATA"


def shared_data_dir() -> Path:
    """``$FIELDEVAL_SHARED_DATA`` if set, else ``<repo>/../shared/data``."""
    env = os.environ.get(SHARED_DATA_ENV)
    return Path(env) if env else REPO.parent / "shared" / "data"


def aral_tobacco_dir() -> Path:
    return shared_data_dir() / "aral-tobacco"


def aral_tobacco_present() -> bool:
    d = aral_tobacco_dir()
    return (d / "images").is_dir() and (d / "labels").is_dir() and any((d / "images").glob("*.jpg"))


def skip_reason() -> str:
    return f"real ARAL tobacco photos not found under {aral_tobacco_dir()} (set {SHARED_DATA_ENV} to the folder holding aral-tobacco/)"


@pytest.fixture
def aral_tobacco() -> Path:
    """The ARAL tobacco photo folder (``images/``, ``labels/``); skips when absent."""
    if not aral_tobacco_present():
        pytest.skip(skip_reason())
    return aral_tobacco_dir()


@pytest.fixture(autouse=True)
def _in_own_folder(tmp_path, monkeypatch):
    """Every test runs in its own empty folder: nothing a test does depends on, or lands in,
    the folder pytest was started from (the clone's ``out/`` and ``out/runs.duckdb`` that
    ``make demo`` leaves, a registry in the current folder)."""
    monkeypatch.chdir(tmp_path)


#: What the tests must leave as they found it: the main job's outputs and the paper runs.
UNTOUCHED = ("out", "reports")


def _listing(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(REPO)): (p.stat().st_mtime_ns, p.stat().st_size)
            for p in root.rglob("*") if p.is_file()} if root.is_dir() else {}


@pytest.fixture(autouse=True, scope="session")
def _clone_outputs_untouched():
    """Fails the session when a test wrote into the clone's ``out/`` or ``reports/``."""
    before = {name: _listing(REPO / name) for name in UNTOUCHED}
    yield
    for name in UNTOUCHED:
        after = _listing(REPO / name)
        changed = sorted(k for k in set(before[name]) | set(after) if before[name].get(k) != after.get(k))
        assert not changed, f"tests changed the clone's {name}/: {changed[:5]}"
