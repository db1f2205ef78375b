"""Simulator scenarios: the field, the sensors and the *true* machine of each sample log.

The rig geometry and the nominal timing come from the scenario's pipeline file (rig.py);
everything here is what the real world adds: the camera's intrinsics and frame rate, the
speed profile, slip, vibration, lighting, the on-board detector's errors and the machine's
true latencies, which are close to but never exactly the pipeline's nominal ones.

Vibration amplitudes are peak values (bounds): each vibration is a sum of sinusoids whose
amplitudes add up to the number given here.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from fieldeval.errors import FieldevalError


@dataclass(frozen=True)
class CameraSpec:
    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    fps: float
    jpeg_quality: int = 80

    def resized(self, width_px: int | None, height_px: int | None, fps: float | None) -> CameraSpec:
        """Same field of view at another size (intrinsics scale with the image) or frame rate."""
        w = int(width_px or self.width_px)
        h = int(height_px or self.height_px)
        sx, sy = w / self.width_px, h / self.height_px
        return replace(self, width_px=w, height_px=h, fx_px=self.fx_px * sx, fy_px=self.fy_px * sy,
                       cx_px=(self.cx_px + 0.5) * sx - 0.5, cy_px=(self.cy_px + 0.5) * sy - 0.5,
                       fps=float(fps or self.fps))


@dataclass(frozen=True)
class MotionSpec:
    speed_m_s: float
    speed_fluct_frac: float = 0.0     # peak slow (0.03-0.3 Hz) relative speed change
    speed_jitter_frac: float = 0.0    # peak fast (1-3 Hz) relative speed change
    slip_mean: float = 0.0            # wheels turn (1 + slip) times the ground distance
    slip_amp: float = 0.0             # peak slow change of slip
    slip_lr_diff: float = 0.0         # left minus right slip


@dataclass(frozen=True)
class VibrationSpec:
    cam_pitch_rad: float = 0.0
    cam_roll_rad: float = 0.0
    cam_height_m: float = 0.0
    boom_sway_m: float = 0.0          # along track
    boom_height_m: float = 0.0
    freq_lo_hz: float = 2.0
    freq_hi_hz: float = 6.0


@dataclass(frozen=True)
class FieldSpec:
    ground: str                       # "belt" | "flat" | "soil" | "cracked"
    plant_kind: str                   # "plastic" | "cabbage" | "tobacco"
    plants_per_row: int
    spacing_m: float
    spacing_jitter_m: float
    lateral_jitter_m: float
    row_stagger_m: float              # odd rows shifted along track by this
    plant_size_m: tuple[float, float]  # canopy diameter range
    weed_clusters_per_m2: float = 0.0
    mosaic_res_m: float = 0.002
    lead_m: float = 0.15              # first plant this far beyond the camera's far edge at t0
    tail_m: float = 0.6               # log ends when the boom is this far past the last plant


@dataclass(frozen=True)
class LightingSpec:
    drift_frac: float = 0.01          # slow global gain drift (peak)
    wb_drift_frac: float = 0.005      # slow per-channel white-balance drift (peak)
    clouds_per_min: float = 0.0       # sudden illumination changes (sun behind / out of a cloud)
    cloud_log_gain: float = 0.5       # size of the step, natural log of the brightness ratio
    cloud_duration_s: tuple[float, float] = (0.6, 1.6)
    autoexposure_tau_s: float = 0.35  # the camera undoes a step with this time constant
    shadow_strength: float = 0.0      # darkening inside the machine's shadow
    uneven_frac: float = 0.05         # static uneven lighting across the image (peak)
    vignette: float = 0.12
    noise_sd: float = 2.0             # sensor noise, 8-bit levels
    blur_sigma_px: float = 0.6


@dataclass(frozen=True)
class MachineSpec:
    """The true timing of the simulated machine (compare with the pipeline's [schedule])."""

    processing_time_s: float
    processing_jitter_s: float
    command_latency_s: float          # t_e
    valve_open_s: float               # Y1
    valve_close_s: float              # Y2
    droplet_speed_m_s: float          # v_d
    control_period_s: float = 0.005   # on-board loop that checks the distance trigger


@dataclass(frozen=True)
class PerceptionSpec:
    """Errors of the on-board detector, modelled from the ground truth."""

    box_jitter_px: float = 1.0
    miss_prob: float = 0.0            # per frame and plant, in ordinary light
    miss_prob_glare: float = 0.0      # while the exposure is off after a sudden change
    glare_log_gain: float = 0.15      # |exposure error| above which detection suffers


@dataclass(frozen=True)
class HydraulicsSpec:
    """The boom's pressure control (the plant is fieldeval.hydraulics, calibrated to Nasir Table 4)."""

    controller: str = "cascaded"      # "cascaded" (Nasir Eq 10) or "df_cascaded" (Eq 11)
    sensor_period_s: float = 0.005    # 200 Hz pressure sensor
    pump_period_s: float = 0.02       # 50 Hz pump command in the log
    relief_crack_frac: float = 1.25   # relief valve opens above this many times the set point
    relief_nozzles: float = 2.0       # ... and passes this many nozzles' flow 25 % of the set point above it


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    pipeline: str
    seed: int
    camera: CameraSpec
    motion: MotionSpec
    vibration: VibrationSpec
    field: FieldSpec
    lighting: LightingSpec
    machine: MachineSpec
    perception: PerceptionSpec
    hydraulics: HydraulicsSpec


_ZHOU_CAMERA = CameraSpec(width_px=320, height_px=240, fx_px=230.0, fy_px=230.0, cx_px=159.5, cy_px=119.5, fps=12.0)
# Nasir Table 3: f = 3.3 mm; the C922 has a 78 deg diagonal field of view, i.e. f = 495 px at 640x480.
_NASIR_CAMERA = CameraSpec(width_px=640, height_px=480, fx_px=495.0, fy_px=495.0, cx_px=319.5, cy_px=239.5, fps=10.0)
_ZHOU_MACHINE = MachineSpec(processing_time_s=0.033, processing_jitter_s=0.004, command_latency_s=0.006,
                            valve_open_s=0.048, valve_close_s=0.027, droplet_speed_m_s=7.5)
_ZHOU_PUMP = HydraulicsSpec(controller="cascaded")

SCENARIOS: dict[str, Scenario] = {s.name: s for s in [
    Scenario(
        name="zhou2021_E1",
        description="Zhou E1: indoor conveyor at 0.40 m/s, plastic plants on a belt, no vibration, no slip, 4 channels",
        pipeline="zhou2021.toml", seed=2101, camera=_ZHOU_CAMERA,
        motion=MotionSpec(speed_m_s=0.40),
        vibration=VibrationSpec(),
        field=FieldSpec(ground="belt", plant_kind="plastic", plants_per_row=14, spacing_m=0.50,
                        spacing_jitter_m=0.03, lateral_jitter_m=0.01, row_stagger_m=0.25,
                        plant_size_m=(0.18, 0.23), mosaic_res_m=0.002),
        lighting=LightingSpec(drift_frac=0.01, wb_drift_frac=0.005, uneven_frac=0.06, noise_sd=1.8),
        machine=_ZHOU_MACHINE,
        perception=PerceptionSpec(box_jitter_px=0.5),
        hydraulics=_ZHOU_PUMP,
    ),
    Scenario(
        name="zhou2021_E2",
        description="Zhou E2: tractor on flat ground at 0.9 m/s, rectangle-shaped plastic plants, moderate vibration",
        pipeline="zhou2021.toml", seed=2102, camera=_ZHOU_CAMERA,
        motion=MotionSpec(speed_m_s=0.90, speed_fluct_frac=0.02, speed_jitter_frac=0.008,
                          slip_mean=0.01, slip_amp=0.004, slip_lr_diff=0.002),
        vibration=VibrationSpec(cam_pitch_rad=0.006, cam_roll_rad=0.006, cam_height_m=0.004,
                                boom_sway_m=0.004, boom_height_m=0.010, freq_lo_hz=2.0, freq_hi_hz=6.0),
        field=FieldSpec(ground="flat", plant_kind="plastic", plants_per_row=14, spacing_m=0.50,
                        spacing_jitter_m=0.04, lateral_jitter_m=0.015, row_stagger_m=0.25,
                        plant_size_m=(0.18, 0.23), mosaic_res_m=0.002),
        lighting=LightingSpec(drift_frac=0.05, wb_drift_frac=0.02, clouds_per_min=3.0, cloud_log_gain=0.5,
                              shadow_strength=0.35, uneven_frac=0.08, noise_sd=2.2),
        machine=replace(_ZHOU_MACHINE, processing_jitter_s=0.005),
        perception=PerceptionSpec(box_jitter_px=1.0, miss_prob=0.01, miss_prob_glare=0.4),
        hydraulics=_ZHOU_PUMP,
    ),
    Scenario(
        name="zhou2021_E3",
        description="Zhou E3: tractor in a Chinese-cabbage field at 0.9 m/s, strong vibration, slip, uneven light, weeds",
        pipeline="zhou2021.toml", seed=2103, camera=_ZHOU_CAMERA,
        motion=MotionSpec(speed_m_s=0.90, speed_fluct_frac=0.03, speed_jitter_frac=0.012,
                          slip_mean=0.025, slip_amp=0.012, slip_lr_diff=0.004),
        vibration=VibrationSpec(cam_pitch_rad=0.015, cam_roll_rad=0.015, cam_height_m=0.012,
                                boom_sway_m=0.010, boom_height_m=0.030, freq_lo_hz=1.5, freq_hi_hz=5.0),
        field=FieldSpec(ground="soil", plant_kind="cabbage", plants_per_row=14, spacing_m=0.50,
                        spacing_jitter_m=0.05, lateral_jitter_m=0.02, row_stagger_m=0.25,
                        plant_size_m=(0.19, 0.24), weed_clusters_per_m2=0.8, mosaic_res_m=0.002),
        lighting=LightingSpec(drift_frac=0.08, wb_drift_frac=0.03, clouds_per_min=4.0, cloud_log_gain=0.6,
                              shadow_strength=0.45, uneven_frac=0.20, noise_sd=2.5),
        machine=replace(_ZHOU_MACHINE, processing_jitter_s=0.006),
        perception=PerceptionSpec(box_jitter_px=1.5, miss_prob=0.02, miss_prob_glare=0.5),
        hydraulics=_ZHOU_PUMP,
    ),
    Scenario(
        name="nasir2023_tobacco",
        description="Nasir: 5-row tobacco field at 0.8 m/s, camera 2 m / 18 deg, grass weeds, cracked soil, 640x480",
        pipeline="nasir2023.toml", seed=2301, camera=_NASIR_CAMERA,
        motion=MotionSpec(speed_m_s=0.80, speed_fluct_frac=0.03, speed_jitter_frac=0.01,
                          slip_mean=0.025, slip_amp=0.01, slip_lr_diff=0.003),
        vibration=VibrationSpec(cam_pitch_rad=0.012, cam_roll_rad=0.012, cam_height_m=0.015,
                                boom_sway_m=0.010, boom_height_m=0.030, freq_lo_hz=1.5, freq_hi_hz=5.0),
        field=FieldSpec(ground="cracked", plant_kind="tobacco", plants_per_row=12, spacing_m=0.60,
                        spacing_jitter_m=0.05, lateral_jitter_m=0.03, row_stagger_m=0.0,
                        plant_size_m=(0.15, 0.25), weed_clusters_per_m2=8.0, mosaic_res_m=0.004),
        lighting=LightingSpec(drift_frac=0.05, wb_drift_frac=0.02, clouds_per_min=3.0, cloud_log_gain=0.5,
                              shadow_strength=0.40, uneven_frac=0.10, noise_sd=2.2),
        machine=MachineSpec(processing_time_s=0.017, processing_jitter_s=0.003, command_latency_s=0.006,
                            valve_open_s=0.033, valve_close_s=0.028, droplet_speed_m_s=7.0),
        perception=PerceptionSpec(box_jitter_px=2.0, miss_prob=0.02, miss_prob_glare=0.5),
        # Nasir's sprayer: the cascade with the disturbance-attenuation feed-forward (Eq 11)
        hydraulics=HydraulicsSpec(controller="df_cascaded"),
    ),
]}


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise FieldevalError(f"unknown scenario {name!r}; known scenarios: {', '.join(sorted(SCENARIOS))}") from None
