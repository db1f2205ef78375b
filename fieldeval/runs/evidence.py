"""Evidence cards of a run folder (issue 24): for the plants worth a look, everything the run's
tables say about them, and one line on what the evidence points to.

Everything comes from ``run_dir/tables/*.parquet``, ``metrics.json`` and ``manifest.json``;
the only thing read from the log is the camera frame of each card's decision (one pass over
the frames topic up to the last one needed, no replay).

Which plants get a card (:func:`select_plants`): the :data:`N_WORST` evaluated plants with the
largest ``max(|d_u|, |d_l|)``, every evaluated plant that was not sprayed, every plant whose band
served neighbours too (``n_plants_in_group > 1``), and the nearest plant of the row of every
stray band (a band that wetted no plant of its row).

The cause rules (:func:`causes`), in the order the headline takes them; each names the tables
its evidence is in, and a card lists every rule that fired:

- ``missed``: not sprayed; says whether any registered plant of its nozzle overlapped it;
- ``shared``: its band also served plants M, ... (``evaluate.plant_deviations`` group);
- ``false_detections``: the band's edge on the side of the larger deviation was set by a
  registered plant whose detections mostly (>= half) overlap no surveyed box in their frame
  (IoU < :data:`NO_MATCH_IOU` with every box of ``read.gt_boxes``): false detections opened or
  held the valve;
- ``long_registration``: the edge's registered plant reaches more than :data:`EXCESS_M` past
  the surveyed plant's edge on that side (field frame as metrics ``registration``: extent
  relative to the boom at the decision plus the true boom position then);
- ``valve_long``: the replayed band lasted more than :data:`VALVE_EXCESS_S` longer than the
  commanded interval;
- ``speed``: the speed the scheduler used at the decision differs from the true mean speed
  from the decision to the band's start (``read.gt_pose``, ``footprint.bands``; without a
  band over the pipeline's ``schedule.speed_window_s`` after it) by more than :data:`SPEED_FRAC`;
- ``none``: no rule fired (only when nothing else did).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..errors import FieldevalError

N_WORST = 10
#: a detection "matches no surveyed plant" below this IoU with every surveyed box of its frame
NO_MATCH_IOU = 0.1
#: a registered plant "reaches past" the surveyed edge by more than this (m); also the least
#: deviation a rule about an edge explains (the margin is 10 mm, registration noise ~20 mm)
EXCESS_M = 0.05
VALVE_EXCESS_S = 0.020
SPEED_FRAC = 0.05
#: time shown around a decision in the speed / pressure strip (s)
WINDOW_S = 1.0

TABLES = ("evaluate.plant_deviations", "read.gt_plants", "footprint.bands", "schedule.intervals",
          "schedule.commands", "register.plants", "register.track_of_detection", "localize.ground_detections", "detect.detections",
          "detect.frames", "localize.odometry", "actuate.events")
OPTIONAL = ("read.gt_boxes", "read.gt_pose", "read.gt_stains", "read.recorded_intervals",
            "footprint.recorded_bands", "read.pressure", "read.travel")


@dataclass
class RunTables:
    run_dir: Path
    metrics: dict[str, Any]
    manifest: dict[str, Any]
    t: dict[str, pd.DataFrame]
    cache: dict[str, Any] = field(default_factory=dict)

    def resolved(self, section: str, key: str, default: Any) -> Any:
        return ((self.manifest.get("pipeline") or {}).get("resolved") or {}).get(section, {}).get(key, default)

    def log_path(self) -> Path:
        """The log the run read (manifest.json ``log.path``; relative paths as given to the run)."""
        p = (self.manifest.get("log") or {}).get("path") or (self.metrics.get("log") or {}).get("path")
        if not p:
            raise FieldevalError(f"{self.run_dir}/manifest.json: no log.path (cannot read the decision frames)")
        return Path(p)


def load_run_tables(run_dir: str | Path) -> RunTables:
    """The tables the cards need; FieldevalError naming the first missing one."""
    run_dir = Path(run_dir)
    out: dict[str, pd.DataFrame] = {}
    for name in TABLES + OPTIONAL:
        path = run_dir / "tables" / f"{name}.parquet"
        if path.is_file():
            out[name] = pd.read_parquet(path)
        elif name in TABLES:
            raise FieldevalError(f"{path}: missing (evidence cards need the run's {name} table)")
    docs = {}
    for doc in ("metrics.json", "manifest.json"):
        try:
            docs[doc] = json.loads((run_dir / doc).read_text())
        except (OSError, ValueError) as exc:
            raise FieldevalError(f"{run_dir / doc}: cannot read it as JSON ({exc})") from None
    return RunTables(run_dir, docs["metrics.json"], docs["manifest.json"], out)


def _overlaps(a0, a1, b0, b1) -> Any:
    return np.minimum(a1, b1) > np.maximum(a0, b0)


def select_plants(dev: pd.DataFrame, bands: pd.DataFrame, plants: pd.DataFrame, n_worst: int = N_WORST) -> list[tuple[int, list[str]]]:
    """``[(plant_id, [why selected, ...])]``: worst first, then missed, shared, near a stray band."""
    why: dict[int, list[str]] = {}
    ev = dev[dev["evaluated"].astype(bool)]
    worst = ev.assign(w=np.maximum(ev["d_u_mm"].abs(), ev["d_l_mm"].abs())).dropna(subset=["w"])
    for pid in worst.sort_values(["w", "plant_id"], ascending=[False, True])["plant_id"].head(n_worst):
        why.setdefault(int(pid), []).append("worst |d|")
    for pid in ev.loc[~ev["sprayed"].astype(bool), "plant_id"]:
        why.setdefault(int(pid), []).append("missed")
    for pid in ev.loc[ev["n_plants_in_group"] > 1, "plant_id"]:
        why.setdefault(int(pid), []).append("shared band")
    for b in bands.itertuples():
        row = plants[plants["row"] == b.nozzle]
        if len(row) and not _overlaps(row["y_min_m"], row["y_max_m"], b.y_start_m, b.y_end_m).any():
            gap = np.maximum(row["y_min_m"] - b.y_end_m, b.y_start_m - row["y_max_m"])
            why.setdefault(int(row["plant_id"].to_numpy()[int(np.argmin(gap))]), []).append(
                f"stray band at y {b.y_start_m:.3f}-{b.y_end_m:.3f} m")
    return list(why.items())


def _interval_of_band(t: Mapping[str, pd.DataFrame], band: pd.Series) -> pd.Series:
    """The schedule interval a footprint band came from: same nozzle, same place in time order."""
    bands = t["footprint.bands"]
    ivs = t["schedule.intervals"]
    nb = bands[bands["nozzle"] == band["nozzle"]].sort_values("t_on_ns")
    ni = ivs[ivs["nozzle"] == band["nozzle"]].sort_values("t_open_ns")
    if len(nb) != len(ni):
        raise FieldevalError(f"nozzle {band['nozzle']}: {len(nb)} footprint bands but {len(ni)} schedule intervals")
    return ni.iloc[int(np.flatnonzero(nb["t_on_ns"].to_numpy() == band["t_on_ns"])[0])]


def _field_extent(t: Mapping[str, pd.DataFrame], tracks: pd.DataFrame) -> pd.DataFrame:
    """Registered plants in the field frame (metrics ``registration``): s relative to the boom
    at the decision plus the true boom position then (NaN without ``read.gt_pose``)."""
    tr = tracks.copy()
    odo, pose = t["localize.odometry"], t.get("read.gt_pose")
    ts = tr["trigger_stamp_ns"].to_numpy(np.float64)
    s_t = np.interp(ts, odo["t_ns"].to_numpy(np.float64), odo["s_m"].to_numpy())
    b_t = (np.interp(ts, pose["t_ns"].to_numpy(np.float64), pose["y_m"].to_numpy())
           if pose is not None and len(pose) > 1 else np.full(len(tr), np.nan))
    tr["y_near_field_m"] = tr["s_near_m"] - s_t + b_t
    tr["y_far_field_m"] = tr["s_far_m"] - s_t + b_t
    return tr


def key_of_track(t: Mapping[str, pd.DataFrame], min_observations: int) -> dict[int, int]:
    """``{track: plant_key}`` of the register stage: a track of at least ``min_observations``
    detections became the registered plant with its first frame, count, and median near edge
    over its untruncated detections (all of them when none is), the stage's ``s_near_all_m``."""
    gd = t["localize.ground_detections"].merge(t["register.track_of_detection"], on="det_id")
    reg = t["register.plants"]
    out: dict[int, int] = {}
    for track, g in gd.groupby("track"):
        if len(g) < min_observations:
            continue
        full = ~g["truncated"].astype(bool)
        s_all = float(np.median(g.loc[full if full.any() else g.index, "s_near_m"]))
        cand = reg[(reg["first_frame"] == g["frame_index"].min()) & (reg["n_observations"] == len(g))]
        if len(cand):
            k = int(np.argmin(np.abs(cand["s_near_all_m"].to_numpy() - s_all)))
            if abs(cand["s_near_all_m"].to_numpy()[k] - s_all) < 1e-9:
                out[int(track)] = int(cand["plant_key"].to_numpy()[k])
    return out


