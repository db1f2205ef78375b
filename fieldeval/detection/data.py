"""Detection data sets: YOLO-format folders and logs with per-frame ground-truth boxes.

A YOLO folder holds ``images/*.jpg|jpeg|png|bmp`` and ``labels/<stem>.txt``, one line per
box ``class cx cy w h`` normalized to the image size. A missing trailing newline, blank
lines and empty (or absent) label files are fine (an absent or empty file = no plant).
Class names come from ``classes.txt`` (one per line) or ``data.yaml`` (``names:``) in the
folder, else from the class ids present (``"0"``, ``"1"``, ...). Anything else that is wrong
raises FieldevalError naming the file and line.

A :class:`Sample` is one image with its boxes in pixel-edge coordinates of that image.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import FieldevalError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


class DegenerateBoxWarning(UserWarning):
    """A labelled box with zero width or height was dropped."""


@dataclass
class Sample:
    name: str                      # image file stem, or "<log stem>#<frame index>"
    image_bgr: np.ndarray | None   # decoded image (None until loaded)
    boxes_px: np.ndarray           # (n, 4) x_min, y_min, x_max, y_max, pixel edges
    classes: np.ndarray            # (n,) int
    truncated: np.ndarray          # (n,) bool: box clipped by the image border (logs only)
    width_px: int
    height_px: int
    source: str = ""               # file or log the sample came from
    group: str = ""                # scene/log the sample belongs to (splits keep groups together)
    meta: dict = field(default_factory=dict)


def read_image(path: str | Path) -> np.ndarray:
    """BGR uint8 image; FieldevalError naming the file if it is missing or does not decode."""
    p = Path(path)
    data = np.fromfile(p, np.uint8) if p.is_file() else None
    if data is None:
        raise FieldevalError(f"image {p}: no such file")
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise FieldevalError(f"image {p}: not a readable image (corrupt or unsupported format, {data.size} bytes)")
    return img


def parse_yolo_labels(text: str, where: str, width_px: int, height_px: int,
                      n_classes: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(boxes_px (n, 4), classes (n,))`` from YOLO label text. Boxes of zero width or
    height are dropped with a :class:`DegenerateBoxWarning`; coordinates may exceed [0, 1]
    by 1 % (annotation tools round), boxes are then clipped to the image."""
    boxes, classes = [], []
    for i, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 5:
            raise FieldevalError(f"{where}:{i}: expected 5 numbers 'class cx cy w h', got {len(parts)} "
                                 f"field(s): {line.strip()[:60]!r}")
        try:
            c = float(parts[0])
            cx, cy, w, h = (float(v) for v in parts[1:])
        except ValueError:
            raise FieldevalError(f"{where}:{i}: not numbers: {line.strip()[:60]!r}") from None
        if c != int(c) or c < 0 or (n_classes is not None and c >= n_classes):
            limit = f" (the data set has {n_classes} classes)" if n_classes is not None else ""
            top = "N-1" if n_classes is None else n_classes - 1
            raise FieldevalError(f"{where}:{i}: class {parts[0]!r} is not a class id 0..{top}{limit}")
        vals = np.array([cx, cy, w, h])
        if not np.isfinite(vals).all() or (vals < -0.01).any() or cx > 1.01 or cy > 1.01 or w > 1.01 or h > 1.01:
            raise FieldevalError(f"{where}:{i}: cx cy w h must be normalized to 0..1, got {parts[1:]}")
        x0, x1 = np.clip([(cx - w / 2) * width_px, (cx + w / 2) * width_px], 0, width_px)
        y0, y1 = np.clip([(cy - h / 2) * height_px, (cy + h / 2) * height_px], 0, height_px)
        if x1 - x0 <= 0.0 or y1 - y0 <= 0.0:
            warnings.warn(f"{where}:{i}: box of zero width or height dropped ({parts[1:]})",
                          DegenerateBoxWarning, stacklevel=2)
            continue
        boxes.append((x0, y0, x1, y1))
        classes.append(int(c))
    return np.array(boxes, float).reshape(-1, 4), np.array(classes, np.int64)


def _class_names(root: Path) -> list[str] | None:
    txt = root / "classes.txt"
    if txt.is_file():
        names = [ln.strip() for ln in txt.read_text(encoding="utf-8").splitlines() if ln.strip()]
        if not names:
            raise FieldevalError(f"{txt}: no class names in it")
        return names
    for name in ("data.yaml", "dataset.yaml"):
        y = root / name
        if y.is_file():
            try:
                import yaml
            except ImportError:
                raise FieldevalError(f"{y}: reading class names needs PyYAML; or put them in classes.txt") from None
            try:
                doc = yaml.safe_load(y.read_text(encoding="utf-8")) or {}
            except yaml.YAMLError as exc:
                raise FieldevalError(f"{y}: not valid YAML: {exc}") from None
            names = doc.get("names") if isinstance(doc, dict) else None
            if isinstance(names, dict):
                names = [str(names[k]) for k in sorted(names)]
            if not isinstance(names, list) or not names:
                raise FieldevalError(f"{y}: no 'names' list (class names) in it")
            return [str(n) for n in names]
    return None


