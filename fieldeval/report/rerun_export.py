"""A Rerun recording (.rrd) of a replay: what the camera saw, what was detected, what the
boom did, and where the spray landed, on one timeline ("time": seconds since the log's start).

Entities: ``camera/image`` (the JPEG frames) with ``camera/image/detections`` and
``camera/image/ground_truth`` boxes; ``boom/pressure_kpa``; ``valves/replayed/<i>`` and
``valves/recorded/<i>`` (0/1); ``field/plants`` (surveyed plants) and ``field/bands``
(replayed bands) as 2D boxes in metres, x lateral and y along the travel direction.
Open it with ``rerun FILE.rrd``. A viewer aid only: not part of the deterministic outputs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..logs import images
from ..logs.reader import open_log
from ..units import NS


def _boxes(df: pd.DataFrame, cols: tuple[str, str, str, str]) -> tuple[np.ndarray, np.ndarray]:
    a = df[list(cols)].to_numpy(float)
    return a[:, [0, 1]], a[:, [2, 3]] - a[:, [0, 1]]


def export_rerun(log_path: str | Path, run_dir: str | Path, rrd_path: str | Path, topics: dict[str, str],
                 salvage: bool = False) -> Path:
    """Write ``rrd_path`` from the log and the stage tables of a finished run in ``run_dir``."""
    import rerun as rr

    tables = Path(run_dir) / "tables"
    read = lambda name: pd.read_parquet(tables / f"{name}.parquet") if (tables / f"{name}.parquet").is_file() else None  # noqa: E731
    dets, gts = read("detect.detections"), read("read.gt_boxes")
    rec = rr.RecordingStream("fieldeval", recording_id=f"fieldeval-{Path(log_path).name}")
    rec.save(str(rrd_path))
    with open_log(log_path, salvage=salvage) as log:
        t0 = log.start_ns or 0
        by_frame = dets.groupby("stamp_ns") if dets is not None else None
        gt_by = gts.groupby("frame_stamp_ns") if gts is not None else None
        for frame in images.iter_frames(log, topics["frames"]):
            rec.set_time("time", duration=(frame.stamp_ns - t0) / NS)
            if isinstance(frame.data, np.ndarray):
                rec.log("camera/image", rr.Image(frame.data, color_model="BGR"))
            else:
                rec.log("camera/image", rr.EncodedImage(contents=bytes(frame.data), media_type=f"image/{frame.encoding}"))
            if by_frame is not None and frame.stamp_ns in by_frame.groups:
                mins, sizes = _boxes(by_frame.get_group(frame.stamp_ns), ("x_min_px", "y_min_px", "x_max_px", "y_max_px"))
                rec.log("camera/image/detections", rr.Boxes2D(mins=mins + 0.5, sizes=sizes, colors=[255, 200, 0]))
            if gt_by is not None and frame.stamp_ns in gt_by.groups:
                mins, sizes = _boxes(gt_by.get_group(frame.stamp_ns), ("x_min_px", "y_min_px", "x_max_px", "y_max_px"))
                rec.log("camera/image/ground_truth", rr.Boxes2D(mins=mins + 0.5, sizes=sizes, colors=[0, 255, 0]))
    pressure = read("read.pressure")
    if pressure is not None and len(pressure):
        rec.send_columns("boom/pressure_kpa", indexes=[rr.TimeColumn("time", duration=(pressure["t_ns"] - t0) / NS)],
                         columns=rr.Scalars.columns(scalars=pressure["pressure_pa"].to_numpy() / 1000.0))
    for source, name in (("replayed", "schedule.intervals"), ("recorded", "read.recorded_intervals")):
        iv = read(name)
        if iv is None:
            continue
        for nozzle, g in iv.groupby("nozzle"):
            t = np.concatenate([g["t_open_ns"], g["t_close_ns"]])
            v = np.concatenate([np.ones(len(g)), np.zeros(len(g))])
            order = np.argsort(t, kind="stable")
            rec.send_columns(f"valves/{source}/{nozzle}", indexes=[rr.TimeColumn("time", duration=(t[order] - t0) / NS)],
                             columns=rr.Scalars.columns(scalars=v[order]))
    plants, bands = read("read.gt_plants"), read("footprint.bands")
    rec.set_time("time", duration=0.0)
    if plants is not None and len(plants):
        mins, sizes = _boxes(plants, ("x_min_m", "y_min_m", "x_max_m", "y_max_m"))
        rec.log("field/plants", rr.Boxes2D(mins=mins, sizes=sizes, colors=[0, 160, 0],
                                           labels=[str(i) for i in plants["plant_id"]]))
    if bands is not None and len(bands) and plants is not None:
        cfg_x = plants.groupby("row")[["x_min_m", "x_max_m"]].mean()
        x0 = cfg_x.reindex(bands["nozzle"])["x_min_m"].to_numpy()
        x1 = cfg_x.reindex(bands["nozzle"])["x_max_m"].to_numpy()
        mins = np.column_stack([x0, bands["y_start_m"]])
        sizes = np.column_stack([x1 - x0, bands["y_end_m"] - bands["y_start_m"]])
        rec.log("field/bands", rr.Boxes2D(mins=mins, sizes=sizes, colors=[60, 120, 255, 90]))
    rec.flush()
    rec.disconnect()
    return Path(rrd_path)
