"""Users' YOLOv5/YOLOv8-style exports (ONNX via onnxruntime, TorchScript): tiny modules
that emit those layouts, exported here, decoded end to end against hand-computed boxes."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from fieldeval.detection.detectors import load_model
from fieldeval.detection.imported import split_layout
from fieldeval.errors import FieldevalError

SIZE = 64


class FixedHead(torch.nn.Module):
    """Emits a fixed prediction table in an exporter's layout; the input's brightness
    scales the scores (so the graph really depends on the image)."""

    def __init__(self, table: np.ndarray, layout: str):
        super().__init__()
        # real exports have thousands of candidate boxes (25200 / 8400 at 640 px): pad with empty ones
        table = np.vstack([table, np.tile([[32.0, 32.0, 4.0, 4.0] + [0.0] * (table.shape[1] - 4)], (60, 1))])
        self.register_buffer("table", torch.tensor(table, dtype=torch.float32))
        self.layout = layout
        self.score_from = 4

    def forward(self, x):
        gain = (x.mean() * 2.0).clamp(0, 1)             # mid-grey image -> ~0.9
        t = self.table.clone()
        t[:, self.score_from:] = t[:, self.score_from:] * gain
        t = t.unsqueeze(0)
        return t.transpose(1, 2) if self.layout == "yolov8" else t


def _export(tmp_path, module, kind: str, names: str | None = None):
    x = torch.rand(1, 3, SIZE, SIZE)
    if kind == "onnx":
        path = tmp_path / "m.onnx"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(module, (x,), str(path), input_names=["images"], output_names=["output0"],
                              opset_version=17, dynamo=False)
        if names:
            import onnx
            m = onnx.load(str(path))
            m.metadata_props.add(key="names", value=names)
            onnx.save(m, str(path))
        return path
    path = tmp_path / "m.torchscript"
    with warnings.catch_warnings():        # torch.jit is deprecated upstream; exporters still write it
        warnings.simplefilter("ignore")
        torch.jit.trace(module, x).save(str(path))
    return path


# Image 128 x 96 -> letterbox to 64: scale 0.5, content 64 x 48, padded 8 px top and bottom.
IMAGE = np.full((96, 128, 3), 230, np.uint8)


def _image_box(cx, cy, w, h):
    """network-input centre-size box -> image x0, y0, x1, y1 (undo scale 0.5, dy 8)."""
    return [(cx - w / 2) / 0.5, (cy - h / 2 - 8) / 0.5, (cx + w / 2) / 0.5, (cy + h / 2 - 8) / 0.5]


@pytest.mark.parametrize("kind", ["onnx", "torchscript"])
def test_yolov5_layout_end_to_end(tmp_path, kind):
    table = np.array([
        # cx, cy, w, h, obj, class score
        [20, 30, 10, 8, 0.9, 0.9],     # kept: score ~0.81 * gain
        [21, 30, 10, 8, 0.8, 0.9],     # overlaps the first (IoU 0.82): suppressed by NMS
        [50, 40, 12, 12, 0.9, 0.2],    # obj x cls = 0.18: below the 0.25 threshold
        [45, 20, 6, 6, 0.7, 0.8],      # kept
    ], float)
    path = _export(tmp_path, FixedHead(table, "yolov5"), kind)
    det = load_model(path, confidence=0.25)
    assert det.input_size_px == SIZE or kind == "torchscript"
    det.input_size_px = SIZE
    out = det.detect(IMAGE)
    gain = min(1.0, IMAGE.mean() / 255 * 2)
    assert len(out) == 2
    np.testing.assert_allclose(out[0, :4], _image_box(20, 30, 10, 8), atol=1e-3)
    np.testing.assert_allclose(out[1, :4], _image_box(45, 20, 6, 6), atol=1e-3)
    np.testing.assert_allclose(out[:, 4], [0.81 * gain, 0.56 * gain], rtol=1e-5)
    assert det.classes == ["0"]


@pytest.mark.parametrize("kind", ["onnx", "torchscript"])
def test_yolov8_layout_two_classes_and_names(tmp_path, kind):
    table = np.array([
        # cx, cy, w, h, class 0, class 1 (no objectness)
        [20, 30, 10, 8, 0.1, 0.7],
        [21, 30, 10, 8, 0.6, 0.1],    # overlaps box 0 but another class: kept (per-class NMS)
        [40, 40, 4, 4, 0.05, 0.1],    # below threshold
    ], float)
    path = _export(tmp_path, FixedHead(table, "yolov8"), kind, names="{0: 'tobacco', 1: 'weed'}")
    det = load_model(path, confidence=0.25, input_size_px=SIZE)
    out = det.detect(IMAGE)
    gain = min(1.0, IMAGE.mean() / 255 * 2)
    assert out[:, 5].tolist() == [1.0, 0.0]
    np.testing.assert_allclose(out[:, 4], [0.7 * gain, 0.6 * gain], rtol=1e-5)
    np.testing.assert_allclose(out[1, :4], _image_box(21, 30, 10, 8), atol=1e-3)
    if kind == "onnx":
        assert det.classes == ["tobacco", "weed"]


def test_layout_detection_and_errors():
    v5 = np.zeros((1, 100, 6))
    v8 = np.zeros((1, 6, 100))
    assert split_layout(v5, "auto", "m")[2] == "yolov5"
    assert split_layout(v8, "auto", "m")[2] == "yolov8"
    xywh, scores, _ = split_layout(np.ones((1, 10, 7)) * 0.5, "yolov5", "m")
    assert scores.shape == (10, 2) and np.allclose(scores, 0.25)
    with pytest.raises(FieldevalError, match="m: output shape"):
        split_layout(np.zeros((2, 3, 4, 5)), "auto", "m")
    with pytest.raises(FieldevalError, match="YOLOv5 layout needs"):
        split_layout(np.zeros((1, 10, 5)), "yolov5", "m")


def test_unreadable_model_files_name_the_file(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not onnx")
    with pytest.raises(FieldevalError, match="bad.onnx: onnxruntime cannot load it"):
        load_model(bad)
    with pytest.raises(FieldevalError, match="missing.onnx: no such file"):
        load_model(tmp_path / "missing.onnx")
    ts = tmp_path / "bad.torchscript"
    ts.write_bytes(b"nope")
    with pytest.raises(FieldevalError, match="bad.torchscript: not a TorchScript file"):
        load_model(ts)


def test_torchscript_saved_as_pt_is_recognized(tmp_path):
    table = np.array([[20, 30, 10, 8, 0.9, 0.9]], float)
    ts = _export(tmp_path, FixedHead(table, "yolov5"), "torchscript")
    pt = tmp_path / "export.pt"
    ts.rename(pt)
    det = load_model(pt, confidence=0.25, input_size_px=SIZE)
    assert det.backend == "torchscript"
    np.testing.assert_allclose(det.detect(IMAGE)[0, :4], _image_box(20, 30, 10, 8), atol=1e-3)