def image_files(root: Path) -> list[Path]:
    images = root / "images"
    if not images.is_dir():
        raise FieldevalError(f"data set {root}: no images/ folder (expected DIR/images/*.jpg|png and "
                             "DIR/labels/*.txt, YOLO format)")
    files = sorted(p for p in images.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise FieldevalError(f"data set {root}: images/ holds no .jpg/.jpeg/.png/.bmp file")
    return files


def load_yolo_folder(root: str | Path, *, load_images: bool = True,
                     classes: list[str] | None = None) -> tuple[list[Sample], list[str]]:
    """All samples of a YOLO-format folder and the class names. Every image is decoded
    (a corrupt one raises, naming it); ``load_images=False`` keeps only the sizes."""
    root = Path(root)
    files = image_files(root)
    names = classes or _class_names(root)
    samples: list[Sample] = []
    for f in files:
        img = read_image(f)
        h, w = img.shape[:2]
        lab = root / "labels" / f"{f.stem}.txt"
        if lab.is_file():
            try:
                text = lab.read_text(encoding="utf-8")
            except UnicodeDecodeError:
                raise FieldevalError(f"{lab}: not a text file (YOLO labels are lines 'class cx cy w h')") from None
            boxes, cls = parse_yolo_labels(text, str(lab), w, h, len(names) if names else None)
        else:
            boxes, cls = np.zeros((0, 4)), np.zeros(0, np.int64)
        samples.append(Sample(f.stem, img if load_images else None, boxes, cls, np.zeros(len(cls), bool),
                              w, h, source=str(f)))
    if names is None:
        top = max((int(s.classes.max()) for s in samples if len(s.classes)), default=0)
        names = [str(i) for i in range(top + 1)]
    return samples, names


def load_log_samples(paths: Iterable[str | Path], *, frames_topic: str | None = None,
                     boxes_topic: str | None = None, every: int = 1, class_name: str = "plant"
                     ) -> tuple[list[Sample], list[str]]:
    """Frames of logs that carry per-frame ground-truth boxes (role gt_boxes, e.g. the
    simulator's) as samples of one class; ``every``: keep every n-th frame. Truncated
    boxes (clipped by the border) are kept and flagged. Group = the log's file name."""
    from ..logs import ground_truth, images
    from ..logs.reader import open_log

    samples: list[Sample] = []
    for path in paths:
        path = Path(path)
        with open_log(path) as log:
            gt = ground_truth.read_gt_boxes(log, boxes_topic)
            by_stamp = {int(k): g for k, g in gt.groupby("frame_stamp_ns")}
            for frame in images.iter_frames(log, frames_topic):
                if frame.index % every:
                    continue
                if isinstance(frame.data, np.ndarray):
                    img = np.ascontiguousarray(frame.data)
                else:
                    img = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
                if img is None:
                    continue
                h, w = img.shape[:2]
                g = by_stamp.get(frame.stamp_ns)
                if g is None:
                    boxes, trunc = np.zeros((0, 4)), np.zeros(0, bool)
                else:
                    # ground truth: pixel centres at integers (geometry.py); pixel edges = +0.5
                    boxes = g[["x_min_px", "y_min_px", "x_max_px", "y_max_px"]].to_numpy(float) + 0.5
                    boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, w)
                    boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, h)
                    trunc = g["truncated"].to_numpy(bool)
                    ok = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
                    boxes, trunc = boxes[ok], trunc[ok]
                samples.append(Sample(f"{path.stem}#{frame.index}", img, boxes, np.zeros(len(boxes), np.int64),
                                      trunc, w, h, source=str(path), group=path.name,
                                      meta={"frame_index": frame.index, "stamp_ns": frame.stamp_ns}))
    return samples, [class_name]


def load_data(spec: str | Path | list, *, classes: list[str] | None = None, every: int = 1
              ) -> tuple[list[Sample], list[str]]:
    """A YOLO folder (``images/``, ``labels/``), or logs with ground-truth boxes: log files,
    ROS 2 bag folders, or folders holding ``.mcap`` / ``.bag`` files (``every``: keep every
    n-th frame)."""
    items = [Path(p) for p in (spec if isinstance(spec, (list, tuple)) else [spec])]
    missing = [str(p) for p in items if not p.exists()]
    if missing:
        raise FieldevalError(f"data {', '.join(missing)}: no such file or folder")
    if len(items) == 1 and (items[0] / "images").is_dir():
        return load_yolo_folder(items[0], classes=classes)
    files: list[Path] = []
    for p in items:
        if p.is_dir() and not (p / "metadata.yaml").is_file():
            found = sorted(q for q in p.iterdir() if q.suffix in (".mcap", ".bag"))
            if not found:
                raise FieldevalError(f"data {p}: neither a YOLO folder (images/, labels/) nor a folder of logs")
            files += found
        else:
            files.append(p)
    return load_log_samples(files, every=every, class_name=(classes or ["plant"])[0])


def summary(samples: list[Sample]) -> dict:
    """Counts of images, boxes and images without any box."""
    return {"images": len(samples), "boxes": sum(len(s.boxes_px) for s in samples),
            "images_without_boxes": sum(1 for s in samples if len(s.boxes_px) == 0)}
