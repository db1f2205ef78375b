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

from ..evaluation import agreement, coverage, detection, deviation, stats, survey_offset
from ..sections import Actuate, Pipeline
from ..units import NS
from .actuate import event_volume_l
from .footprint import boom_track
from .graph import Output, Record, Table, stage


def _unavailable(reason: str) -> dict:
    return {"available": False, "reason": reason}


def chemical(actuate: dict, read: dict, p: Actuate, n_nozzles: int) -> dict:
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
    d = np.abs(deviation.stain_edge_errors_m(recorded_bands, stains)) * 1000.0
    return {"n_stains": int(len(stains)), "n_edges_compared": int(len(d)),
            "mean_abs_edge_error_mm": float(d.mean()) if len(d) else None,
            "max_abs_edge_error_mm": float(d.max()) if len(d) else None}


def registration_quality(plants: pd.DataFrame, odo: pd.DataFrame, gt_plants: pd.DataFrame,
                         gt_pose: pd.DataFrame | None) -> dict:
    """Registered plants against the surveyed ones.

    A registered plant's extent is known relative to the boom at its decision frame; adding
    the true boom position then (ground-truth pose) puts it in the field frame. Each true
    plant is matched to the registered plants whose field-frame boxes overlap it; the
    localization error is estimate minus truth for the best-overlapping match (mm).
    """
    out: dict = {"n_plants": int(len(plants)), "n_true_plants": int(len(gt_plants))}
    if gt_pose is None or len(gt_pose) < 2 or len(plants) == 0:
        return out
    t = plants["trigger_stamp_ns"].to_numpy(np.float64)
    s_t = np.interp(t, odo["t_ns"].to_numpy(np.float64), odo["s_m"].to_numpy())
    b_t = np.interp(t, gt_pose["t_ns"].to_numpy(np.float64), gt_pose["y_m"].to_numpy())
    est = np.column_stack([plants["x_min_m"], plants["x_max_m"], plants["s_near_m"] - s_t + b_t,
                           plants["s_far_m"] - s_t + b_t])
    true = gt_plants[["x_min_m", "x_max_m", "y_min_m", "y_max_m"]].to_numpy(float)
    ix = np.clip(np.minimum(true[:, None, 1], est[None, :, 1]) - np.maximum(true[:, None, 0], est[None, :, 0]), 0, None)
    iy = np.clip(np.minimum(true[:, None, 3], est[None, :, 3]) - np.maximum(true[:, None, 2], est[None, :, 2]), 0, None)
    inter = ix * iy
    area_t = (true[:, 1] - true[:, 0]) * (true[:, 3] - true[:, 2])
    area_e = (est[:, 1] - est[:, 0]) * (est[:, 3] - est[:, 2])
    iou = inter / (area_t[:, None] + area_e[None, :] - inter)
    matched = iou > 0.1
    best = iou.argmax(axis=1)
    hit = matched.any(axis=1)
    err = (est[best] - true)[hit] * 1000.0
    out.update({
        "n_true_matched": int(hit.sum()),
        "n_true_missed": int((~hit).sum()),
        "n_true_split": int((matched.sum(axis=1) > 1).sum()),
        "n_extra": int((~matched.any(axis=0)).sum()),
        "mean_iou": float(iou.max(axis=1)[hit].mean()) if hit.any() else None,
        "localization_error_mm": {name: {"mean": float(e.mean()), "sd": float(e.std(ddof=1)) if len(e) > 1 else None,
                                         "max_abs": float(np.abs(e).max())}
                                  for name, e in zip(["x_min", "x_max", "y_near", "y_far"], err.T)} if hit.any() else None,
    })
    return out


