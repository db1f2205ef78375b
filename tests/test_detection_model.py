"""The grid detector: decoding by hand, target assignment, checkpoints (weights only),
deterministic training, and that a few dozen steps learn a synthetic plant."""

from __future__ import annotations

import argparse
import io

import cv2
import numpy as np
import pytest
import torch

from fieldeval.detection.augment import AugmentConfig, augment
from fieldeval.detection.checkpoint import half_rounded, load_checkpoint, read_header, save_checkpoint
from fieldeval.detection.data import Sample
from fieldeval.detection.infer import GridCnnDetector
from fieldeval.detection.loss import build_targets, ciou
from fieldeval.detection.model import GridDetector, decode, default_arch, fuse_conv_bn
from fieldeval.detection.train import TrainConfig, train
from fieldeval.errors import FieldevalError

SMALL = dict(widths=(4, 8, 8, 16, 16), blocks=(0, 0, 0, 1, 0))


def synthetic(n: int, seed: int, w: int = 128, h: int = 96) -> list[Sample]:
    """Brown soil with one or two green discs (plants); boxes = the discs' extents."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        img = np.empty((h, w, 3), np.uint8)
        img[:] = (50, 80, 120)
        img = cv2.add(img, rng.integers(0, 25, img.shape, dtype=np.uint8))
        boxes = []
        for _ in range(int(rng.integers(1, 3))):
            r = int(rng.integers(10, 20))
            cx, cy = int(rng.integers(r, w - r)), int(rng.integers(r, h - r))
            cv2.circle(img, (cx, cy), r, (40, 170, 60), -1)
            boxes.append([cx - r, cy - r, cx + r + 1, cy + r + 1])
        b = np.array(boxes, float)
        out.append(Sample(f"syn{i}", img, b, np.zeros(len(b), np.int64), np.zeros(len(b), bool), w, h))
    return out


def test_decode_by_hand():
    """Zero logits: sigmoid 0.5 -> centre (0.5 + cell) * stride, size = anchor,
    score = 0.5 * 0.5. A logit of +inf in tw: size (2 * 1)^2 = 4 anchors."""
    arch = default_arch(1, [[10, 20], [30, 30], [60, 40]], 64)
    raw = torch.zeros(1, 16, 2, 2)
    raw[0, 2, 1, 0] = 50.0                           # anchor 0, tw, at row 1, column 0
    out = decode(raw, torch.tensor(arch["anchors_px"]), 32, 1)[0]
    assert out.shape == (3 * 2 * 2, 6)
    first = out.reshape(3, 2, 2, 6)
    np.testing.assert_allclose(first[0, 0, 0].numpy(), [16, 16, 10, 20, 0.5, 0.25], rtol=1e-6)
    np.testing.assert_allclose(first[2, 0, 1].numpy(), [48, 16, 60, 40, 0.5, 0.25], rtol=1e-6)
    np.testing.assert_allclose(first[0, 1, 0, :4].numpy(), [16, 48, 40, 20], rtol=1e-6)


def test_output_is_s_by_s_by_5b_plus_c():
    """Nasir's 13 x 13 x 16 tensor: 416 px input, B = 3, C = 1."""
    m = GridDetector(default_arch(1, [[20, 20], [60, 60], [120, 120]], 416, **SMALL))
    assert tuple(m(torch.zeros(1, 3, 416, 416)).shape) == (1, 16, 13, 13)
    fine = GridDetector(default_arch(1, [[20, 20], [60, 60], [120, 120]], 416, **SMALL, stride=16))
    assert tuple(fine(torch.zeros(1, 3, 416, 416)).shape) == (1, 16, 26, 26)     # stride 16: twice as fine
    with pytest.raises(ValueError, match="stride"):
        default_arch(1, [[20, 20]], 416, stride=8)


def test_a_stride_16_model_trains_and_detects(tmp_path):
    cfg = TrainConfig(input_size_px=64, epochs=2, batch_size=4, seed=0, threads=1, warmup_epochs=0.5,
                      close_mosaic_epochs=0, patience_epochs=100, stride=16, **SMALL)
    samples = synthetic(10, 0)
    header = train(samples[:8], ["plant"], tmp_path / "f.pt", cfg, val_samples=samples[8:], progress=False,
                   log=lambda m: None)
    assert header["arch"]["stride"] == 16
    det = GridCnnDetector(tmp_path / "f.pt")
    assert det.stride == 16 and det.detect(samples[0].image_bgr, confidence=0.0).shape[1] == 6


