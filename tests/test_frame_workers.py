"""Frame workers and stages side by side (``fieldeval run LOG -j N``): the same outputs as one
process, on logs with frames that must be skipped (swapped stamps, a cut JPEG, an oversized
frame): byte for byte with the classical detector, from a cold and a warm cache; with the
CNN, numbers within tests/numeric.py's tolerances (a worker runs it on one torch thread,
whose oneDNN kernels may differ in the last bits)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import hostile
import pytest
from numeric import assert_runs_agree, same_bytes

from fieldeval.frames import workers
from fieldeval.run import run_log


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
    assert same_bytes(tmp_path / "one", tmp_path / "two")
    statuses = set(one.table("detect.frames")["status"])
    assert {"ok", "oversized"} <= statuses and len(statuses) >= 3       # the skipped frames went through the workers
    assert two.table("detect.detections").shape[0] > 0
    assert not any(two.metrics["performance"]["stages_from_cache"].values())
    with pytest.warns(UserWarning, match=skipped):                      # warm: every stage from the cache
        warm = run_log(faulty_log, tmp_path / "two", frame_workers=2)
    assert all(warm.metrics["performance"]["stages_from_cache"].values())
    assert same_bytes(tmp_path / "one", tmp_path / "two")


def test_a_log_cut_in_the_middle_salvages_the_same_with_two_jobs(faulty_log, tmp_path):
    """The faulty log (a stamp that jumps back, a cut JPEG, an oversized frame) cut at 60 %
    of its bytes: with --salvage, -j 2 (frame workers, control beside detect) must recover
    and judge exactly what one process does, up to the last surviving frame."""
    cut = hostile.cut(faulty_log, tmp_path / "cut.mcap", fraction=0.6).path
    with pytest.warns(UserWarning):
        one = run_log(cut, tmp_path / "one", salvage=True)
    with pytest.warns(UserWarning):
        two = run_log(cut, tmp_path / "two", salvage=True, frame_workers=2)
    assert one.metrics["data_quality"]["damage"]["damaged"] is True
    frames = one.table("detect.frames")
    with pytest.warns(UserWarning):
        whole = run_log(faulty_log, tmp_path / "whole")
    assert 0 < len(frames) < len(whole.table("detect.frames"))
    assert same_bytes(tmp_path / "one", tmp_path / "two")
    assert two.table("detect.frames")["frame_index"].max() == frames["frame_index"].max()


def test_batches_keep_log_order_and_cover_every_frame():
    batches = list(workers._batches(range(37), 16))
    assert [len(b) for b in batches] == [16, 16, 5]
    assert [x for b in batches for x in b] == list(range(37))


def test_frame_workers_setting_is_scoped():
    assert workers._WORKERS.get() == 1
    with workers.frame_workers(3):
        assert workers._WORKERS.get() == 3
    assert workers._WORKERS.get() == 1


def test_cnn_in_frame_workers_gives_the_outputs_of_one_process(tmp_path):
    """The sim-trained CNN of the nasir2023 pipeline, one torch thread per worker."""
    log = hostile.ROOT / "sample_logs" / "nasir2023_tobacco.mcap"
    one = run_log(log, tmp_path / "one")
    run_log(log, tmp_path / "two", frame_workers=2)
    assert_runs_agree(tmp_path / "one", tmp_path / "two")
    assert one.metrics["detection"]["f1"] > 0.9


def test_the_forkserver_starts_early_and_the_workers_fork_from_it():
    """``start_early`` (``fieldeval run`` calls it first) starts nothing for one worker; for
    more, a forkserver at once, the one the frame workers' pool forks from. A worker that has
    detected frames has not imported pandas (its start stays cheap): no shared object of pandas
    is mapped into it."""
    code = """
import os
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import forkserver
import cv2, numpy as np
from fieldeval.config import load_pipeline
from fieldeval.frames import workers as dw
from fieldeval.frames.detector import FrameDetector
from fieldeval.logs.frame import Frame
from fieldeval.resources import resolve_pipeline_path

dw.start_early(1)
assert forkserver._forkserver._forkserver_pid is None, "started for one worker"
dw.start_early(2)
server = forkserver._forkserver._forkserver_pid
assert server is not None and os.waitpid(server, os.WNOHANG) == (0, 0), "no forkserver running"
with ProcessPoolExecutor(max_workers=2, mp_context=dw._context()) as pool:
    parents = {f.result() for f in [pool.submit(os.getppid) for _ in range(4)]}
assert parents == {server}, (parents, server)

img = np.full((480, 640, 3), (60, 90, 120), np.uint8)
cv2.circle(img, (320, 240), 40, (40, 200, 40), -1)
jpeg = cv2.imencode(".jpg", img)[1].tobytes()
frames = [Frame(k, 10**9 + k * 10**8, 10**9 + k * 10**8, "jpeg", jpeg) for k in range(3)]
camera = {"fx": 500.0, "fy": 500.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480}
body = FrameDetector(load_pipeline(resolve_pipeline_path("zhou2021.toml")), camera)
with ProcessPoolExecutor(max_workers=1, mp_context=dw._context(), initializer=dw._init, initargs=(body,)) as pool:
    rows = pool.submit(dw._work, frames).result()
    pid = pool.submit(os.getpid).result()
    maps = open(f"/proc/{pid}/maps").read()