def spray_accuracy(plants: pd.DataFrame, bands: pd.DataFrame, evaluated: np.ndarray, seed: int,
                   n_boot: int) -> tuple[pd.DataFrame, dict]:
    """Per-plant d_u / d_l of ``bands`` (Zhou Fig 4), their Table 1 statistics and the
    correct-spray rate: ``(plant deviations, {"spray_deviation", "correct_spray"})``.

    Only the ``evaluated`` plants (see :mod:`fieldeval.evaluation.coverage`) are counted.
    d_u / d_l are Zhou's quantities for a plant and *its own* band, so their statistics
    cover the plants whose band serves them alone; plants sharing a band with neighbours
    are summarised apart (``shared_bands``: the overshoot of each group's outer edges).
    A band that overlaps no plant of its row, evaluated or not, is a stray spray.
    """
    dev = deviation.plant_deviations(plants, bands)
    groups = deviation.band_groups(plants, bands)
    dev = dev.assign(evaluated=evaluated, group=groups["group"].to_numpy(),
                     n_plants_in_group=groups["n_plants_in_group"].to_numpy())
    judged = dev[dev["evaluated"]]
    own = judged[judged["n_plants_in_group"] <= 1]
    shared_plants = judged[judged["n_plants_in_group"] >= 2]
    groups = groups.assign(evaluated=np.asarray(evaluated, bool))
    all_judged = groups.groupby("group")["evaluated"].transform("all").to_numpy(bool)
    whole_groups = groups[(groups["n_plants_in_group"] >= 2).to_numpy() & all_judged]
    shared = deviation.shared_band_deviations(plants, bands, whole_groups)
    spray_dev = stats.spray_deviation_metrics(own, seed=seed, n_boot=n_boot)
    spray_dev.update({
        "n_plants_evaluated": int(len(judged)),
        "n_plants_own_band": int(own["sprayed"].sum()),
        "n_plants_shared_band": int(len(shared_plants)),
        "shared_bands": {"n_groups": int(len(shared)), "n_plants": int(shared["n_plants"].sum()),
                         "n_bands": int(shared["n_bands"].sum()),
                         **stats.spray_deviation_metrics(shared, seed=seed, n_boot=n_boot)},
    })
    return dev, {"spray_deviation": spray_dev,
                 "correct_spray": stats.correct_spray(judged, deviation.stray_bands(plants, bands))}


def onboard_truth(plants: pd.DataFrame, stains: pd.DataFrame, evaluated: np.ndarray, seed: int, n_boot: int) -> dict:
    """What the machine itself did in the field, from the surveyed stains of its recorded
    commands (Zhou measured these with a ruler): deviations and correct-spray rate."""
    bands = stains.assign(t_on_ns=0, t_off_ns=0)[["nozzle", "t_on_ns", "t_off_ns", "y_start_m", "y_end_m"]]
    return spray_accuracy(plants, bands, evaluated, seed, n_boot)[1]


def plant_coverage(read: dict, detect: dict, localize: dict, cfg: Pipeline) -> pd.DataFrame:
    """Which surveyed plants this log can judge (:mod:`fieldeval.evaluation.coverage`), on the
    boom track the footprint uses (true pose, or the odometry as the field frame)."""
    _, t, y, _ = boom_track(read, localize, cfg.rig.nozzle_height_m)
    pose = read.get("gt_pose")
    x = pose["x_m"].to_numpy(float) if pose is not None and len(pose) >= 2 else np.zeros(len(t))
    frames = detect["frames"]
    lost = (read.get("damage") or {}).get("time_ranges_lost_ns", [])
    return coverage.plant_coverage(read["gt_plants"], t, y, x, localize["span"],
                                   frames.loc[frames["status"] == "ok", "stamp_ns"].to_numpy(),
                                   localize["camera"], cfg.schedule.margin_m, lost)


def survey_offset_check(read: dict, localize: dict, register: dict, cfg: Pipeline) -> dict:
    """metrics.json ``survey_offset`` (:mod:`fieldeval.evaluation.survey_offset`): the survey
    origin the registered plants imply, on the boom track the bands use, against the declared
    one (``[survey].boom_start_y_m``; 0 for truth from the log). Reported, never applied; one
    warning line when they disagree by more than the spray margin (fieldeval.run, on cached runs too)."""
    plants = register["plants"]
    source = "survey" if cfg.survey.plants else "log"
    if len(plants) == 0:
        return _unavailable("the replay registered no plants")
    _, t, y, _ = boom_track(read, localize, cfg.rig.nozzle_height_m)
    odo = localize["odometry"]
    centre = survey_offset.registered_centres_m(plants, odo["t_ns"].to_numpy(), odo["s_m"].to_numpy(float), t, y)
    declared = cfg.survey.boom_start_y_m if source == "survey" else 0.0
    return survey_offset.survey_offset(plants, centre, read["gt_plants"], declared, cfg.schedule.margin_m, source)


