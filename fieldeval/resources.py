"""Where the project's folders are: pipelines/, schemas/, models/ and sample_logs/.

schemas/ and pipelines/ live at the top of the repository; the package reaches them through
the symlinks ``fieldeval/_schemas`` and ``fieldeval/_pipelines``, which a wheel bundles
(pyproject.toml). models/ and sample_logs/ exist only in a source checkout.
"""

from __future__ import annotations

from pathlib import Path

#: The fieldeval package folder.
PACKAGE_DIR = Path(__file__).resolve().parent
#: The repository (source checkout) that holds the package.
REPOSITORY_DIR = PACKAGE_DIR.parent


def pipelines_dir() -> Path:
    """The pipelines shipped with fieldeval (the repository's pipelines/, through the
    package's ``_pipelines`` link)."""
    return PACKAGE_DIR / "_pipelines"


def schemas_dir() -> Path:
    """The schemas/ folder (installed inside the package as ``_schemas`` in a wheel, next to
    the package in a source checkout)."""
    for cand in (PACKAGE_DIR / "_schemas", REPOSITORY_DIR / "schemas"):
        if cand.is_dir():
            return cand
    raise FileNotFoundError("fieldeval's schemas/ folder was not found next to the package")


def models_dir() -> Path:
    """The repository's models/ folder (the committed detector model)."""
    return REPOSITORY_DIR / "models"


def sample_logs_dir() -> Path:
    """The repository's sample_logs/ folder (the committed simulated logs)."""
    return REPOSITORY_DIR / "sample_logs"
