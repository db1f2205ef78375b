"""One place that turns a detector name or a model file into a detector object.

``exg-otsu`` (Zhou Eq 1-3, :mod:`fieldeval.stages.detect`), ``exg-improved``
(:mod:`.classical`), a fieldeval model file (``.pt``, :mod:`.checkpoint`), an ONNX export
(``.onnx``) or a TorchScript export (``.torchscript``, or a ``.pt`` that ``torch.jit``
saved). Every object has ``detect(image_bgr, confidence=None) -> (n, 6)`` (boxes, score,
class) and is callable with the ``(n, 5)`` interface of the detect stage.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from ..errors import FieldevalError

CLASSICAL = ("exg-otsu", "exg-improved")


class ClassicalDetector:
    """A classical detector (one class, no confidence threshold) with the ``detect`` API."""

    def __init__(self, name: str, fn, params: dict):
        self.name, self._fn, self.params = name, fn, params
        self.classes = ["plant"]
        self.confidence = 0.0
        self.input_size_px = None
        import cv2
        self.threads = cv2.getNumThreads()

    def detect(self, image_bgr: np.ndarray, confidence: float | None = None) -> np.ndarray:
        d = np.asarray(self._fn(image_bgr), float).reshape(-1, 5)
        if confidence:
            d = d[d[:, 4] >= confidence]
        return np.column_stack([d, np.zeros(len(d))])

    def __call__(self, image_bgr: np.ndarray) -> np.ndarray:
        return self.detect(image_bgr)[:, :5]


#: Ground size of a pixel where no camera model is given: the ARAL tobacco photos, 640 x 480
#: under a camera about 0.8 m up (0.48 m across).
PHOTO_METRES_PER_PX = 0.00075


def classical(name: str, section: dict | None = None, scale: float = 1.0,
              metres_per_px: float = PHOTO_METRES_PER_PX) -> ClassicalDetector:
    """``exg-otsu`` or ``exg-improved`` with the parameters of a pipeline ``[detect]``
    section (default: the built-in defaults), pixel sizes times ``scale``; ``exg-otsu``
    merges on flat ground of ``metres_per_px`` at full size."""
    from ..config import DEFAULTS
    from ..stages.detect import exg_otsu_detector, flat_ground
    from .classical import exg_improved_detector, params_from

    sec = {**DEFAULTS["detect"], **(section or {})}
    if name == "exg-otsu":
        p = {k: sec[k] for k in ("min_exg", "min_contrast_exg", "max_vegetation_fraction", "merge_distance_m",
                                 "merge_min_fill")}
        p["min_area_px"] = max(1, int(round(sec["min_area_px"] * scale * scale)))
        return ClassicalDetector(name, exg_otsu_detector(**p, to_ground=flat_ground(metres_per_px / scale)), p)
    if name == "exg-improved":
        p = params_from(sec, scale)
        return ClassicalDetector(name, exg_improved_detector(**p), p)
    raise FieldevalError(f"unknown classical detector {name!r} (known: {', '.join(CLASSICAL)})")


def _is_torchscript(path: Path) -> bool:
    if path.suffix.lower() in (".torchscript", ".ptl", ".jit"):
        return True
    try:
        with zipfile.ZipFile(path) as z:
            return any(n.split("/", 1)[-1].startswith("code/") for n in z.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def load_model(path: str | Path, *, input_size_px: int | None = None, confidence: float | None = None,
               nms_iou: float | None = None, threads: int | None = None, layout: str = "auto",
               classes: list[str] | None = None):
    """A model file as a detector: fieldeval ``.pt``, ONNX or TorchScript (see module doc)."""
    p = Path(path)
    if not p.is_file():
        raise FieldevalError(f"model {p}: no such file")
    if p.suffix.lower() == ".onnx" or _is_torchscript(p):
        from .imported import ImportedDetector

        return ImportedDetector(p, layout=layout, input_size_px=input_size_px,
                                confidence=0.25 if confidence is None else confidence,
                                nms_iou=0.45 if nms_iou is None else nms_iou, classes=classes, threads=threads)
    from .infer import GridCnnDetector

    return GridCnnDetector(p, input_size_px=input_size_px, confidence=confidence, nms_iou=nms_iou, threads=threads)


def build(spec: str, *, section: dict | None = None, **model_kw):
    """A classical detector by name, else a model file."""
    if spec in CLASSICAL:
        return classical(spec, section)
    return load_model(spec, **model_kw)


def pipeline_cnn(params: dict):
    """The ``cnn`` detector of a resolved pipeline ``[detect]`` section (``model`` already
    resolved to a file by :func:`fieldeval.config.load_pipeline`)."""
    if not params.get("model"):
        raise FieldevalError("[detect].detector = 'cnn' needs [detect].model (a model file)")
    return load_model(params["model"], input_size_px=params.get("input_size_px"),
                      confidence=params.get("confidence"), nms_iou=params.get("nms_iou"),
                      threads=params.get("threads", 1), layout=params.get("layout", "auto"))
