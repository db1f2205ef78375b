"""`fieldeval run --rerun`: a Rerun recording that Rerun itself loads, with the replay's entities."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_rerun_recording_verifies(tmp_path):
    rrd = tmp_path / "e2.rrd"
    proc = subprocess.run([sys.executable, "-m", "fieldeval.cli", "run", str(ROOT / "sample_logs" / "zhou2021_E2.mcap"),
                           "--out", str(tmp_path / "out"), "-q", "--rerun", str(rrd)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent))
    if rerun is None:
        pytest.skip("the rerun command-line tool is not installed next to this Python")
    verify = subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    stats = subprocess.run([rerun, "rrd", "stats", str(rrd)], capture_output=True, text=True).stdout
    assert "num_entity_paths" in stats
    printed = subprocess.run([rerun, "rrd", "print", str(rrd)], capture_output=True, text=True).stdout
    for entity in ("/camera/image", "/camera/image/detections", "/boom/pressure_kpa", "/field/plants", "/field/bands",
                   "/valves/replayed/0", "/valves/recorded/0"):
        assert entity in printed, entity