def _detections_of(t: Mapping[str, pd.DataFrame], keys: Sequence[int], key_of: Mapping[int, int]) -> pd.DataFrame:
    """The detections of registered plants ``keys`` (column ``plant_key``) with their best IoU against the surveyed
    boxes of their frame (``best_iou``, ``best_plant``; NaN / -1 without ``read.gt_boxes``)."""
    from ..evaluation.detection import box_iou

    tod = t["register.track_of_detection"]
    dets = t["detect.detections"].reset_index(drop=True)
    ids = tod.assign(plant_key=tod["track"].map(key_of)).dropna(subset=["plant_key"])
    ids = ids[ids["plant_key"].isin(keys)]
    d = dets.iloc[ids["det_id"].to_numpy()].assign(det_id=ids["det_id"].to_numpy(), plant_key=ids["plant_key"].astype(int).to_numpy())
    d["best_iou"], d["best_plant"] = np.nan, -1
    gb = t.get("read.gt_boxes")
    if gb is not None and len(d):
        stamps = t["detect.frames"].set_index("frame_index")["stamp_ns"]
        cols = ["x_min_px", "y_min_px", "x_max_px", "y_max_px"]
        gb = gb[gb["frame_stamp_ns"].isin(stamps.loc[d["frame_index"].unique()])]
        by_stamp = {k: g for k, g in gb.groupby("frame_stamp_ns")}
        best_iou, best_plant = np.zeros(len(d)), np.full(len(d), -1, np.int64)
        boxes, frames = d[cols].to_numpy(float), d["frame_index"].to_numpy()
        for i in range(len(d)):
            g = by_stamp.get(stamps.get(frames[i], -1))
            if g is not None and len(g):
                iou = box_iou(boxes[i:i + 1], g[cols].to_numpy(float))[0]
                best_iou[i] = float(iou.max())
                best_plant[i] = int(g["plant_id"].to_numpy()[int(iou.argmax())]) if iou.max() > 0 else -1
        d["best_iou"], d["best_plant"] = best_iou, best_plant
    return d.sort_values(["frame_index", "plant_key"]).reset_index(drop=True)


