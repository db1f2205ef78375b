"""Running a detector network on images: letterbox, forward, decode, threshold, NMS.

:class:`GridCnnDetector` wraps a fieldeval model file; :func:`postprocess` is shared with
imported ONNX/TorchScript models (:mod:`.imported`). The result follows the detector
interface of :mod:`fieldeval.stages.detect`: ``(n, 5)`` ``x_min, y_min, x_max, y_max,
score`` in pixel-edge coordinates of the image given; :meth:`detect` adds the class.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import FieldevalError
from .boxes import Letterbox, cxcywh_to_xyxy, from_input, letterbox, nms
from .calibration import apply
from .torch_state import torch_threads

MAX_DETECTIONS = 300


def to_blob(image_bgr: np.ndarray, size_px: int) -> tuple[np.ndarray, Letterbox]:
    """Letterboxed RGB ``(1, 3, size, size)`` float32 in [0, 1] and the letterbox used."""
    boxed, lb = letterbox(image_bgr, size_px)
    return cv2.dnn.blobFromImage(boxed, 1.0 / 255.0, swapRB=True), lb


def postprocess(xywh: np.ndarray, class_scores: np.ndarray, lb: Letterbox, width_px: int, height_px: int, *,
                confidence: float, nms_iou: float, max_detections: int = MAX_DETECTIONS) -> np.ndarray:
    """``(n, 6)`` image detections ``x_min, y_min, x_max, y_max, score, class`` from
    network-input centre-size boxes and per-class scores: best class per box, score >=
    ``confidence``, NMS per class, mapped back through the letterbox."""
    scores = np.asarray(class_scores, np.float32).reshape(len(xywh), -1)
    cls = scores.argmax(1)
    best = scores[np.arange(len(scores)), cls]
    keep = best >= confidence
    if not keep.any():
        return np.zeros((0, 6))
    xyxy = cxcywh_to_xyxy(np.asarray(xywh, np.float64)[keep])
    best, cls = best[keep].astype(np.float64), cls[keep]
    order = nms(xyxy, best, nms_iou, classes=cls if scores.shape[1] > 1 else None)[:max_detections]
    boxes = from_input(xyxy[order], lb, width_px, height_px)
    ok = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
    return np.column_stack([boxes, best[order], cls[order].astype(np.float64)])[ok]


def _check_size(size_px: int, stride: int, what: str) -> int:
    size_px = int(size_px)
    if size_px < stride or size_px % stride:
        raise FieldevalError(f"{what}: input size {size_px} px must be a positive multiple of {stride}")
    return size_px


class GridCnnDetector:
    """A fieldeval model file as a detector (fused BN, eval mode, fixed thread count: ``threads``
    torch threads during each forward pass, the caller's count restored after it)."""

    def __init__(self, path: str | Path, *, input_size_px: int | None = None, confidence: float | None = None,
                 nms_iou: float | None = None, threads: int | None = None):
        import torch

        from ..io import file_sha256
        from .checkpoint import load_checkpoint
        from .detectors import model_domain
        from .model import GridDetector, fuse_conv_bn

        self.path = Path(path)
        header, state = load_checkpoint(self.path)
        self.header = header
        arch = header["arch"]
        with torch.random.fork_rng(devices=[]):   # new layers draw initial weights, replaced here: not the caller's RNG
            model = GridDetector(arch)
            try:
                model.load_state_dict(state)
            except RuntimeError as exc:
                raise FieldevalError(f"model {self.path}: weights do not fit the architecture in its header "
                                     f"({str(exc).splitlines()[0]})") from None
            self.model = fuse_conv_bn(model.eval())
        self.calibration = header.get("calibration")   # scores as probabilities (.calibration); None: raw
        self.classes = list(header["classes"])
        self.stride = int(arch["stride"])
        self.input_size_px = _check_size(input_size_px or header["input_size_px"], self.stride, f"model {self.path}")
        self.confidence = float(header.get("confidence", 0.25) if confidence is None else confidence)
        self.nms_iou = float(header.get("nms_iou", 0.45) if nms_iou is None else nms_iou)
        self.domain = model_domain(header)     # "sim", "real" or None (unknown)
        self.sha256 = file_sha256(self.path)
        self._threads = int(threads) if threads else None   # set for each forward pass only
        self.threads = self._threads or torch.get_num_threads()
        self._torch = torch

    def raw(self, blob: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Network + decoding: centre-size boxes ``(N, 4)`` and class scores ``(N, C)``,
        calibrated when the model file carries a calibration (``header["calibration"]``)."""
        from .model import decode

        torch = self._torch
        with torch_threads(self._threads), torch.inference_mode():
            out = decode(self.model(torch.from_numpy(blob)), self.model.anchors, self.stride, self.model.n_classes)[0]
        out = out.numpy()
        return out[:, :4], apply(out[:, 5:], self.calibration)

    def detect(self, image_bgr: np.ndarray, confidence: float | None = None) -> np.ndarray:
        """``(n, 6)`` detections with class (``confidence`` overrides the model's threshold)."""
        blob, lb = to_blob(image_bgr, self.input_size_px)
        xywh, scores = self.raw(blob)
        conf = self.confidence if confidence is None else confidence
        return postprocess(xywh, scores, lb, image_bgr.shape[1], image_bgr.shape[0], confidence=conf,
                           nms_iou=self.nms_iou)

    def __call__(self, image_bgr: np.ndarray) -> np.ndarray:
        return self.detect(image_bgr)[:, :5]