def test_targets_centre_cell_and_two_neighbours():
    # a 40 x 40 box centred at (70, 20) in a 4 x 4 grid of stride 32: centre cell (2, 0);
    # frac x = 0.19 < 0.5 -> left neighbour (1, 0); frac y = 0.625 -> lower neighbour (2, 1)
    t = torch.tensor([[0, 0, 70.0, 20.0, 40.0, 40.0]])
    anchors = torch.tensor([[40.0, 40.0], [400.0, 400.0]])   # the second is > 4x off: not assigned
    b, a, gy, gx, tbox, cls = build_targets(t, anchors, 32, 4)
    cells = sorted(zip(gx.tolist(), gy.tolist()))
    assert cells == [(1, 0), (2, 0), (2, 1)] and set(a.tolist()) == {0}
    centre = [i for i in range(len(gx)) if (gx[i], gy[i]) == (2, 0)][0]
    np.testing.assert_allclose(tbox[centre].numpy(), [70 / 32 - 2, 20 / 32, 1.25, 1.25], rtol=1e-6)


def test_ciou_of_identical_boxes_is_one_and_penalizes_distance():
    a = torch.tensor([[5.0, 5.0, 2.0, 2.0]])
    assert float(ciou(a, a)) == pytest.approx(1.0, abs=1e-6)
    far = torch.tensor([[9.0, 5.0, 2.0, 2.0]])
    # no overlap, centre distance 4, enclosing box 6 x 2: CIoU = 0 - 16 / 40
    assert float(ciou(a, far)) == pytest.approx(-0.4, abs=1e-6)


def test_fused_model_gives_the_same_output():
    torch.manual_seed(0)
    m = GridDetector(default_arch(1, [[20, 20], [40, 40], [80, 80]], 64, **SMALL))
    m.train()
    m(torch.rand(4, 3, 64, 64))                      # move the BN statistics off their init
    m.eval()
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        ref = m(x)
        fused = fuse_conv_bn(m)(x)
    torch.testing.assert_close(fused, ref, rtol=1e-4, atol=1e-5)


def test_augment_keeps_boxes_on_the_plants():
    s = synthetic(4, 1)
    rng = np.random.default_rng(3)
    for k in range(20):
        img, boxes, _ = augment(s, k % 4, 96, rng, AugmentConfig(hsv_h=0, hsv_s=0, hsv_v=0))
        assert img.shape == (96, 96, 3)
        for b in boxes:
            x0, y0, x1, y1 = np.round(b).astype(int)
            crop = img[y0:y1, x0:x1].astype(int)
            exg = 2 * crop[..., 1] - crop[..., 0] - crop[..., 2]
            assert (exg > 100).mean() > 0.3             # the box sits on green pixels
        assert ((boxes >= 0) & (boxes <= 96)).all()