def _true_speed(pose: pd.DataFrame | None, a_ns: float, b_ns: float) -> float | None:
    """Mean true speed over [a, b] (``read.gt_pose``, along track)."""
    if pose is None or len(pose) < 2 or not b_ns > a_ns:
        return None
    ya, yb = np.interp([a_ns, b_ns], pose["t_ns"].to_numpy(np.float64), pose["y_m"].to_numpy())
    return float((yb - ya) / ((b_ns - a_ns) * 1e-9))


def _window(df: pd.DataFrame | None, t_ns: int, col: str) -> pd.DataFrame | None:
    if df is None:
        return None
    k = (df["t_ns"] >= t_ns - WINDOW_S * 1e9) & (df["t_ns"] <= t_ns + WINDOW_S * 1e9)
    return df.loc[k, ["t_ns", col]].reset_index(drop=True)


def _speed_series(df: pd.DataFrame | None, t_ns: int, col: str) -> pd.DataFrame | None:
    w = _window(df, t_ns, col)
    if w is None or len(w) < 3:
        return None
    v = np.gradient(w[col].to_numpy(), w["t_ns"].to_numpy(np.float64) * 1e-9)
    return pd.DataFrame({"t_ns": w["t_ns"], "speed_m_s": v})


def _near(df: pd.DataFrame | None, nozzle: int, y0: float, y1: float, a: str = "y_start_m", b: str = "y_end_m"):
    if df is None:
        return None
    return df[(df["nozzle"] == nozzle) & _overlaps(df[a], df[b], y0, y1)].reset_index(drop=True)


