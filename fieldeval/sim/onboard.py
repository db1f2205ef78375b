"""The on-board controller that issued the recorded valve commands.

It is modelled independently of fieldeval's replay and knows only what a real machine knows:

* detection: the true box of each visible plant with a few pixels of jitter per edge, and
  now and then a missed detection, mostly right after a sudden illumination change;
* localization: the *nominal* camera (no vibration) over flat ground (Nasir Eq 1-5) in the
  vehicle frame, plus the wheel-encoder distance (blind to slip);
* a decision in the first frame whose box crosses the trigger line (Zhou's red line, Nasir's
  detection-zone boundary), after a jittered processing time;
* the pipeline's nominal timing ([schedule]) for the commands.

``delay_action`` (Zhou Eq 6-7), derived from the conventions' spray physics. The nozzle must
start wetting at the plant's near edge minus the margin m and stop at its far edge plus m.
The spray of a command issued at t lands at t + t_e + Y1 + h/v_d, so with the near edge
D ahead of the boom at capture time and the decision t_p after capture:

    T_d = (D - m) / v - t_p - t_e - Y1 - h / v_d        (delay, counted from the decision)
    T_a = (L + 2 m) / v + Y1 - Y2                        (close command after the open command)

The extracted Eq 6 reads T_d = t_p + (d - l r_p)/v - Y1 - h/v_d - t_e: with r_p in pixels per
mm, ``l r_p`` must be ``l / r_p`` (pixels -> mm), and the processing time, already spent when
the timer starts, enters with a minus sign. The extracted Eq 7, T_a = L/r_p - Y2 - h/v_d, lacks
the division by v (L/r_p is a length) and its -Y2 - h/v_d holds only for a timer started when
the spray lands; counted from the open command the latencies leave Y1 - Y2. Zhou's equations
aim the nozzle line, not the pattern: the band overshoots each edge by another p/2 (with
m = 10 mm and p = 10 mm that is the ~15 mm of Zhou's Table 1, E1).

``distance_trigger`` (Nasir Eq 6-7): the plant centre's odometry position is registered when
it crosses the zone line; the valve opens in the first control tick where the encoder
distance from the boom to the centre is <= L/2 and stays open L/v (v from the encoders). It
compensates no latency, as in the paper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fieldeval.geometry import pixel_to_ground

from .rig import Rig
from .scenarios import MachineSpec, PerceptionSpec
from .vehicle import Motion, odometry_m


@dataclass(frozen=True)
class Decision:
    plant_id: int
    nozzle: int
    frame_index: int
    t_decision_s: float
    t_open_s: float
    t_close_s: float


def detect(frames_boxes: list[list[dict]], exposure_err: np.ndarray, width_px: int, height_px: int,
           perception: PerceptionSpec, rng: np.random.Generator) -> list[list[tuple[int, np.ndarray]]]:
    """Per frame, the on-board detections [(plant_id, box u0, v0, u1, v1)]."""
    out = []
    for boxes, err in zip(frames_boxes, exposure_err):
        p_miss = perception.miss_prob_glare if abs(err) > perception.glare_log_gain else perception.miss_prob
        dets = []
        for b in boxes:
            jit = rng.normal(0.0, perception.box_jitter_px, 4)
            miss = rng.uniform() < p_miss
            if miss:
                continue
            box = np.array([b["x_min_px"], b["y_min_px"], b["x_max_px"], b["y_max_px"]]) + jit
            box[[0, 2]] = np.clip(box[[0, 2]], -0.5, width_px - 0.5)
            box[[1, 3]] = np.clip(box[[1, 3]], -0.5, height_px - 0.5)
            if box[2] > box[0] and box[3] > box[1]:
                dets.append((int(b["plant_id"]), box))
        out.append(dets)
    return out


def localize(box: np.ndarray, K: np.ndarray, R: np.ndarray, C: np.ndarray) -> tuple[float, float, float]:
    """Nominal-camera ground position of a box, vehicle frame: (x centre, y near edge, y far edge)."""
    uc = 0.5 * (box[0] + box[2])
    x, y = pixel_to_ground(np.array([uc, uc, uc]), np.array([box[3], box[1], 0.5 * (box[1] + box[3])]), K, R, C)
    return float(x[2]), float(y[0]), float(y[1])


def speed_estimate(motion: Motion, t_s: float, window_s: float) -> float:
    """Encoder speed over the last ``window_s`` (what the on-board system can know at t)."""
    t0 = max(t_s - window_s, 0.0)
    if t_s - t0 <= 0:
        return float("nan")
    s = odometry_m(motion, np.array([t0, t_s]))
    return float((s[1] - s[0]) / (t_s - t0))


def decide(detections: list[list[tuple[int, np.ndarray]]], frame_t_s: np.ndarray, K: np.ndarray, R_nom: np.ndarray,
           C_nom: np.ndarray, rig: Rig, machine: MachineSpec, motion: Motion, trigger_line_px: float,
           t_end_s: float, rng: np.random.Generator) -> list[Decision]:
    """Schedule one spray per plant whose box is seen crossing the trigger line."""
    nozzles = np.asarray(rig.nozzle_x_m)
    done: set[int] = set()
    out = []
    h_over_vd = rig.nozzle_height_m / rig.droplet_speed_m_s
    for k, (dets, t_f) in enumerate(zip(detections, frame_t_s)):
        t_p = max(rng.normal(machine.processing_time_s, machine.processing_jitter_s), 0.3 * machine.processing_time_s)
        t_dec = float(t_f) + t_p
        for pid, box in dets:
            if pid in done or not (box[1] <= trigger_line_px <= box[3]):
                continue
            x_c, y_near, y_far = localize(box, K, R_nom, C_nom)
            nozzle = int(np.argmin(np.abs(nozzles - x_c)))
            length = y_far - y_near
            v = speed_estimate(motion, t_dec, rig.speed_window_s)
            if not (v > 1e-3) or length <= 0:
                continue
            done.add(pid)
            if rig.schedule_model == "delay_action":
                m = rig.margin_m
                t_d = (y_near - m) / v - rig.processing_time_s - rig.command_latency_s - rig.valve_open_s - h_over_vd
                t_a = (length + 2 * m) / v + rig.valve_open_s - rig.valve_close_s
                if t_a <= 0:
                    continue
                t_open = t_dec + max(t_d, 0.0)
                t_close = t_open + t_a
            elif rig.schedule_model == "distance_trigger":
                centre_odo = float(odometry_m(motion, t_f)[0]) + 0.5 * (y_near + y_far)
                t_open = _first_tick_within(motion, t_dec, centre_odo, 0.5 * length, machine.control_period_s, t_end_s)
                if t_open is None:
                    continue
                v_open = speed_estimate(motion, t_open, rig.speed_window_s)
                t_close = t_open + length / v_open
            else:
                raise ValueError(f"unknown schedule model {rig.schedule_model!r}")
            out.append(Decision(pid, nozzle, k, t_dec, t_open, t_close))
    return out


def _first_tick_within(motion: Motion, t_from_s: float, centre_odo_m: float, half_len_m: float,
                       period_s: float, t_end_s: float) -> float | None:
    """First control tick >= t_from where the encoder distance to the centre is <= L/2 (Nasir Eq 6)."""
    k0 = int(math.ceil(t_from_s / period_s - 1e-9))
    ticks = np.arange(k0, int(t_end_s / period_s)) * period_s
    if ticks.size == 0:
        return None
    ok = np.nonzero(centre_odo_m - odometry_m(motion, ticks) <= half_len_m)[0]
    return float(ticks[ok[0]]) if ok.size else None


def command_stream(decisions: list[Decision], n_nozzles: int) -> list[tuple[float, tuple[bool, ...]]]:
    """Merge overlapping sprays per nozzle and emit the valve states on every change, after an
    initial all-closed message at t = 0: [(t_s, open states)]."""
    per = [[] for _ in range(n_nozzles)]
    for d in sorted(decisions, key=lambda d: (d.t_open_s, d.nozzle)):
        iv = per[d.nozzle]
        if iv and d.t_open_s <= iv[-1][1]:
            iv[-1] = (iv[-1][0], max(iv[-1][1], d.t_close_s))
        else:
            iv.append((d.t_open_s, d.t_close_s))
    events = sorted({t for iv in per for pair in iv for t in pair})
    out = [(0.0, (False,) * n_nozzles)]
    for t in events:
        state = tuple(any(a <= t < b for a, b in iv) for iv in per)
        if state != out[-1][1]:
            out.append((t, state))
    return out