assert [r[0][5] for r in rows] == ["ok"] * 3 and all(len(r[1]) == 1 for r in rows), rows
assert "pandas" not in maps, [ln for ln in maps.splitlines() if "pandas" in ln][:3]
print("ok")
"""
    if not Path("/proc/self/maps").exists():
        pytest.skip("needs /proc (Linux) to see what a worker mapped")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=hostile.ROOT)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr[-2000:]


def test_the_detector_is_told_from_the_pipeline_or_the_logs_summary(tmp_path):
    """The command's early guess (for the CNN the forkserver imports torch; for the log's own
    boxes it is not started): the CNN sample log's metadata names nasir2023.toml (the CNN),
    Zhou's the classical detector, --pipeline wins; a FIFO is never opened (it would block),
    and a cut log, no log or a folder is "don't know"."""
    import os

    from fieldeval.commands.run import _detector_named

    samples = hostile.ROOT / "sample_logs"
    assert _detector_named(None, samples / "nasir2023_tobacco.mcap") == "cnn"
    assert _detector_named(None, samples / "zhou2021_E1.mcap") == "exg-otsu"
    assert _detector_named("zhou2021", samples / "nasir2023_tobacco.mcap") == "exg-otsu"
    assert _detector_named("nasir2023", samples / "zhou2021_E1.mcap") == "cnn"
    recorded = tmp_path / "recorded.toml"
    recorded.write_text('[detect]\ndetector = "recorded"\n')
    assert _detector_named(str(recorded), samples / "zhou2021_E1.mcap") == "recorded"
    os.mkfifo(tmp_path / "fifo.mcap")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes((samples / "nasir2023_tobacco.mcap").read_bytes()[:5000])
    for p in (tmp_path / "fifo.mcap", cut, tmp_path / "none.mcap", samples):
        assert _detector_named(None, p) is None, p


def test_for_the_cnn_the_workers_fork_with_torch_imported():
    """``start_early(2, cnn=True)``: the forkserver imports torch once, so a worker has it
    mapped before it has run anything (the lean server of the test above does not)."""
    code = """
import os
from concurrent.futures import ProcessPoolExecutor
from fieldeval.frames import workers as dw

dw.start_early(2, cnn=True)
dw.start_early(2)                      # the run's own call later: the running server is kept
with ProcessPoolExecutor(max_workers=1, mp_context=dw._context()) as pool:
    pid = pool.submit(os.getpid).result()
    maps = open(f"/proc/{pid}/maps").read()
print("torch" if "libtorch" in maps else "no torch")
"""
    if not Path("/proc/self/maps").exists():
        pytest.skip("needs /proc (Linux) to see what a worker mapped")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=hostile.ROOT)
    assert res.returncode == 0 and res.stdout.strip() == "torch", (res.stdout, res.stderr[-2000:])


def test_the_boom_loops_in_the_helper_process_give_the_outputs_of_one_process(faulty_log, tmp_path, monkeypatch):
    """With -j 2 every boom re-simulation (control's two controllers, volume's two runs) of
    this short log goes to the helper process (fieldeval.helper_process), as a long log's
    do: the outputs are those of one process, byte for byte."""
    from fieldeval.hydraulics import simulate

    monkeypatch.setattr(simulate, "HELPER_MIN_STEPS", 1)
    with pytest.warns(UserWarning):
        run_log(faulty_log, tmp_path / "one")
    with pytest.warns(UserWarning):
        run_log(faulty_log, tmp_path / "two", frame_workers=2)
    assert same_bytes(tmp_path / "one", tmp_path / "two")


def test_boom_loops_in_the_helper_on_a_handmade_log_with_gaps(tmp_path, monkeypatch):
    """A log the simulator did not write (tests/logfactory.py: 40 frames, the wheels and the
    boom pressure missing for half a second each, the first and the last frame included): with
    every boom loop sent to the helper process, -j 2 gives the bytes of one process."""
    import warnings

    from logfactory import write_tiny_log

    from fieldeval.hydraulics import simulate

    log = tmp_path / "tiny.mcap"
    write_tiny_log(log, n_frames=40, drop={"wheels": (1.0, 1.5), "pressure": (2.0, 2.5)})
    monkeypatch.setattr(simulate, "HELPER_MIN_STEPS", 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        one = run_log(log, tmp_path / "one")
        run_log(log, tmp_path / "two", frame_workers=2)
    assert one.metrics["control"]["resimulated"]["available"]            # the loops did run
    assert same_bytes(tmp_path / "one", tmp_path / "two")