def _recorded(t: Mapping[str, pd.DataFrame], nozzle: int, y0: float, y1: float) -> pd.DataFrame | None:
    """Recorded (on-board) bands of ``nozzle`` over [y0, y1] with their recorded intervals."""
    rb, ri = t.get("footprint.recorded_bands"), t.get("read.recorded_intervals")
    if rb is None or ri is None:
        return None
    rb = rb[rb["nozzle"] == nozzle].sort_values("t_on_ns").reset_index(drop=True)
    ri = ri[ri["nozzle"] == nozzle].sort_values("t_open_ns").reset_index(drop=True)
    if len(rb) == len(ri):
        rb = rb.assign(t_open_ns=ri["t_open_ns"], t_close_ns=ri["t_close_ns"])
    return rb[_overlaps(rb["y_start_m"], rb["y_end_m"], y0, y1)].reset_index(drop=True)


def plant_evidence(rt: RunTables, plant_id: int, why: Sequence[str] = ()) -> dict[str, Any]:
    """Everything the tables hold about one surveyed plant (module docstring)."""
    t = rt.t
    plant = t["read.gt_plants"].set_index("plant_id").loc[plant_id]
    dev = t["evaluate.plant_deviations"].set_index("plant_id").loc[plant_id]
    nozzle, y0, y1 = int(plant["row"]), float(plant["y_min_m"]), float(plant["y_max_m"])
    bands = _near(t["footprint.bands"], nozzle, y0, y1)
    cmds = []
    for _, b in bands.iterrows():
        iv = _interval_of_band(t, b)
        c = t["schedule.commands"]
        c = c[(c["nozzle"] == nozzle) & (c["t_open_ns"] >= iv["t_open_ns"]) & (c["t_close_ns"] <= iv["t_close_ns"])]
        cmds.append(c.assign(band_t_on_ns=b["t_on_ns"], interval_open_ns=iv["t_open_ns"], interval_close_ns=iv["t_close_ns"]))
    cmds_df = pd.concat(cmds, ignore_index=True) if cmds else t["schedule.commands"].iloc[:0]
    reg = t["register.plants"]
    tracks = _field_extent(t, reg[reg["plant_key"].isin(cmds_df["plant_key"])] if len(cmds_df) else reg.iloc[:0])
    near = _field_extent(t, reg[reg["nozzle"] == nozzle])
    near = near[_overlaps(near["y_near_field_m"], near["y_far_field_m"], y0 - 0.3, y1 + 0.3)]
    if "key_of" not in rt.cache:
        rt.cache["key_of"] = key_of_track(t, int(rt.resolved("register", "min_observations", 2)))
    key_of = rt.cache["key_of"]
    dets = _detections_of(t, tracks["plant_key"].tolist(), key_of)
    own = tracks[_overlaps(tracks["y_near_field_m"], tracks["y_far_field_m"], y0, y1)]
    main = own if len(own) else tracks
    if len(main):
        ov = np.minimum(main["y_far_field_m"], y1) - np.maximum(main["y_near_field_m"], y0)
        decision = main.iloc[int(np.argmax(ov.fillna(-np.inf).to_numpy()))]
    else:
        decision = None
    t_dec = int(decision["trigger_stamp_ns"]) if decision is not None else int(bands["t_on_ns"].min()) if len(bands) else None
    window = float(rt.resolved("schedule", "speed_window_s", 0.2))
    ev = {"plant_id": int(plant_id), "why": list(why), "nozzle": nozzle, "plant": plant.to_dict(), "dev": dev.to_dict(),
          "bands": bands, "commands": cmds_df, "tracks": tracks, "near_tracks": near, "detections": dets,
          "decision": None if decision is None else decision.to_dict(), "t_decision_ns": t_dec,
          "events": t["actuate.events"][t["actuate.events"]["nozzle"] == nozzle].merge(bands[["t_on_ns"]], on="t_on_ns"),
          "recorded": _recorded(t, nozzle, y0 - 0.05, y1 + 0.05),
          "stains": _near(t.get("read.gt_stains"), nozzle, y0 - 0.05, y1 + 0.05),
          "true_speed_m_s": None if t_dec is None else _true_speed(
              t.get("read.gt_pose"), t_dec, float(bands["t_on_ns"].min()) if len(bands) else t_dec + window * 1e9),
          "speed_window_s": window,
          "pressure": None if t_dec is None else _window(t.get("read.pressure"), t_dec, "pressure_pa"),
          "speed_true": None if t_dec is None else _speed_series(t.get("read.gt_pose"), t_dec, "y_m"),
          "speed_travel": None if t_dec is None else _speed_series(t.get("read.travel"), t_dec, "s_m"),
          "trigger_line_frac": float(rt.resolved("schedule", "trigger_line_frac", 0.5)),
          "has_gt_boxes": "read.gt_boxes" in t, "no_match_iou": NO_MATCH_IOU}
    ev["causes"] = causes(ev)
    ev["frames"] = _frames(t, ev)
    dev_all = t["evaluate.plant_deviations"]
    ev["group_plants"] = dev_all.loc[dev_all["group"] == dev["group"], "plant_id"].astype(int).tolist()
    if int(dev["n_plants_in_group"]) > 1:
        ev["causes"] = causes(ev)
    return ev


