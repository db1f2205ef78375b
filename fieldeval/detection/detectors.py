"""One place that turns a detector name or a model file into a detector object.

``exg-otsu`` (Zhou Eq 1-3, :mod:`fieldeval.stages.detect`), ``exg-improved``
(:mod:`.classical`), a fieldeval model file (``.pt``, :mod:`.checkpoint`), an ONNX export
(``.onnx``) or a TorchScript export (``.torchscript``, or a ``.pt`` that ``torch.jit``
saved). Every object has ``detect(image_bgr, confidence=None) -> (n, 6)`` (boxes, score,
class) and is callable with the ``(n, 5)`` interface of the detect stage.
"""

from __future__ import annotations

import warnings
import zipfile
from pathlib import Path

import numpy as np

from ..errors import FieldevalError
from ..sections import Detect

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
#: under a camera about 0.8 m up (0.48 m across). ``fieldeval detector eval --mm-per-px``.
PHOTO_METRES_PER_PX = 0.00075


def classical(name: str, section: dict | None = None, scale: float = 1.0,
              metres_per_px: float = PHOTO_METRES_PER_PX) -> ClassicalDetector:
    """``exg-otsu`` or ``exg-improved`` with the parameters of a pipeline ``[detect]``
    section (default: the built-in defaults) for images of ``scale`` times full size, on flat
    ground of ``metres_per_px`` at full size: ``exg-otsu`` merges on it, ``exg-improved``
    converts its built-in pixel sizes to it (:func:`.classical.params_from`)."""
    from .classical import exg_improved_detector, params_from
    from .exg import exg_otsu_detector, flat_ground

    if not (np.isfinite(metres_per_px) and metres_per_px > 0):
        raise FieldevalError(f"ground scale must be a positive number of metres per pixel, got {metres_per_px!r}")
    sec = {**Detect().to_dict(), **(section or {})}
    if name == "exg-otsu":
        p = {k: sec[k] for k in ("min_exg", "min_contrast_exg", "max_vegetation_fraction", "merge_distance_m",
                                 "merge_min_fill")}
        p["min_area_px"] = max(1, int(round(sec["min_area_px"] * scale * scale)))
        return ClassicalDetector(name, exg_otsu_detector(**p, to_ground=flat_ground(metres_per_px / scale)), p)
    if name == "exg-improved":
        p = params_from(sec, scale, metres_per_px / scale)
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


# --------------------------------------------------------------------------------------
# training domain: a model trained on simulated frames only, meeting real photos

#: Training domains a fieldeval model file records in its header (``domain``).
DOMAINS = ("sim", "real")
_LOG_SUFFIXES = (".mcap", ".bag", ".db3")

#: The domain test: over the first ``SIM_CHECK_FRAMES`` frames, a sim-only model that finds
#: nothing in at least ``SIM_CHECK_EMPTY_SHARE`` of the frames in which ExG's trust test
#: (:func:`fieldeval.stages.detect.vegetation_split`) sees vegetation (and in at least
#: ``SIM_CHECK_MIN_GREEN`` of them) has most likely met real photos. Measured with
#: models/nasir2023_sim.pt at 320 px: empty in 34 of 50 ARAL photos (F1 0.07 on them),
#: against 4 of 50 frames of the simulated nasir2023 log and 3 of 48 of zhou2021_E3.
SIM_CHECK_FRAMES = 50
SIM_CHECK_EMPTY_SHARE = 0.5
SIM_CHECK_MIN_GREEN = 10
_CHECK_SIDE_PX = 160


class DomainWarning(UserWarning):
    """A model trained on simulated frames only finds (almost) nothing in frames with plants."""


def model_domain(header: dict) -> str | None:
    """The training domain of a model header: its ``domain``; for files written before it
    was recorded, ``"sim"`` when every training input was a log file (only the simulator's
    logs carry per-frame ground-truth boxes), else None (unknown)."""
    if header.get("domain") in DOMAINS:
        return header["domain"]
    data = str((header.get("training") or {}).get("data", "")).split()
    return "sim" if data and all(d.lower().endswith(_LOG_SUFFIXES) for d in data) else None


def has_vegetation(image_bgr: np.ndarray) -> bool:
    """Whether ExG's trust test (default ``[detect]`` thresholds) finds vegetation in view."""
    import cv2

    from .exg import excess_green_signed, vegetation_split

    h, w = image_bgr.shape[:2]
    s = min(1.0, _CHECK_SIDE_PX / max(h, w))
    img = image_bgr if s == 1.0 else cv2.resize(image_bgr, (max(1, round(w * s)), max(1, round(h * s))),
                                                 interpolation=cv2.INTER_AREA)
    d = Detect().to_dict()
    return vegetation_split(excess_green_signed(img), min_contrast_exg=d["min_contrast_exg"],
                            max_vegetation_fraction=d["max_vegetation_fraction"]) is not None


class DomainWatch:
    """Watches the first frames a detector sees and warns once (:class:`DomainWarning`, one
    line) when a sim-only model meets frames that look like real photos with plants (the
    test of :data:`SIM_CHECK_FRAMES`). Inactive for other detectors: costs nothing then."""

    def __init__(self, detector, where: str, *, frames: int = SIM_CHECK_FRAMES):
        self.detector_name = Path(str(getattr(detector, "path", "model"))).name
        self.where, self.limit = where, frames
        self.done = getattr(detector, "domain", None) != "sim"
        self.frames = self.green = self.green_empty = 0
        self.message: str | None = None

    @classmethod
    def of_model(cls, path: str | Path, where: str) -> DomainWatch:
        """The watch for a model file, from its header alone (no network is built); inactive
        for imported ONNX / TorchScript files (no recorded domain)."""
        from types import SimpleNamespace

        from .checkpoint import read_header

        domain = model_domain(read_header(path)) if Path(path).suffix == ".pt" else None
        return cls(SimpleNamespace(path=path, domain=domain), where)

    def see(self, image_bgr: np.ndarray, n_boxes: int) -> None:
        """Count one frame and its number of detections (at the detector's operating confidence)."""
        if not self.done:
            self.count(has_vegetation(image_bgr), n_boxes)

    def count(self, green: bool, n_boxes: int) -> None:
        """:meth:`see` with ExG's verdict on the frame already taken (:func:`has_vegetation`)."""
        if self.done:
            return
        self.frames += 1
        if green:
            self.green += 1
            self.green_empty += int(n_boxes) == 0
        if self.frames >= self.limit:
            self.finish()

    def finish(self) -> str | None:
        """Decide on the frames seen so far (once); the warning text, or None."""
        if self.done:
            return self.message
        self.done = True
        if self.green >= SIM_CHECK_MIN_GREEN and self.green_empty >= SIM_CHECK_EMPTY_SHARE * self.green:
            self.message = (f"{self.where}: model {self.detector_name} was trained on simulated frames only and "
                            f"finds no plant in {self.green_empty} of the {self.green} frames (of the first "
                            f"{self.frames}) in which ExG sees vegetation: for real photos use a model trained "
                            "on real photos (models/README.md)")
            warnings.warn(self.message, DomainWarning, stacklevel=2)
        return self.message
