"""Vehicle motion, vibration and wheel encoders of the simulated machine.

Field frame of docs/conventions.md: x lateral, y along track, z up. The chassis moves along
+y at a fluctuating speed; the boom sways along track relative to it, so the true boom
position is ``b(t) = chassis(t) + sway(t)`` with ``b(0) = 0``. The camera rides on the
chassis and pitches, rolls and bobs. Wheels turn ``(1 + slip)`` times the ground distance
and their encoders count whole ticks. All vibrations are sums of sinusoids, so each is
smooth, cheap to evaluate at any time and bounded by the sum of its amplitudes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fieldeval.geometry import camera_centre, camera_rotation

from .rig import Rig
from .scenarios import MotionSpec, VibrationSpec

GRID_DT_S = 0.001


@dataclass(frozen=True)
class Sines:
    """x(t) = sum_k a_k sin(2 pi f_k t + phi_k); |x| <= sum(a_k) = peak."""

    amps: np.ndarray
    freqs_hz: np.ndarray
    phases_rad: np.ndarray

    @property
    def peak(self) -> float:
        return float(np.sum(np.abs(self.amps)))


def make_sines(rng: np.random.Generator, peak: float, f_lo_hz: float, f_hi_hz: float, n: int = 3) -> Sines:
    """Random band-limited wobble whose amplitudes add up to ``peak`` exactly."""
    w = rng.uniform(0.5, 1.5, n)
    freqs = rng.uniform(f_lo_hz, f_hi_hz, n)
    phases = rng.uniform(0.0, 2.0 * math.pi, n)
    return Sines(amps=peak * w / w.sum(), freqs_hz=freqs, phases_rad=phases)


def eval_sines(s: Sines, t_s) -> np.ndarray:
    t = np.asarray(t_s, dtype=float)
    out = np.zeros(t.shape)
    for a, f, ph in zip(s.amps, s.freqs_hz, s.phases_rad):
        out += a * np.sin(2.0 * math.pi * f * t + ph)
    return out


@dataclass(frozen=True)
class Motion:
    """True motion on a 1 kHz grid plus analytic vibrations. Times in s from t0."""

    t_s: np.ndarray             # grid
    speed_m_s: np.ndarray       # true ground speed of the chassis
    chassis_y_m: np.ndarray     # chassis along-track position (b minus sway)
    slip: np.ndarray            # (n, 2) left/right wheel slip ratio
    wheel_rad: np.ndarray       # (n, 2) true continuous wheel angles
    cam_pitch: Sines            # rad, added to the tilt
    cam_roll: Sines             # rad
    cam_dz: Sines               # m, camera height change
    boom_sway: Sines            # m, along track
    boom_dz: Sines              # m, nozzle height change
    tick_rad: float
    wheel_radius_m: float


def make_motion(spec: MotionSpec, vib: VibrationSpec, rig: Rig, duration_s: float,
                rng: np.random.Generator) -> Motion:
    """Speed = v (1 + slow wobble); slip = mean + slow wobble (>= 0); wheel angle integrates
    v (1 + slip) / r from a random encoder phase."""
    n = int(math.ceil(duration_s / GRID_DT_S)) + 2
    t = np.arange(n) * GRID_DT_S
    speed_wob = make_sines(rng, spec.speed_fluct_frac, 0.03, 0.3)
    speed_jit = make_sines(rng, spec.speed_jitter_frac, 1.0, 3.0)
    speed = spec.speed_m_s * (1.0 + eval_sines(speed_wob, t) + eval_sines(speed_jit, t))
    f_lo, f_hi = vib.freq_lo_hz, vib.freq_hi_hz
    sway = make_sines(rng, vib.boom_sway_m, f_lo, f_hi)
    cam_pitch = make_sines(rng, vib.cam_pitch_rad, f_lo, f_hi)
    cam_roll = make_sines(rng, vib.cam_roll_rad, f_lo, f_hi)
    cam_dz = make_sines(rng, vib.cam_height_m, f_lo, f_hi)
    boom_dz = make_sines(rng, vib.boom_height_m, f_lo, f_hi)
    travel = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * GRID_DT_S)])
    chassis = travel - float(eval_sines(sway, 0.0))  # so that b(0) = chassis(0) + sway(0) = 0
    slip_wob = make_sines(rng, spec.slip_amp, 0.03, 0.3)
    common = np.clip(spec.slip_mean + eval_sines(slip_wob, t), 0.0, None)
    half = 0.5 * spec.slip_lr_diff
    slip = np.stack([np.clip(common + half, 0.0, None), np.clip(common - half, 0.0, None)], axis=1)
    rate = speed[:, None] * (1.0 + slip) / rig.wheel_radius_m
    start = rng.uniform(0.0, 2000.0, 2) * rig.tick_rad  # encoders do not start at zero
    wheel = start + np.concatenate([np.zeros((1, 2)), np.cumsum(0.5 * (rate[1:] + rate[:-1]) * GRID_DT_S, axis=0)])
    return Motion(t_s=t, speed_m_s=speed, chassis_y_m=chassis, slip=slip, wheel_rad=wheel,
                  cam_pitch=cam_pitch, cam_roll=cam_roll, cam_dz=cam_dz, boom_sway=sway, boom_dz=boom_dz,
                  tick_rad=rig.tick_rad, wheel_radius_m=rig.wheel_radius_m)


def chassis_y(m: Motion, t_s) -> np.ndarray:
    return np.interp(t_s, m.t_s, m.chassis_y_m)


def boom_y(m: Motion, t_s) -> np.ndarray:
    """True along-track boom position b(t) in the field frame (chassis + sway)."""
    return chassis_y(m, t_s) + eval_sines(m.boom_sway, t_s)


def boom_z(m: Motion, rig: Rig, t_s) -> np.ndarray:
    """True nozzle height over the ground."""
    return rig.nozzle_height_m + eval_sines(m.boom_dz, t_s)


def time_at_chassis_y(m: Motion, y_m: float) -> float:
    """First grid time at which the chassis has reached ``y_m`` (the grid must reach it)."""
    i = int(np.searchsorted(m.chassis_y_m, y_m))
    if i >= len(m.t_s):
        raise ValueError(f"motion grid ends at y = {m.chassis_y_m[-1]:.3f} m before {y_m:.3f} m")
    return float(m.t_s[i])


def true_camera(m: Motion, rig: Rig, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """True camera rotation (camera -> field) and centre (field frame) at time t."""
    pitch = float(eval_sines(m.cam_pitch, t_s))
    roll = float(eval_sines(m.cam_roll, t_s))
    dz = float(eval_sines(m.cam_dz, t_s))
    R = camera_rotation(rig.camera_tilt_rad + pitch, roll)
    C = camera_centre(rig.camera_height_m + dz, rig.camera_x_m, float(chassis_y(m, t_s)) + rig.camera_y_m)
    return R, C


def nominal_camera(rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """The camera the on-board system believes in: vehicle frame (origin under the boom)."""
    return camera_rotation(rig.camera_tilt_rad), camera_centre(rig.camera_height_m, rig.camera_x_m, rig.camera_y_m)


def wheel_ticks(m: Motion, t_s) -> np.ndarray:
    """Encoder counts (n, 2) at times t: whole ticks of the true wheel angles."""
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    ang = np.stack([np.interp(t, m.t_s, m.wheel_rad[:, k]) for k in range(2)], axis=1)
    return np.floor(ang / m.tick_rad).astype(np.int64)


def wheel_positions_rad(m: Motion, t_s) -> np.ndarray:
    """What a JointState reports: the counted angle, ticks * 2 pi / ticks_per_rev."""
    return wheel_ticks(m, t_s) * m.tick_rad


def odometry_m(m: Motion, t_s) -> np.ndarray:
    """On-board along-track distance since t = 0 from the counted ticks (conventions:
    s = mean(left, right angle change) * wheel radius). Knows nothing of slip."""
    ticks = wheel_ticks(m, t_s)
    t0 = wheel_ticks(m, 0.0)[0]
    return (ticks - t0).mean(axis=1) * m.tick_rad * m.wheel_radius_m