def _frames(t: Mapping[str, pd.DataFrame], ev: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The frames a card shows: the decision of the plant's own registered plant, and that of
    the registered plant that set the band's edge (when another), with every detection of the
    frame (``plant_key`` -1 for one of no plant of this band) and its surveyed boxes."""
    want: list[tuple[int, str]] = []
    if ev["decision"] is not None:
        want.append((int(ev["decision"]["trigger_frame"]), f"decision of registered plant {int(ev['decision']['plant_key'])}"))
    side, cmd = _edge(ev)
    if cmd is not None:
        tr = ev["tracks"].set_index("plant_key").loc[int(cmd["plant_key"])]
        f = int(tr["trigger_frame"])
        label = f"decision of registered plant {int(cmd['plant_key'])}, which set the band {'start' if side == 'd_l' else 'end'}"
        if not want or want[0][0] != f:
            want.append((f, label))
        else:
            want[0] = (f, want[0][1] + f" (it set the band {'start' if side == 'd_l' else 'end'})")
    dets, own = t["detect.detections"], ev["detections"]
    gb, frames = t.get("read.gt_boxes"), t["detect.frames"].set_index("frame_index")
    out = []
    for f, label in want:
        d = dets[dets["frame_index"] == f].copy()
        keys = own[own["frame_index"] == f].set_index("det_id")["plant_key"]
        d["plant_key"] = [int(keys.get(i, -1)) for i in d.index]
        g = None if gb is None else gb[gb["frame_stamp_ns"] == frames.loc[f, "stamp_ns"]]
        out.append({"frame_index": f, "label": label, "stamp_ns": int(frames.loc[f, "stamp_ns"]), "detections": d,
                    "gt_boxes": g, "width_px": int(frames.loc[f, "width_px"]), "height_px": int(frames.loc[f, "height_px"])})
    return out


def _cause(rule: str, text: str, evidence: str) -> dict[str, str]:
    return {"rule": rule, "text": text, "evidence": evidence}


def _edge(ev: Mapping[str, Any]) -> tuple[str, pd.Series | None]:
    """The side of the larger |deviation| (``d_l``: band start, ``d_u``: band end) and the
    command that set the band's edge on that side."""
    d = ev["dev"]
    side = "d_l" if abs(d["d_l_mm"]) >= abs(d["d_u_mm"]) else "d_u"
    c = ev["commands"]
    if not len(c):
        return side, None
    return side, c.loc[c["t_open_ns"].idxmin()] if side == "d_l" else c.loc[c["t_close_ns"].idxmax()]


def _missed(ev: Mapping[str, Any]) -> list[dict[str, str]]:
    n = ev["near_tracks"]
    p = ev["plant"]
    hit = n[_overlaps(n["y_near_field_m"], n["y_far_field_m"], p["y_min_m"], p["y_max_m"])]
    if not len(hit):
        return [_cause("missed", f"not sprayed: no registered plant of nozzle {ev['nozzle']} overlaps it (not detected or "
                       "not registered)", "register.plants, read.gt_pose")]
    keys = ", ".join(str(int(k)) for k in hit["plant_key"])
    return [_cause("missed", f"not sprayed although registered plant {keys} overlaps it: no band of nozzle "
                   f"{ev['nozzle']} reached it", "register.plants, schedule.commands, footprint.bands")]


def _edge_causes(ev: Mapping[str, Any]) -> list[dict[str, str]]:
    side, cmd = _edge(ev)
    d_mm = float(ev["dev"][f"{side}_mm"])
    if cmd is None or abs(d_mm) < 1000 * EXCESS_M:
        return []
    out = []
    key = int(cmd["plant_key"])
    edge = "start" if side == "d_l" else "end"
    dets = ev["detections"][ev["detections"]["plant_key"] == key]
    if ev["has_gt_boxes"] and len(dets):
        false = dets[dets["best_iou"] < NO_MATCH_IOU]
        if 2 * len(false) >= len(dets):
            out.append(_cause("false_detections", f"band {edge} ({side} = {d_mm:.1f} mm) set by registered plant {key}: "
                              f"{len(false)} of its {len(dets)} detections (frames {int(dets['frame_index'].min())}-"
                              f"{int(dets['frame_index'].max())}) match no surveyed plant (false detections)",
                              "schedule.commands, register.track_of_detection, detect.detections, read.gt_boxes"))
    p, tr = ev["plant"], ev["tracks"]
    past = (p["y_min_m"] - tr["y_near_field_m"]) if side == "d_l" else (tr["y_far_field_m"] - p["y_max_m"])
    over = tr.assign(past=past)[past > EXCESS_M].sort_values("past", ascending=False)
    if len(over) and key in set(over["plant_key"]):
        n_reg = ev["commands"]["plant_key"].nunique()
        which = ", ".join(f"{int(k)} ({1000 * v:.0f} mm)" for k, v in zip(over["plant_key"], over["past"]))
        out.append(_cause("long_registration", f"registered plant{'s' * (len(over) > 1)} {which} reach"
                          f"{'es' * (len(over) == 1)} past the plant's {'near' if side == 'd_l' else 'far'} edge "
                          f"(surveyed {1000 * (p['y_max_m'] - p['y_min_m']):.0f} mm long; the band serves {n_reg} "
                          f"registered plant{'s' * (n_reg != 1)})",
                          "register.plants, read.gt_pose, read.gt_plants, schedule.commands"))
    return out


def _timing_causes(ev: Mapping[str, Any]) -> list[dict[str, str]]:
    out = []
    for _, b in ev["bands"].iterrows():
        c = ev["commands"][ev["commands"]["band_t_on_ns"] == b["t_on_ns"]]
        if not len(c):
            continue
        planned = (c["interval_close_ns"].iloc[0] - c["interval_open_ns"].iloc[0]) * 1e-9
        extra = (b["t_off_ns"] - b["t_on_ns"]) * 1e-9 - planned
        if extra > VALVE_EXCESS_S:
            out.append(_cause("valve_long", f"band too long: valve open {1000 * extra:.0f} ms longer than planned",
                              "schedule.intervals, footprint.bands"))
    dec, v_true = ev["decision"], ev["true_speed_m_s"]
    if dec is not None and v_true:
        err = dec["trigger_speed_m_s"] / v_true - 1.0
        if abs(err) > SPEED_FRAC:
            out.append(_cause("speed", f"speed estimate off by {100 * err:+.0f} % ({dec['trigger_speed_m_s']:.3f} m/s "
                              f"used, {v_true:.3f} m/s true from the decision to the band start)",
                              "register.plants, read.gt_pose, footprint.bands"))
    return out


def causes(ev: Mapping[str, Any]) -> list[dict[str, str]]:
    """Every rule of the module docstring that fires for one plant's evidence, headline first."""
    d = ev["dev"]
    out: list[dict[str, str]] = []
    if not bool(d["sprayed"]):
        out += _missed(ev)
    if int(d["n_plants_in_group"]) > 1:
        grp = ev.get("group_plants") or []
        others = ", ".join(str(p) for p in grp if p != ev["plant_id"]) or "?"
        out.append(_cause("shared", f"band shared with plant {others}", "evaluate.plant_deviations (group)"))
    if bool(d["sprayed"]):
        out += _edge_causes(ev) + _timing_causes(ev)
    return out or [_cause("none", "no single cause found: see the numbers", "")]


def read_frames(log_path: Path, indices: Sequence[int], salvage: bool = False) -> dict[int, np.ndarray]:
    """The camera frames ``indices`` of the log as BGR arrays: one pass over the frames topic,
    stopping after the last one wanted (decoded only where wanted)."""
    from ..logs.decode import decode_frame
    from ..logs.images import iter_frames
    from ..logs.reader import open_log

    want = set(int(i) for i in indices)
    out: dict[int, np.ndarray] = {}
    if not want:
        return out
    with open_log(log_path, salvage=salvage) as log:
        for fr in iter_frames(log):
            if fr.index in want and (img := decode_frame(fr, 1)) is not None:
                out[fr.index] = img
            if fr.index >= max(want):
                break
    return out
