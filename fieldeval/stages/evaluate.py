"""evaluate: the numbers field trials are judged by, against the log's ground truth.

Spray deviation d_u / d_l and their Table 1 statistics (Zhou et al. 2021), correct-spray
rate with a Wilson interval, chemical saving versus broadcast spraying (Zhou Fig 16),
detection precision / recall / F1 (Nasir Eq 12-14), agreement of the replayed valve commands
with the recorded ones, and data quality. Sections that need ground truth the log lacks
are reported as ``{"available": false, "reason": ...}``.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..evaluation import agreement, detection, deviation, stats
from ..pipeline import stage
from .actuate import event_volume_l

NS = 1_000_000_000


def _unavailable(reason: str) -> dict:
    return {"available": False, "reason": reason}


def chemical(actuate: dict, read: dict, p: dict, n_nozzles: int) -> dict:
    """Targeted volume (sum of the replayed events) versus broadcast spraying: every nozzle
    open over the same stretch (first flow-on to last flow-off), same pressure."""
    events = actuate["events"]
    if len(events) == 0:
        return _unavailable("the replay sprayed nothing")
    stretch = pd.DataFrame({"t_on_ns": [int(events["t_on_ns"].min())], "t_off_ns": [int(events["t_off_ns"].max())]})
    broadcast = float(event_volume_l(stretch, read.get("pressure"), p)[0]) * n_nozzles
    out = stats.chemical_saving(float(events["volume_l"].sum()), broadcast)
    out["stretch_s"] = (stretch["t_off_ns"].iloc[0] - stretch["t_on_ns"].iloc[0]) / NS
    return out


def _frame_index_of_boxes(gt_boxes: pd.DataFrame, frames: pd.DataFrame) -> pd.DataFrame:
    idx = frames.set_index("stamp_ns")["frame_index"]
    gt = gt_boxes[gt_boxes["frame_stamp_ns"].isin(idx.index)].copy()
    gt["frame_index"] = idx.loc[gt["frame_stamp_ns"]].to_numpy()
    return gt


def detection_quality(detect: dict, read: dict, iou: float) -> dict:
    if "gt_boxes" not in read:
        return _unavailable("the log has no per-frame ground-truth boxes (role gt_boxes)")
    frames = detect["frames"][detect["frames"]["status"] == "ok"]
    gt = _frame_index_of_boxes(read["gt_boxes"], frames)
    dets = detect["detections"][detect["detections"]["frame_index"].isin(frames["frame_index"])]
    out = detection.detection_prf(dets, gt, iou_threshold=iou, ignore_truncated=True)
    out["iou_threshold"] = iou
    out["truncated_ignored"] = True
    return out


def stains_check(recorded_bands: pd.DataFrame, stains: pd.DataFrame) -> dict:
    """How far the footprint model puts the recorded commands' bands from the simulator's
    true stains (mm): a check of the footprint physics on logs that carry stains."""
    diffs = []
    for nozzle, g in stains.groupby("nozzle"):
        b = recorded_bands[recorded_bands["nozzle"] == nozzle]
        for y0, y1 in zip(g["y_start_m"], g["y_end_m"]):
            if len(b) == 0:
                continue
            overlap = np.minimum(b["y_end_m"], y1) - np.maximum(b["y_start_m"], y0)
            k = int(np.argmax(overlap.to_numpy()))
            if overlap.iloc[k] > 0:
                diffs += [b["y_start_m"].iloc[k] - y0, b["y_end_m"].iloc[k] - y1]
    d = np.abs(np.array(diffs)) * 1000.0
    return {"n_stains": int(len(stains)), "n_edges_compared": int(len(d)),
            "mean_abs_edge_error_mm": float(d.mean()) if len(d) else None,
            "max_abs_edge_error_mm": float(d.max()) if len(d) else None}


def data_quality(read: dict, detect: dict, register: dict) -> dict:
    frames = detect["frames"]
    skipped = frames[frames["status"] != "ok"]
    ts = read["topic_stats"]
    return {
        "roles_found": read["roles_found"],
        "topics": {row["topic"]: {k: row[k] for k in ts.columns if k != "topic"} for _, row in ts.iterrows()},
        "frames": {"n": int(len(frames)), "n_decoded": int(len(frames) - len(skipped)),
                   "skipped": {str(k): int(v) for k, v in skipped["status"].value_counts().sort_index().items()}},
        "detections": int(len(detect["detections"])),
        "registered_plants": int(len(register["plants"])),
    }


@stage(version=1, sections=("pipeline", "rig", "actuate", "evaluate"))
def evaluate(read: dict, detect: dict, register: dict, schedule: dict, actuate: dict, footprint: dict, cfg) -> dict:
    """``metrics`` (the deterministic part of metrics.json) and ``plant_deviations``."""
    p = cfg["evaluate"]
    seed = int(cfg["pipeline"]["seed"])
    metrics: dict = {}
    out: dict = {}
    if "gt_plants" in read:
        dev = deviation.plant_deviations(read["gt_plants"], footprint["bands"])
        out["plant_deviations"] = dev
        d_u, d_l = dev["d_u_mm"].to_numpy(float), dev["d_l_mm"].to_numpy(float)
        summary = lambda v: stats.deviation_summary(v, seed=seed, n_boot=p["bootstrap_samples"])  # noqa: E731
        metrics["spray_deviation"] = {"d_u_mm": summary(d_u), "d_l_mm": summary(d_l),
                                      "pooled_mm": summary(np.concatenate([d_u, d_l])),
                                      "pose_source": footprint["pose_source"]["source"]}
        metrics["correct_spray"] = stats.correct_spray(dev, deviation.stray_bands(read["gt_plants"], footprint["bands"]))
    else:
        reason = "the log has no ground-truth plant extents (role gt_plants)"
        metrics["spray_deviation"] = _unavailable(reason)
        metrics["correct_spray"] = _unavailable(reason)
    metrics["chemical"] = chemical(actuate, read, cfg["actuate"], cfg["_n_nozzles"])
    metrics["detection"] = detection_quality(detect, read, p["detection_iou"])
    if "recorded_intervals" in read:
        metrics["command_agreement"] = agreement.command_agreement(
            read["recorded_intervals"], schedule["intervals"], tolerance_s=p["command_tolerance_s"])
    else:
        metrics["command_agreement"] = _unavailable("the log has no recorded valve commands (role valves)")
    if "gt_stains" in read and "recorded_bands" in footprint:
        metrics["footprint_check"] = stains_check(footprint["recorded_bands"], read["gt_stains"])
    metrics["registration"] = {"n_plants": int(len(register["plants"])),
                               "n_late_commands": int(schedule["commands"]["late"].sum())}
    metrics["data_quality"] = data_quality(read, detect, register)
    out["metrics"] = metrics
    return out
