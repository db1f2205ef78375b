"""Nasir et al. 2023 Table 5 regenerated on log frames: mAP@50, F1 (and P, R, mAP@50:95)
of the classical detector (Zhou Eq 1-3), its improved variant and the CNN at two input
sizes, next to the paper's YOLOv5n row.

The quality figures are deterministic and go to ``table5.{md,tex,csv}`` and tables.json
(rounded to 4 decimals). Frames per second are wall-clock figures: they are measured and
written (``table5_fps.{md,tex,csv}``) only when asked (``fieldeval tables --timings``), so
that the committed ``reports/`` holds no timings and regenerates bit for bit.
"""

from __future__ import annotations

from pathlib import Path

from ..config import load_pipeline
from ..detection.data import load_log_samples
from ..detection.detectors import classical, pipeline_cnn
from ..detection.evaluate import evaluate_detector
from ..logs.reader import open_log
from ..report.tables import write_table
from ..run import pipeline_for_log

#: Nasir Table 5, YOLOv5n (6,500 training images, RTX 2070): mAP@50 0.91, F1 0.872, 67 FPS.
PAPER_ROW = {"model": "paper: YOLOv5n (Nasir 2023)", "input_size_px": None, "precision": None, "recall": None,
             "f1": 0.872, "map50": 0.91, "map50_95": None}
PAPER_FPS = {"model": "paper: YOLOv5n (Nasir 2023)", "input_size_px": None, "fps": 67.0, "threads": None,
             "hardware": "RTX 2070 GPU"}
COLUMNS = ["model", "input_size_px", "precision", "recall", "f1", "map50", "map50_95"]
FPS_COLUMNS = ["model", "input_size_px", "fps", "threads", "hardware"]
CNN_SIZES_PX = (320, 416)


def _r(v):
    return None if v is None or v != v else round(float(v), 4)


def table5_rows(logs: list[str | Path], detect_section: dict, *, sizes_px=CNN_SIZES_PX, fps: bool = True
                ) -> tuple[list[dict], list[dict]]:
    """``(quality rows, fps rows)`` on the frames of ``logs`` with the detectors configured
    by a resolved pipeline ``[detect]`` section (CNN rows only when it names a model)."""
    samples, _ = load_log_samples(logs)
    entries = [("exg-otsu (Zhou Eq 1-3)", classical("exg-otsu", detect_section)),
               ("exg-improved", classical("exg-improved", detect_section))]
    if detect_section.get("model"):
        for size in sizes_px:
            entries.append((f"cnn {Path(detect_section['model']).name}",
                            pipeline_cnn({**detect_section, "input_size_px": size})))
    rows, fps_rows = [], []
    for name, det in entries:
        r = evaluate_detector(det, samples, ignore_truncated=True, fps=fps, fps_images=48)
        rows.append({"model": name, "input_size_px": r["input_size_px"], "precision": _r(r["precision"]),
                     "recall": _r(r["recall"]), "f1": _r(r["f1"]), "map50": _r(r["map50"]),
                     "map50_95": _r(r["map50_95"])})
        fps_rows.append({"model": name, "input_size_px": r["input_size_px"], "fps": r["fps"],
                         "threads": r["threads"], "hardware": "CPU"})
    return rows + [PAPER_ROW], fps_rows + [PAPER_FPS]


def write_table5(logs: dict[str, Path], out_dir: Path, timings: bool = False) -> tuple[list[dict], list[Path]]:
    """Write table5 (and with ``timings`` table5_fps) for the logs (the first one's pipeline
    [detect] section configures the detectors). Returns the quality rows and the files."""
    paths = list(logs.values())
    with open_log(paths[0]) as log:
        section = load_pipeline(pipeline_for_log(log, None)).detect.to_dict()
    rows, fps_rows = table5_rows(paths, section, fps=timings)
    n = len(paths)
    written = list(write_table(rows, COLUMNS, out_dir, "table5",
                               caption=f"Detector performance on the frames of {n} log(s) (Nasir et al. 2023, "
                                       "Table 5): IoU 0.5, truncated boxes ignored; F1 at each detector's "
                                       "operating confidence; precision, recall, f1, map50 (mAP@50) and "
                                       "map50_95 (mAP@50:95): docs/metrics.md.").values())
    if not timings:
        return rows, written
    written += write_table(fps_rows, FPS_COLUMNS, out_dir, "table5_fps",
                           caption="Detector speed, frames per second end to end, single process "
                                   "(wall clock: differs between runs and machines).").values()
    return rows, written
