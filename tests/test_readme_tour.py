"""The README's tour runs as written, in order, in a fresh folder laid out like a clone.

The fenced ``bash`` block under "## A tour of the commands" is parsed; every line is one
command with a ``# what it produced`` comment. The quick test checks the block itself: each
``fieldeval`` sub-command exists, and every file a command reads is committed or made by an
earlier line. The slow test (``-m slow``; CI runs it) walks the block in a temporary
folder holding links to the clone's ``sample_logs/``, ``pipelines/`` and ``models/``, and
checks what the tour says the commands make. The commands that need the real photos
(``../shared/data``) run in a test of their own, which skips, naming the folder, without them.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO, aral_tobacco_present, shared_data_dir, skip_reason
from numeric import assert_close, assert_same_report_files

README = REPO / "README.md"
TOUR_HEADING = "## A tour of the commands"
PHOTOS = "../shared/data"
#: files the tour's commands read that the clone already has
COMMITTED = ("sample_logs/", "pipelines/", "models/")
#: sections of metrics.json that depend only on what was logged, not on its container format
FORMAT_FREE = ("spray_deviation", "correct_spray", "coverage", "chemical", "detection", "registration",
               "command_agreement", "control")


def tour_lines() -> list[tuple[str, str]]:
    """``(command, description)`` per line of the README tour block."""
    text = README.read_text(encoding="utf-8")
    assert TOUR_HEADING in text, f"README.md has no '{TOUR_HEADING}' section"
    block = re.search(r"```bash\n(.*?)```", text.split(TOUR_HEADING, 1)[1], re.S)
    assert block, "the tour section has no ```bash block"
    out = []
    for line in block.group(1).splitlines():
        if not line.strip():
            continue
        command, _, comment = line.partition("  # ")
        out.append((command.strip(), comment.strip()))
    return out


def needs_photos(command: str) -> bool:
    return PHOTOS in command


def clone_like(tmp: Path) -> Path:
    """``tmp/clone`` with links to the repository's inputs, and ``tmp/shared/data`` pointing at
    the shared photos when they are present (so ``../shared/data`` resolves as in a clone)."""
    clone = tmp / "clone"
    clone.mkdir()
    for name in ("sample_logs", "pipelines", "models"):
        (clone / name).symlink_to(REPO / name, target_is_directory=True)
    if aral_tobacco_present():
        (tmp / "shared").mkdir()
        (tmp / "shared" / "data").symlink_to(shared_data_dir().resolve(), target_is_directory=True)
    return clone


def run_line(command: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    proc = subprocess.run(["bash", "-c", command], cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    said = f"\n$ {command}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}"
    assert proc.returncode == 0, f"tour command failed (exit {proc.returncode}):{said}"
    assert "Traceback" not in proc.stderr, said
    raw_warnings = [ln for ln in proc.stderr.splitlines() if re.search(r"\w+Warning: ", ln)]
    assert not raw_warnings, f"warnings must print as one 'fieldeval: warning:' line:{said}"
    if not command.startswith(("head ", "rosbags-convert ")):   # fieldeval says what it made
        assert (proc.stdout + proc.stderr).strip(), f"the command printed nothing:{said}"
    return proc


def metrics(path: Path) -> dict:
    return json.loads(path.read_text())


# ---------------------------------------------------------------------------------------
# the block itself (quick)


def test_every_tour_line_says_what_it_produced():
    lines = tour_lines()
    assert len(lines) >= 20
    missing = [c for c, d in lines if not d]
    assert not missing, f"tour lines without a '  # description': {missing}"


def test_tour_commands_exist_and_inputs_come_first():
    from fieldeval.cli import _walk, build_parser

    commands = {" ".join(path) for path, _ in _walk(build_parser())}
    made: set[str] = set()
    for command, _ in tour_lines():
        line, _, redirect = command.partition(">")
        words = shlex.split(line)
        if words[0] == "fieldeval":
            sub = " ".join(words[1:3]) if " ".join(words[1:3]) in commands else words[1]
            assert sub in commands, f"README tour: no sub-command {sub!r} ({command})"
        outputs = {words[i + 1] for i, w in enumerate(words[:-1]) if w in ("--out", "--dst", "--json")}
        outputs |= set(redirect.split())
        inputs = [w for w in words[1:] if w not in outputs and w.endswith((".mcap", ".bag", ".pt", "/"))]
        for w in inputs:
            if not w.startswith(COMMITTED + (PHOTOS,)):
                assert w.rstrip("/") in made, f"README tour: {w} is read before a line makes it ({command})"
        made |= {o.rstrip("/") for o in outputs}


# ---------------------------------------------------------------------------------------
# walking it (slow)


@pytest.mark.slow
def test_readme_tour_runs_as_written(tmp_path):
    clone = clone_like(tmp_path)
    skipped = []
    for command, _ in tour_lines():
        if needs_photos(command):
            skipped.append(command)          # test_readme_tour_real_photo_commands runs these
            continue
        run_line(command, clone)
        if command.startswith("fieldeval run sample_logs/zhou2021_E3.mcap") and "--html" in command:
            page = (clone / "out" / "zhou2021_E3" / "report.html").read_text()   # "the first card explains the 227 mm plant"
            first = page[page.index('class="card"'):][:4000] if 'class="card"' in page else ""
            assert "d_l = 227.4 mm" in first and "false detections" in first, first[:600]
        if command.startswith("fieldeval run sample_logs/*.mcap"):   # "E3 now comes from its stage cache"
            e3 = metrics(clone / "out" / "zhou2021_E3" / "metrics.json")
            assert all(e3["performance"]["stages_from_cache"].values()), "E3's second replay missed its cache"

    # what the tour says the commands made
    for name in ("zhou2021_E1", "zhou2021_E2", "nasir2023_tobacco"):
        assert (clone / "out" / name / "metrics.json").is_file()
    for paper in ("zhou2021", "nasir2023"):       # `fieldeval tables --runs out` == the committed reports/
        committed = REPO / "reports" / paper
        fresh = clone / "reports" / paper
        assert sorted(p.name for p in fresh.iterdir()) == sorted(p.name for p in committed.iterdir())
        assert_same_report_files(fresh, committed, sorted(p.name for p in committed.iterdir()
                                                          if p.suffix in (".md", ".tex", ".csv", ".json")))
    assert (clone / "my_reports" / "zhou2021" / "table1.md").is_file()
    mine = metrics(clone / "my_reports" / ".runs" / "zhou2021" / "e1" / "metrics.json")
    for bag in ("my_bag", "e1_bag"):              # "same metrics as e1.mcap"
        m = metrics(clone / "out" / bag / "metrics.json")
        assert m["log"]["format"] == ("ros2-bag" if bag == "my_bag" else "ros1-bag")
        assert_close({k: m[k] for k in FORMAT_FREE}, {k: mine[k] for k in FORMAT_FREE}, f"{bag} and e1.mcap")
    damage = metrics(clone / "out" / "cut" / "metrics.json")["data_quality"]["damage"]
    assert damage["damaged"] is True
    fit = json.loads((clone / "fit.json").read_text())
    assert set(fit["optimum"]) >= {"voltage_v", "initial_pulse_ms", "hold_duty_pct", "y_ms"}
    assert sorted(p.name for p in (clone / "spray").glob("*.png")) == [
        "deposit_maps.png", "fig11_height.png", "fig11_sweep.png", "fig12_top_views.png", "fig13_views.png"]
    assert (clone / "model.pt").is_file()
    if skipped and not aral_tobacco_present():
        print(f"README tour: {len(skipped)} command(s) need the real photos and were not run: {skip_reason()}")


@pytest.mark.slow
def test_readme_tour_real_photo_commands(tmp_path, aral_tobacco):
    clone = clone_like(tmp_path)
    lines = [c for c, _ in tour_lines() if needs_photos(c)]
    assert lines, "the tour has no command on the real photos"
    for command in lines:
        proc = run_line(command, clone)
        assert "precision" in proc.stdout and "aral-tobacco" in proc.stdout, proc.stdout
