"""Users' detectors exported from the YOLO family: ONNX (onnxruntime) and TorchScript.

Output layouts (batch 1, boxes in network-input pixels, centre-size):

- ``yolov5`` (YOLOv5/v7 ``export.py``): ``(1, N, 5 + C)`` rows ``cx, cy, w, h, objectness,
  class scores``; score = objectness x class score.
- ``yolov8`` (Ultralytics YOLOv8/v11 ``export``): ``(1, 4 + C, N)`` columns ``cx, cy, w, h,
  class scores`` (no objectness).
- ``auto``: ``yolov8`` when the middle axis is the short one, else ``yolov5``.

Sigmoids are already applied in both exports. The input is ``(1, 3, H, W)`` float RGB in
[0, 1], letterboxed with grey 114; its size comes from the model's static input shape, or
``input_size_px``. Class names come from the ONNX metadata ``names`` (written by both
exporters), else ``classes``, else ``"0", "1", ...``.
"""

from __future__ import annotations

import ast
import warnings
from pathlib import Path

import numpy as np

from ..errors import FieldevalError
from .infer import postprocess, to_blob
from .torch_state import torch_threads

LAYOUTS = ("auto", "yolov5", "yolov8")


def split_layout(out: np.ndarray, layout: str, where: str) -> tuple[np.ndarray, np.ndarray, str]:
    """``(xywh (N, 4), class scores (N, C), layout used)`` from a raw export output."""
    a = np.asarray(out, np.float32)
    if a.ndim == 3:
        if a.shape[0] != 1:
            raise FieldevalError(f"{where}: output batch is {a.shape[0]}, expected 1")
        a = a[0]
    if a.ndim != 2:
        raise FieldevalError(f"{where}: output shape {list(np.shape(out))} is neither (1, N, 5+C) (YOLOv5) "
                             "nor (1, 4+C, N) (YOLOv8)")
    if layout == "auto":
        layout = "yolov8" if a.shape[0] < a.shape[1] else "yolov5"
    if layout == "yolov8":
        if a.shape[0] < 5:
            raise FieldevalError(f"{where}: YOLOv8 layout needs (1, 4+C, N) with C >= 1, got {list(np.shape(out))}")
        a = a.T
        return a[:, :4], a[:, 4:], layout
    if layout == "yolov5":
        if a.shape[1] < 6:
            raise FieldevalError(f"{where}: YOLOv5 layout needs (1, N, 5+C) with C >= 1, got {list(np.shape(out))}")
        return a[:, :4], a[:, 4:5] * a[:, 5:], layout
    raise FieldevalError(f"{where}: unknown output layout {layout!r} (known: {', '.join(LAYOUTS)})")


def _names(meta: dict[str, str]) -> list[str] | None:
    raw = meta.get("names")
    if not raw:
        return None
    try:
        v = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return None
    if isinstance(v, dict):
        return [str(v[k]) for k in sorted(v)]
    if isinstance(v, (list, tuple)):
        return [str(x) for x in v]
    return None


class ImportedDetector:
    """An ONNX (``.onnx``) or TorchScript (``.torchscript``, ``.pt`` saved by ``torch.jit``)
    export as a detector callable."""

    def __init__(self, path: str | Path, *, layout: str = "auto", input_size_px: int | None = None,
                 confidence: float = 0.25, nms_iou: float = 0.45, classes: list[str] | None = None,
                 threads: int | None = None):
        self.path = Path(path)
        if not self.path.is_file():
            raise FieldevalError(f"model {self.path}: no such file")
        if layout not in LAYOUTS:
            raise FieldevalError(f"model {self.path}: unknown layout {layout!r} (known: {', '.join(LAYOUTS)})")
        self.layout, self.confidence, self.nms_iou = layout, float(confidence), float(nms_iou)
        self.threads = threads
        meta: dict[str, str] = {}
        shape = None
        if self.path.suffix.lower() == ".onnx":
            import onnxruntime as ort

            opts = ort.SessionOptions()
            if threads:
                opts.intra_op_num_threads = int(threads)
                opts.inter_op_num_threads = 1
            try:
                self._session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
            except Exception as exc:
                raise FieldevalError(f"model {self.path}: onnxruntime cannot load it "
                                     f"({type(exc).__name__}: {str(exc).splitlines()[0][:200]})") from None
            inp = self._session.get_inputs()[0]
            self._input_name = inp.name
            shape = inp.shape
            meta = dict(self._session.get_modelmeta().custom_metadata_map)
            self._run = lambda blob: self._session.run(None, {self._input_name: blob})[0]
            self.backend = "onnxruntime"
        else:
            import torch

            try:
                with warnings.catch_warnings():   # torch.jit.load is deprecated upstream, still the TorchScript reader
                    warnings.simplefilter("ignore", DeprecationWarning)
                    module = torch.jit.load(str(self.path), map_location="cpu").eval()
            except Exception as exc:
                raise FieldevalError(f"model {self.path}: not a TorchScript file torch.jit.load can read "
                                     f"({type(exc).__name__}: {str(exc).splitlines()[0][:200]})") from None
            n_threads = int(threads) if threads else None   # set for each forward pass only
            self.threads = n_threads or torch.get_num_threads()

            def run(blob):
                with torch_threads(n_threads), torch.inference_mode():
                    y = module(torch.from_numpy(blob))
                if isinstance(y, (list, tuple)):
                    y = y[0]
                return y.numpy()

            self._run = run
            self.backend = "torchscript"
        size = input_size_px
        if size is None and shape is not None and len(shape) == 4 and all(isinstance(d, int) for d in shape[2:]):
            if shape[2] != shape[3]:
                raise FieldevalError(f"model {self.path}: input {shape[2]}x{shape[3]} is not square; "
                                     "fieldeval letterboxes to a square input")
            size = int(shape[2])
        if size is None:
            size = 640
        self.input_size_px = int(size)
        self.classes = classes or _names(meta)

    def detect(self, image_bgr: np.ndarray, confidence: float | None = None) -> np.ndarray:
        """``(n, 6)`` detections with class."""
        blob, lb = to_blob(image_bgr, self.input_size_px)
        xywh, scores, used = split_layout(self._run(blob), self.layout, f"model {self.path}")
        if self.classes is None:
            self.classes = [str(i) for i in range(scores.shape[1])]
        elif len(self.classes) != scores.shape[1]:
            raise FieldevalError(f"model {self.path}: {scores.shape[1]} class scores per box in the {used} layout, "
                                 f"but {len(self.classes)} class names")
        return postprocess(xywh, scores, lb, image_bgr.shape[1], image_bgr.shape[0],
                           confidence=self.confidence if confidence is None else confidence, nms_iou=self.nms_iou)

    def __call__(self, image_bgr: np.ndarray) -> np.ndarray:
        return self.detect(image_bgr)[:, :5]