def data_quality(read: dict, detect: dict, localize: dict, register: dict, schedule: dict, actuate: dict) -> dict:
    frames = detect["frames"]
    skipped = frames[frames["status"] != "ok"]
    ts = read["topic_stats"]
    return {
        "roles_found": read["roles_found"],
        "topics": {row["topic"]: {k: None if pd.isna(row[k]) else row[k] for k in ts.columns if k != "topic"}
                   for _, row in ts.iterrows()},   # <NA>: a declared topic without messages
        "frames": {"n": int(len(frames)), "n_decoded": int(len(frames) - len(skipped)),
                   "skipped": {str(k): int(v) for k, v in skipped["status"].value_counts().sort_index().items()}},
        "detections": int(len(detect["detections"])),
        "registered_plants": int(len(register["plants"])),
        "detections_outside_encoder_span": localize["camera"]["n_detections_outside_encoder_span"],
        "pose_span_ns": [localize["span"]["start_ns"], localize["span"]["end_ns"]],
        "commands": {**schedule["summary"], **actuate["summary"]},
        "damage": read.get("damage", {"damaged": False}),
        "signal_checks": dict(sorted({**read.get("signal_checks", {}), **detect.get("signal_checks", {})}.items())),
        **({"recorded_detections": detect["recorded"]} if "recorded" in detect else {}),   # detector = "recorded"
    }


#: What the stage returns (checked by the runner: fieldeval.stages.graph.Table).
OUTPUTS: dict[str, Output] = {
    "coverage": Table({"plant_id": "int64", "evaluated": "bool", "reason": "str"}, optional=True),
    "plant_deviations": Table({"plant_id": "int64", "row": "int64", "sprayed": "bool", "n_bands": "int64",
                               "y_start_m": "float64", "y_end_m": "float64", "d_l_mm": "float64",
                               "d_u_mm": "float64", "full_coverage": "bool", "evaluated": "bool",
                               "group": "int64", "n_plants_in_group": "int64"}, optional=True),
    "metrics": Record(),
}


@stage(version=6, sections=("pipeline", "rig", "schedule", "actuate", "evaluate", "survey"), outputs=OUTPUTS)
def evaluate(read: dict, detect: dict, localize: dict, register: dict, schedule: dict, actuate: dict,
             footprint: dict, deposition: dict, cfg: Pipeline) -> dict:
    """``metrics`` (the deterministic part of metrics.json less what :mod:`.summary` adds from
    the hydraulics) and ``plant_deviations``."""
    p = cfg.evaluate
    seed = int(cfg.info.seed)
    metrics: dict = {}
    out: dict = {}
    if "gt_plants" in read:
        out["coverage"] = plant_coverage(read, detect, localize, cfg)
        metrics["coverage"] = coverage.coverage_summary(out["coverage"])
        evaluated = out["coverage"]["evaluated"].to_numpy(bool)
        out["plant_deviations"], accuracy = spray_accuracy(read["gt_plants"], footprint["bands"], evaluated,
                                                           seed, p.bootstrap_samples)
        metrics.update(accuracy)
        metrics["spray_deviation"]["pose_source"] = footprint["pose_source"]["source"]
    else:
        reason = "the log has no ground-truth plant extents (role gt_plants)"
        metrics["spray_deviation"] = _unavailable(reason)
        metrics["correct_spray"] = _unavailable(reason)
        metrics["coverage"] = _unavailable(reason)
    metrics["chemical"] = chemical(actuate, read, cfg.actuate, cfg.rig.n_nozzles)   # orifice model (summary)
    metrics["deposition"] = deposition["metrics"]
    metrics["detection"] = detection_quality(detect, read, p.detection_iou)
    if "recorded_intervals" in read:
        metrics["command_agreement"] = agreement.command_agreement(
            read["recorded_intervals"], schedule["intervals"], tolerance_s=p.command_tolerance_s)
    else:
        metrics["command_agreement"] = _unavailable("the log has no recorded valve commands (role valves)")
    if "gt_stains" in read and "recorded_bands" in footprint:
        metrics["footprint_check"] = stains_check(footprint["recorded_bands"], read["gt_stains"])
    if "gt_stains" in read and "gt_plants" in read:
        metrics["onboard"] = onboard_truth(read["gt_plants"], read["gt_stains"], evaluated, seed,
                                           p.bootstrap_samples)
    if "gt_plants" in read:
        metrics["registration"] = registration_quality(register["plants"], localize["odometry"],
                                                       read["gt_plants"], read.get("gt_pose"))
    else:
        metrics["registration"] = {"n_plants": int(len(register["plants"]))}
    metrics["registration"]["n_late_commands"] = int(schedule["commands"]["late"].sum())
    metrics["survey_offset"] = (survey_offset_check(read, localize, register, cfg) if "gt_plants" in read
                                else _unavailable("the log has no ground-truth plant extents (role gt_plants)"))
    metrics["data_quality"] = data_quality(read, detect, localize, register, schedule, actuate)
    out["metrics"] = metrics
    return out
