"""Model files: a plain state dict plus a JSON header, read with ``torch.load(weights_only=True)``.

The file is ``torch.save({"header": <JSON text>, "state_dict": {name: tensor}})``: no
pickled code, so loading runs nothing from the file. The header says what the tensors
mean: ``format``, ``version``, ``arch`` (:func:`.model.default_arch`), ``classes``,
``input_size_px``, ``weights_dtype`` (float16 on disk by default: a model of 2 M
parameters is 4 MB; inference runs in float32), ``confidence`` (the threshold that maximized F1 on the validation
split), ``nms_iou``, and a ``training`` record (data, seed, epochs, validation figures).
"""

from __future__ import annotations

import io
import json
import pickletools
import zipfile
from pathlib import Path

from ..errors import FieldevalError
from ..io import atomic_write_bytes

FORMAT = "fieldeval-detector"
VERSION = 1


def half_rounded(state_dict: dict) -> dict:
    """Floating tensors rounded through float16 (what a file saved with ``half=True`` holds)."""
    return {k: (v.detach().half().float() if v.dtype.is_floating_point else v.detach().clone())
            for k, v in state_dict.items()}


def save_checkpoint(path: str | Path, state_dict: dict, header: dict, *, half: bool = True) -> Path:
    """Write a model file atomically (tensors on CPU, contiguous). ``half``: floating
    tensors stored as float16 (half the size; loading gives float32 again)."""
    import torch

    head = {**header, "format": FORMAT, "version": VERSION, "weights_dtype": "float16" if half else "float32"}
    sd = {k: v.detach().cpu().contiguous().clone() for k, v in state_dict.items()}
    if half:
        sd = {k: (v.half() if v.dtype.is_floating_point else v) for k, v in sd.items()}
    buf = io.BytesIO()
    torch.save({"header": json.dumps(head, sort_keys=True), "state_dict": sd}, buf)
    return atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> tuple[dict, dict]:
    """``(header, state_dict)`` of a model file; FieldevalError naming the file if it is
    not one (wrong format, newer version, damaged)."""
    import torch

    p = Path(path)
    if not p.is_file():
        raise FieldevalError(f"model {p}: no such file")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for damaged or foreign files
        raise FieldevalError(f"model {p}: not a fieldeval model file (torch.load with weights_only=True "
                             f"failed: {type(exc).__name__}: {str(exc).splitlines()[0][:200]})") from None
    if not isinstance(obj, dict) or "header" not in obj or "state_dict" not in obj:
        raise FieldevalError(f"model {p}: not a fieldeval model file (no header/state_dict); for ONNX or "
                             "TorchScript exports use a .onnx / .torchscript file")
    header = _checked_header(p, obj["header"])
    state = {_current_name(k): (v.float() if v.dtype.is_floating_point else v) for k, v in obj["state_dict"].items()}
    return header, state


def read_header(path: str | Path) -> dict:
    """The header of a model file without importing torch (1.3 s): the JSON text is the first
    value of the pickle inside the zip archive that ``torch.save`` writes, read by
    ``pickletools.genops``, which parses opcodes and runs nothing. Any other layout goes
    through :func:`load_checkpoint`; the header is checked as there."""
    p = Path(path)
    try:
        with zipfile.ZipFile(p) as z:
            data = z.read(next(n for n in z.namelist() if n.endswith("/data.pkl")))
        texts = (arg for op, arg, _ in pickletools.genops(data) if op.name.endswith("UNICODE"))
        if next(texts) == "header":
            return _checked_header(p, next(texts))
    except (OSError, zipfile.BadZipFile, StopIteration, ValueError):
        pass
    return load_checkpoint(p)[0]


def _checked_header(p: Path, text) -> dict:
    """The model file's header from its JSON text; FieldevalError for a foreign format or a
    version newer than this fieldeval reads."""
    try:
        header = json.loads(text)
    except (TypeError, json.JSONDecodeError) as exc:
        raise FieldevalError(f"model {p}: header is not JSON ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        got = header.get("format") if isinstance(header, dict) else type(header).__name__
        raise FieldevalError(f"model {p}: header format {got!r}, expected {FORMAT!r}")
    if int(header.get("version", 0)) > VERSION:
        raise FieldevalError(f"model {p}: format version {header.get('version')} is newer than this fieldeval "
                             f"reads ({VERSION}); update fieldeval")
    return header


def _current_name(key: str) -> str:
    """Tensor names of files written before the backbone was a module of its own
    (``stages.N...``, the project's backbone) under today's names (``backbone.stages.N...``)."""
    return f"backbone.{key}" if key.startswith("stages.") else key
