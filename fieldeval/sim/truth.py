"""Ground truth: per-frame plant boxes and the stains the recorded valve commands wetted.

Boxes: the plant's true canopy outline on the ground projected with the *true* camera pose
(Nasir Eq 1-3), its axis-aligned extent clipped to the image. Image coordinates are
continuous with pixel centres at integers (geometry.py), so an image spans
[-0.5, W - 0.5] x [-0.5, H - 0.5]. Projecting the outline (not only the four corners of the
ground box) gives the box that the rendered canopy really occupies: for a tilted camera the
corners of the ground box project outside the canopy's image extent.

Stains (docs/conventions.md, "Spray physics"): a valve commanded open at t_c delivers full
flow from t_on = t_c + t_e + Y1 and stops at t_off = t_c' + t_e + Y2; droplets land h / v_d
later, h the true nozzle height when they leave; the band wetted is
[b(t_on + h/v_d) - p/2, b(t_off + h/v_d) + p/2] with b the true boom position (sway included).
"""

from __future__ import annotations

import numpy as np

from fieldeval.geometry import ground_to_image_homography

from .field import Plant
from .rig import Rig
from .scenarios import MachineSpec
from .vehicle import Motion, boom_y, boom_z


def frame_boxes(plants: list[Plant], K: np.ndarray, R: np.ndarray, C: np.ndarray, width_px: int, height_px: int,
                y_window_m: tuple[float, float]) -> list[dict]:
    """GT boxes of the plants visible in one frame (``y_window_m`` pre-selects candidates)."""
    H = ground_to_image_homography(K, R, C)
    lo_u, hi_u, lo_v, hi_v = -0.5, width_px - 0.5, -0.5, height_px - 0.5
    out = []
    for p in plants:
        if p.y_max_m < y_window_m[0] or p.y_min_m > y_window_m[1]:
            continue
        pts = np.column_stack([p.outline_m, np.ones(len(p.outline_m))])
        uvw = pts @ H.T
        if np.any(uvw[:, 2] <= 0):
            continue
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        box = [float(u.min()), float(v.min()), float(u.max()), float(v.max())]
        clipped = [max(box[0], lo_u), max(box[1], lo_v), min(box[2], hi_u), min(box[3], hi_v)]
        if clipped[2] - clipped[0] < 1.0 or clipped[3] - clipped[1] < 1.0:
            continue
        out.append({"plant_id": p.id, "x_min_px": round(clipped[0], 3), "y_min_px": round(clipped[1], 3),
                    "x_max_px": round(clipped[2], 3), "y_max_px": round(clipped[3], 3),
                    "truncated": bool(clipped != box)})
    return out


def valve_intervals(commands: list[tuple[float, tuple[bool, ...]]], n_nozzles: int,
                    t_end_s: float) -> list[list[tuple[float, float]]]:
    """Per nozzle, the (open command time, close command time) pairs of a recorded command
    stream [(t_s, open states)]; a valve still open at the end closes at ``t_end_s``."""
    out: list[list[tuple[float, float]]] = [[] for _ in range(n_nozzles)]
    since: list[float | None] = [None] * n_nozzles
    for t, states in commands:
        for i, st in enumerate(states):
            if st and since[i] is None:
                since[i] = t
            elif not st and since[i] is not None:
                out[i].append((since[i], t))
                since[i] = None
    for i, s in enumerate(since):
        if s is not None:
            out[i].append((s, t_end_s))
    return out


def stains(intervals: list[list[tuple[float, float]]], motion: Motion, rig: Rig, machine: MachineSpec) -> list[dict]:
    """The bands wetted by each (open, close) command pair, per conventions.md."""
    half_p = rig.pattern_length_m / 2
    out = []
    for nozzle, pairs in enumerate(intervals):
        for t_c, t_c2 in pairs:
            t_on = t_c + machine.command_latency_s + machine.valve_open_s
            t_off = t_c2 + machine.command_latency_s + machine.valve_close_s
            if t_off <= t_on:  # closed again before it ever gave full flow: nothing lands
                continue
            land_on = t_on + float(boom_z(motion, rig, t_on)) / machine.droplet_speed_m_s
            land_off = t_off + float(boom_z(motion, rig, t_off)) / machine.droplet_speed_m_s
            out.append({"nozzle": nozzle, "y_start_m": round(float(boom_y(motion, land_on)) - half_p, 6),
                        "y_end_m": round(float(boom_y(motion, land_off)) + half_p, 6)})
    out.sort(key=lambda s: (s["nozzle"], s["y_start_m"]))
    return out


def valve_opening(intervals: list[list[tuple[float, float]]], t_s: np.ndarray, machine: MachineSpec) -> np.ndarray:
    """Opening fraction (n_t, n_nozzles) of each valve on the grid ``t_s``: closed until
    t_c + t_e + Y1/2, opening linearly to full flow at t_c + t_e + Y1; closing linearly from
    t_c' + t_e + Y2/2 to no flow at t_c' + t_e + Y2 (the conventions' full-flow window)."""
    te, y1, y2 = machine.command_latency_s, machine.valve_open_s, machine.valve_close_s
    out = np.zeros((len(t_s), len(intervals)))
    for i, pairs in enumerate(intervals):
        for t_c, t_c2 in pairs:
            a, b = t_c + te + 0.5 * y1, t_c + te + y1
            c, d = t_c2 + te + 0.5 * y2, t_c2 + te + y2
            j0, j1 = np.searchsorted(t_s, [min(a, c), d])
            seg = t_s[j0:j1]
            up = np.clip((seg - a) / (b - a), 0.0, 1.0)
            down = np.clip((d - seg) / (d - c), 0.0, 1.0)
            out[j0:j1, i] = np.maximum(out[j0:j1, i], np.minimum(up, down))
    return out
