"""Frame workers (``fieldeval run LOG -j N``): the same outputs as one process (numbers within
tests/numeric.py's tolerances: a worker runs the CNN on one torch thread, whose oneDNN
kernels may differ in the last bits), on logs with frames that must be skipped (swapped
stamps, a cut JPEG, an oversized frame)."""

from __future__ import annotations

import hostile
import pytest
from numeric import assert_runs_agree

from fieldeval.run import run_log
from fieldeval.stages import detect_workers


@pytest.fixture(scope="module")
def faulty_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("frame-workers")
    base = hostile.short_base(d / "base.mcap", seconds=6.0)
    swapped = hostile.swapped_frame_stamps(base, d / "swapped.mcap").path
    cut = hostile.truncated_jpeg(swapped, d / "cut.mcap").path
    return hostile.oversized_frame(cut, d / "faulty.mcap").path


def test_frame_workers_give_the_outputs_of_one_process(faulty_log, tmp_path):
    skipped = r"/camera/image/compressed: 2 frames skipped \(1 oversized, 1 stamp_went_back\)"   # and said so, in one line
    with pytest.warns(UserWarning, match=skipped):
        one = run_log(faulty_log, tmp_path / "one")
    with pytest.warns(UserWarning, match=skipped):
        two = run_log(faulty_log, tmp_path / "two", frame_workers=2)
    assert_runs_agree(tmp_path / "one", tmp_path / "two")
    statuses = set(one.table("detect.frames")["status"])
    assert {"ok", "oversized"} <= statuses and len(statuses) >= 3       # the skipped frames went through the workers
    assert two.table("detect.detections").shape[0] > 0


def test_batches_keep_log_order_and_cover_every_frame():
    batches = list(detect_workers._batches(range(37), 16))
    assert [len(b) for b in batches] == [16, 16, 5]
    assert [x for b in batches for x in b] == list(range(37))


def test_frame_workers_setting_is_scoped():
    assert detect_workers._WORKERS.get() == 1
    with detect_workers.frame_workers(3):
        assert detect_workers._WORKERS.get() == 3
    assert detect_workers._WORKERS.get() == 1


def test_cnn_in_frame_workers_gives_the_outputs_of_one_process(tmp_path):
    """The sim-trained CNN of the nasir2023 pipeline, one torch thread per worker."""
    log = hostile.ROOT / "sample_logs" / "nasir2023_tobacco.mcap"
    one = run_log(log, tmp_path / "one")
    run_log(log, tmp_path / "two", frame_workers=2)
    assert_runs_agree(tmp_path / "one", tmp_path / "two")
    assert one.metrics["detection"]["f1"] > 0.9
