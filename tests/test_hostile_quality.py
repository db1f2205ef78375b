"""Issue 21 (6): empty frames, a CameraInfo for another image size, and a log that is not
clean said on the terminal; each run through the real CLI on a log made by tests/hostile.py."""

from __future__ import annotations

import dataclasses

import hostile as h
import numpy as np
import pytest
from test_hostile_corpus import refused, replayed, run

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return h.short_base(tmp_path_factory.mktemp("quality") / "base.mcap")


def _every(src, dst, topic: str, change) -> h.Made:
    def edit(c: h.LogContent):
        return h._patched(c.messages, topic, lambda m: h.encode(m, change(h.decode(m)))), set()
    return h._edit(src, dst, edit, f"every {topic} message changed", with_reference=False)


def test_every_frame_empty_replays_and_reports_the_frames_skipped(base, tmp_path):
    made = _every(base, tmp_path / "empty.mcap", h.FRAMES, lambda o: dataclasses.replace(o, data=np.zeros(0, np.uint8)))
    res = run(made.path, tmp_path / "out")
    m = replayed(res)
    frames = m["data_quality"]["frames"]
    assert frames["n_decoded"] == 0 and frames["skipped"] == {"undecodable": frames["n"]}
    assert f"not clean: {frames['n']} frames skipped (data_quality)" in res.stdout


def test_camera_info_for_another_image_size_is_refused(base, tmp_path):
    made = _every(base, tmp_path / "ci.mcap", h.CAMERA_INFO, lambda o: dataclasses.replace(o, width=1_000_000, height=1_000_000))
    line = refused(run(made.path, tmp_path / "out"), h.CAMERA_INFO, "1000000x1000000", "320x240", "[rig].camera_matrix")
    assert h.FRAMES in line
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_dropped_sample_is_said_on_the_terminal(base, tmp_path):
    made = h.pressure_value(base, tmp_path / "nan.mcap", float("nan"))
    res = run(made.path, tmp_path / "out")
    replayed(res)
    warnings = [ln for ln in res.stderr.splitlines() if ln.startswith("fieldeval: warning:")]
    assert len(warnings) == 1, res.describe()
    assert h.PRESSURE in warnings[0] and "1 sample dropped (1 non_finite)" in warnings[0] and "data_quality" in warnings[0]
    summary = res.stdout.strip().splitlines()[-1]
    assert summary.endswith(" | not clean: 1 sample dropped (data_quality)"), summary
    clean = run(base, tmp_path / "clean")
    replayed(clean)
    assert "warning" not in clean.stderr and "not clean" not in clean.stdout