def test_checkpoint_round_trip_and_refuses_pickled_code(tmp_path):
    arch = default_arch(1, [[20, 20], [40, 40], [80, 80]], 64, **SMALL)
    m = GridDetector(arch)
    head = {"arch": arch, "classes": ["plant"], "input_size_px": 64}
    header, sd = load_checkpoint(save_checkpoint(tmp_path / "m.pt", m.state_dict(), head, half=False))
    assert header["classes"] == ["plant"] and header["format"] == "fieldeval-detector"
    for k, v in m.state_dict().items():
        assert torch.equal(sd[k], v)
    # float16 on disk (the default): exactly the float16-rounded weights come back, as float32
    header, sd = load_checkpoint(save_checkpoint(tmp_path / "h.pt", m.state_dict(), head))
    assert header["weights_dtype"] == "float16"
    for k, v in half_rounded(m.state_dict()).items():
        assert sd[k].dtype == v.dtype and torch.equal(sd[k], v)
    assert (tmp_path / "h.pt").stat().st_size < 0.7 * (tmp_path / "m.pt").stat().st_size   # + zip overhead

    buf = io.BytesIO()   # an arbitrary Python object in the file: weights_only loading must refuse it
    torch.save({"header": "{}", "state_dict": {}, "x": argparse.Namespace(a=1)}, buf)
    (tmp_path / "evil.pt").write_bytes(buf.getvalue())
    with pytest.raises(FieldevalError, match="evil.pt: not a fieldeval model file"):
        load_checkpoint(tmp_path / "evil.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(FieldevalError, match="junk.pt"):
        load_checkpoint(tmp_path / "junk.pt")


def test_the_header_is_read_without_torch(tmp_path):
    """read_header (the detect stage's domain watch in the main process of -j N) gives
    load_checkpoint's header without importing torch, and refuses what it refuses."""
    import subprocess
    import sys

    arch = default_arch(1, [[20, 20], [40, 40], [80, 80]], 64, **SMALL)
    path = save_checkpoint(tmp_path / "m.pt", GridDetector(arch).state_dict(),
                           {"arch": arch, "classes": ["plant"], "input_size_px": 64, "domain": "real"})
    assert read_header(path) == load_checkpoint(path)[0]
    code = ("import sys; from fieldeval.detection.checkpoint import read_header; "
            f"h = read_header({str(path)!r}); print(h['domain'], 'torch' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split() == \
        ["real", "False"]
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(FieldevalError, match="junk.pt: not a fieldeval model file"):
        read_header(tmp_path / "junk.pt")
    buf = io.BytesIO()
    torch.save({"header": '{"format": "other"}', "state_dict": {}}, buf)
    (tmp_path / "other.pt").write_bytes(buf.getvalue())
    with pytest.raises(FieldevalError, match="other.pt: header format 'other'"):
        read_header(tmp_path / "other.pt")


def _tiny_train(tmp_path, seed, name, epochs=2):
    cfg = TrainConfig(input_size_px=64, epochs=epochs, batch_size=4, seed=seed, threads=1, warmup_epochs=0.5,
                      close_mosaic_epochs=0, patience_epochs=100, **SMALL)
    samples = synthetic(10, 0)
    return train(samples[:8], ["plant"], tmp_path / name, cfg, val_samples=samples[8:], progress=False,
                 log=lambda m: None)


def test_training_is_deterministic_for_a_seed(tmp_path):
    _tiny_train(tmp_path, 0, "a.pt")
    _tiny_train(tmp_path, 0, "b.pt")
    _tiny_train(tmp_path, 1, "c.pt")
    _, a = load_checkpoint(tmp_path / "a.pt")
    _, b = load_checkpoint(tmp_path / "b.pt")
    _, c = load_checkpoint(tmp_path / "c.pt")
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_a_short_training_learns_synthetic_plants(tmp_path):
    """200 steps on synthetic discs: the model finds held-out discs (a regression check of
    loss, assignment and decoding working together)."""
    cfg = TrainConfig(input_size_px=128, epochs=100, batch_size=8, seed=0, threads=1, lr=4e-3, warmup_epochs=2,
                      close_mosaic_epochs=10, patience_epochs=100, widths=(8, 16, 16, 32, 32), blocks=(0, 0, 0, 1, 0),
                      sppf=False, augment=AugmentConfig(scale=(0.7, 1.3), shadow=0.0))
    samples = synthetic(24, 5)
    header = train(samples[:16], ["plant"], tmp_path / "m.pt", cfg, val_samples=samples[16:], progress=False,
                   log=lambda m: None)
    assert header["training"]["val_map50"] > 0.7
    det = GridCnnDetector(tmp_path / "m.pt")
    test = synthetic(6, 99)
    from fieldeval.detection.metrics import coco_map
    assert coco_map(test, [det.detect(s.image_bgr, confidence=0.001) for s in test])["map50"] > 0.8


def test_fine_tuning_starts_from_the_given_model(tmp_path):
    from fieldeval.detection.train import _init_from

    _tiny_train(tmp_path, 0, "a.pt")
    _, a = load_checkpoint(tmp_path / "a.pt")
    m = GridDetector(default_arch(1, [[5, 5], [9, 9], [15, 15]], 64, **SMALL))
    note = _init_from(m, tmp_path / "a.pt")
    assert note["tensors_loaded"] == note["tensors"] == len(a)
    assert all(torch.equal(m.state_dict()[k], a[k]) for k in a)
    other = GridDetector(default_arch(1, [[5, 5], [9, 9], [15, 15]], 64, widths=(4, 8, 8, 16, 32),
                                      blocks=SMALL["blocks"]))
    assert _init_from(other, tmp_path / "a.pt")["tensors_loaded"] < len(a)     # only the matching shapes
