"""Detectors and training leave the process as they found it: torch's thread count, the
torch / numpy / ``random`` generator states and the deterministic-algorithms flag are the
same after constructing and running a detector, and after a short training."""

from __future__ import annotations

import random
import warnings

import numpy as np
import pytest
import torch
from test_detection_model import SMALL, synthetic

from fieldeval.detection.checkpoint import load_checkpoint, save_checkpoint
from fieldeval.detection.detectors import load_model
from fieldeval.detection.infer import GridCnnDetector
from fieldeval.detection.model import GridDetector, default_arch
from fieldeval.detection.torch_state import seeded_torch, torch_threads
from fieldeval.detection.train import TrainConfig, train

PROCESS_THREADS = 3   # differs from the 1 thread the detectors and the training below ask for


@pytest.fixture
def process_state():
    """Put the process in a known, non-default state; yield a function that asserts it is unchanged."""
    threads, det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(PROCESS_THREADS)
    torch.manual_seed(1234)
    np.random.seed(4321)
    random.seed(99)
    saved = (torch.random.get_rng_state().clone(), np.random.get_state(), random.getstate())

    def unchanged():
        assert torch.get_num_threads() == PROCESS_THREADS
        assert torch.are_deterministic_algorithms_enabled() is False
        assert torch.equal(torch.random.get_rng_state(), saved[0])
        np_now = np.random.get_state()
        assert np_now[0] == saved[1][0] and np.array_equal(np_now[1], saved[1][1]) and np_now[2:] == saved[1][2:]
        assert random.getstate() == saved[2]

    try:
        yield unchanged
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(det)


def _model_file(tmp_path):
    arch = default_arch(1, [[8, 8], [16, 16], [24, 24]], 64, **SMALL)
    path = tmp_path / "m.pt"
    with torch.random.fork_rng(devices=[]):   # building the file is the test's, not the detector's, business
        model = GridDetector(arch).eval()
    save_checkpoint(path, model.state_dict(), {"arch": arch, "classes": ["plant"], "input_size_px": 64})
    return path


def _tiny_config(seed: int) -> TrainConfig:
    return TrainConfig(input_size_px=64, epochs=1, batch_size=4, seed=seed, threads=1, warmup_epochs=0.5,
                       close_mosaic_epochs=0, patience_epochs=100, **SMALL)


def test_torch_threads_sets_and_restores_even_on_error():
    before = torch.get_num_threads()
    with torch_threads(before + 1):
        assert torch.get_num_threads() == before + 1
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError), torch_threads(before + 2):
        raise RuntimeError("boom")
    assert torch.get_num_threads() == before
    with torch_threads(None):
        assert torch.get_num_threads() == before


def test_seeded_torch_is_reproducible_and_scoped(process_state):
    with seeded_torch(7, 1):
        assert torch.get_num_threads() == 1 and torch.are_deterministic_algorithms_enabled()
        a = torch.rand(5)
    with seeded_torch(7, 1):
        b = torch.rand(5)
    assert torch.equal(a, b)
    process_state()


def test_grid_detector_leaves_the_process_alone(tmp_path, process_state):
    path = _model_file(tmp_path)
    det = GridCnnDetector(path, threads=1)
    assert det.threads == 1
    det.detect(synthetic(1, 0)[0].image_bgr)
    load_model(path, threads=1).detect(synthetic(1, 1)[0].image_bgr)
    process_state()


def test_torchscript_detector_leaves_the_process_alone(tmp_path, process_state):
    from test_detection_import import IMAGE, FixedHead

    table = np.array([[32.0, 32.0, 10.0, 10.0, 0.9, 0.8]])
    path = tmp_path / "m.torchscript"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.jit.trace(FixedHead(table, "yolov5"), torch.zeros(1, 3, 64, 64)).save(str(path))
    saved = (torch.random.get_rng_state().clone(), torch.get_num_threads())   # the export itself is no concern
    det = load_model(path, threads=1)
    assert det.threads == 1
    det.detect(IMAGE)
    assert torch.equal(torch.random.get_rng_state(), saved[0]) and torch.get_num_threads() == saved[1]


def test_training_leaves_the_process_alone_and_ignores_its_rng(tmp_path, process_state):
    samples = synthetic(10, 0)
    train(samples[:8], ["plant"], tmp_path / "a.pt", _tiny_config(0), val_samples=samples[8:], progress=False,
          log=lambda m: None)
    process_state()
    torch.manual_seed(5)                          # another caller state: the same weights
    np.random.seed(6)
    train(samples[:8], ["plant"], tmp_path / "b.pt", _tiny_config(0), val_samples=samples[8:], progress=False,
          log=lambda m: None)
    _, a = load_checkpoint(tmp_path / "a.pt")
    _, b = load_checkpoint(tmp_path / "b.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
