"""The pipeline as typed, frozen sections: one dataclass per ``[section]`` of a pipeline file.

:func:`fieldeval.config.load_pipeline` is the one reader of pipeline files (TOML, checked
against ``schemas/pipeline.schema.json``); it returns a :class:`Pipeline` built here. Field
names carry their unit (``_m``, ``_s``, ``_pa``, ``_px``, ``_deg``, ``_lpm``); a field whose
default is ``None`` is optional and absent from the file. The defaults here are the values
used where a pipeline file is silent. This module imports nothing of fieldeval, so every
layer may use it.

The stage runner (:mod:`fieldeval.pipeline`) hands each stage a copy of the pipeline in
which only the sections the stage declares are readable (:meth:`Pipeline.only`): reading
another one raises :class:`UndeclaredSection`, so a stage's cache key always covers what it
read.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

#: Topic names used where a pipeline's ``[topics]`` is silent (docs/conventions.md).
DEFAULT_TOPICS: dict[str, str] = {
    "frames": "/camera/image/compressed",
    "camera_info": "/camera/camera_info",
    "wheels": "/wheel/joint_states",
    "pressure": "/boom/pressure",
    "pump": "/pump/command",
    "valves": "/valves/command",
    "gt_plants": "/ground_truth/plants",
    "gt_boxes": "/ground_truth/boxes",
    "gt_pose": "/ground_truth/boom_pose",
    "gt_stains": "/ground_truth/stains",
}

#: Default topics of the roles read only when a pipeline asks for them, not looked for by
#: every run (so they are not in DEFAULT_TOPICS): ``detections``, the robot's own
#: ``vision_msgs/msg/Detection2DArray`` boxes, replayed by ``[detect].detector = "recorded"``.
OPTIONAL_TOPICS: dict[str, str] = {"detections": "/camera/detections"}


class Section:
    """Common behaviour of the section dataclasses."""

    key: ClassVar[str]  # the section's name in a pipeline file

    def to_dict(self) -> dict[str, Any]:
        """The section as the pipeline file would spell it (optional fields that are unset left out)."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)
                if getattr(self, f.name) is not None}

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Section:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def _plain(value: Any) -> Any:
    if isinstance(value, Binding):
        return value.to_dict()
    return list(value) if isinstance(value, tuple) else value


@dataclass(frozen=True)
class PipelineInfo(Section):
    key: ClassVar[str] = "pipeline"
    name: str = ""
    paper: str = "none"
    seed: int = 0
    description: str | None = None


#: Roles whose ``[topics]`` value may be a binding table (:class:`Binding`) instead of a topic.
BINDABLE_ROLES: tuple[str, ...] = ("wheels", "pressure", "valves")


@dataclass(frozen=True)
class Binding:
    """A role bound by an inline table of ``[topics]`` (docs/conventions.md): its ``topic``
    (valves ``encoding = "per_topic"``: ``topics``, one per nozzle), the message ``type`` the
    log must carry, the ``field`` path, and the adapter's ``quantity`` / ``unit`` /
    ``encoding``; ``None`` where the table is silent. :mod:`fieldeval.logs.bindings` checks
    it against a log and reads it."""

    role: str
    topic: str | None = None
    topics: tuple[str, ...] | None = None
    type: str | None = None
    field: str | None = None
    quantity: str | None = None
    unit: str | None = None
    encoding: str | None = None

    @property
    def all_topics(self) -> tuple[str, ...]:
        return self.topics if self.topics else (self.topic,) if self.topic else ()

    def to_dict(self) -> dict[str, Any]:
        """The table as the pipeline file spells it (unset keys left out; no ``role``)."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)
                if f.name != "role" and getattr(self, f.name) is not None}


@dataclass(frozen=True)
class Topics(Section):
    """Role -> topic, or for :data:`BINDABLE_ROLES` a :class:`Binding`."""

    key: ClassVar[str] = "topics"
    frames: str = DEFAULT_TOPICS["frames"]
    camera_info: str = DEFAULT_TOPICS["camera_info"]
    wheels: str | Binding = DEFAULT_TOPICS["wheels"]
    pressure: str | Binding = DEFAULT_TOPICS["pressure"]
    pump: str = DEFAULT_TOPICS["pump"]
    valves: str | Binding = DEFAULT_TOPICS["valves"]
    gt_plants: str = DEFAULT_TOPICS["gt_plants"]
    gt_boxes: str = DEFAULT_TOPICS["gt_boxes"]
    gt_pose: str = DEFAULT_TOPICS["gt_pose"]
    gt_stains: str = DEFAULT_TOPICS["gt_stains"]
    detections: str | None = None          # unset: OPTIONAL_TOPICS["detections"], read by detector = "recorded"

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Topics:
        return cls(**{k: Binding(role=k, **{n: tuple(x) if isinstance(x, list) else x for n, x in v.items()})
                      if isinstance(v, dict) else v for k, v in values.items()})

    def topic(self, role: str) -> str:
        """The topic of ``role`` (of a per-topic valve binding: its first topic)."""
        value = getattr(self, role)
        if value is None:
            return OPTIONAL_TOPICS[role]
        return value.all_topics[0] if isinstance(value, Binding) else value


@dataclass(frozen=True)
class Rig(Section):
    """Camera, nozzles and wheels (Nasir Eq 1-5, Zhou Fig 5)."""

    key: ClassVar[str] = "rig"
    camera_height_m: float = 0.0
    nozzle_x_m: tuple[float, ...] = ()
    nozzle_height_m: float = 0.0
    wheel_radius_m: float = 0.0
    camera_tilt_deg: float = 0.0
    camera_x_m: float = 0.0
    camera_y_m: float = 0.0
    pattern_length_m: float = 0.0
    encoder_ticks_per_rev: int = 1024
    wheel_joints: tuple[str, ...] = ("wheel_left_joint", "wheel_right_joint")
    camera_matrix: tuple[float, ...] | None = None
    image_size_px: tuple[int, ...] | None = None

    @property
    def n_nozzles(self) -> int:
        return len(self.nozzle_x_m)


@dataclass(frozen=True)
class Detect(Section):
    key: ClassVar[str] = "detect"
    detector: str = "exg-otsu"
    decode_reduction: int | str = "auto"
    detect_width_px: int = 320
    min_area_px: int = 40
    min_exg: float = 20.0
    min_contrast_exg: float = 30.0
    max_vegetation_fraction: float = 0.7
    merge_distance_m: float = 0.05
    merge_min_fill: float = 0.4
    ignore_border_px: int = 2
    model: str | None = None
    model_sha256: str | None = None   # set by the loader: the model file's sha256 enters the cache key
    confidence: float | None = None
    input_size_px: int | None = None
    nms_iou: float | None = None
    threads: int | None = None
    layout: str | None = None
    exg_improved: dict[str, Any] | None = None


@dataclass(frozen=True)
class Localize(Section):
    key: ClassVar[str] = "localize"
    camera_model: str = "pinhole"
    pixels_per_mm: float | None = None


@dataclass(frozen=True)
class Register(Section):
    key: ClassVar[str] = "register"
    match_distance_m: float = 0.08
    min_observations: int = 2


@dataclass(frozen=True)
class Schedule(Section):
    """Nozzle timing (Zhou Eq 6-7 delay/action, Nasir Eq 6-7 distance trigger)."""

    key: ClassVar[str] = "schedule"
    model: str = "delay_action"
    margin_m: float = 0.01
    trigger_line_frac: float = 0.0
    processing_time_s: float = 0.03
    command_latency_s: float = 0.005
    valve_open_s: float = 0.045
    valve_close_s: float = 0.03
    droplet_speed_m_s: float = 8.0
    speed_window_s: float = 0.2
    min_open_s: float = 0.0


@dataclass(frozen=True)
class Actuate(Section):
    key: ClassVar[str] = "actuate"
    valve_open_s: float = 0.045
    valve_close_s: float = 0.03
    command_latency_s: float = 0.005
    nozzle_flow_lpm: float = 0.8
    nominal_pressure_pa: float = 300000.0
    flow_grid_hz: float = 50.0
    droplet_speed_m_s: float = 8.0
    volume_model: str = "hydraulics"


@dataclass(frozen=True)
class Deposition(Section):
    key: ClassVar[str] = "deposition"
    enabled: bool = False
    droplets_per_step: int = 20


@dataclass(frozen=True)
class Control(Section):
    """Boom pressure control (Nasir Eq 8-12)."""

    key: ClassVar[str] = "control"
    enabled: bool = True
    controllers: tuple[str, ...] = ("cascaded", "df_cascaded")
    volume_controller: str = "df_cascaded"
    relief_nozzles: float = 2.0
    p_ref_pa: float | None = None
    relief_crack_frac: float | None = None


@dataclass(frozen=True)
class Evaluate(Section):
    key: ClassVar[str] = "evaluate"
    detection_iou: float = 0.5
    bootstrap_samples: int = 2000
    command_tolerance_s: float = 0.05


@dataclass(frozen=True)
class Survey(Section):
    """Ground truth from a field survey (fieldeval/logs/survey.py): CSV or JSON files of the
    surveyed plants and the measured stains, in the field frame whose origin is the nozzle
    line at the first travel sample (``boom_start_y_m``) and the boom centre (``boom_x_m``)."""

    key: ClassVar[str] = "survey"
    plants: str | None = None
    stains: str | None = None
    boom_start_y_m: float = 0.0
    boom_x_m: float = 0.0
    plants_sha256: str | None = None   # set by the loader: each file's sha256 enters the read stage's cache key
    stains_sha256: str | None = None


#: Section classes in data-flow order (the order of a pipeline file).
SECTIONS: tuple[type[Section], ...] = (PipelineInfo, Topics, Rig, Detect, Localize, Register, Schedule, Actuate,
                                       Deposition, Control, Evaluate, Survey)
SECTION_NAMES: tuple[str, ...] = tuple(c.key for c in SECTIONS)
_ATTR = {"pipeline": "info"}  # the [pipeline] section is Pipeline.info


def defaults() -> dict[str, dict[str, Any]]:
    """The values used where a pipeline file is silent, as a pipeline-file dict. Sections
    with required keys (``[pipeline].name``, the rig geometry) have no default for those."""
    out = {c.key: c().to_dict() for c in SECTIONS}
    out["pipeline"].pop("name")
    for key in ("camera_height_m", "nozzle_x_m", "nozzle_height_m", "wheel_radius_m"):
        out["rig"].pop(key)
    return out


class UndeclaredSection(AttributeError):
    """A stage read a pipeline section it did not declare in ``@stage(sections=...)``."""


@dataclass(frozen=True)
class _Hidden:
    section: str
    readers: tuple[str, ...]

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("__"):
            raise AttributeError(attr)
        raise UndeclaredSection(f"pipeline section [{self.section}] is not declared by this stage "
                                f"(it declares {', '.join(self.readers) or 'none'}); add it to @stage(sections=...)")


@dataclass(frozen=True)
class Pipeline:
    """A validated pipeline: its sections, the file it came from and any ``--set`` overrides."""

    info: PipelineInfo
    topics: Topics
    rig: Rig
    detect: Detect = field(default_factory=Detect)
    localize: Localize = field(default_factory=Localize)
    register: Register = field(default_factory=Register)
    schedule: Schedule = field(default_factory=Schedule)
    actuate: Actuate = field(default_factory=Actuate)
    deposition: Deposition = field(default_factory=Deposition)
    control: Control = field(default_factory=Control)
    evaluate: Evaluate = field(default_factory=Evaluate)
    survey: Survey = field(default_factory=Survey)
    source: str = ""
    overrides: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def from_dict(cls, cfg: dict[str, dict[str, Any]], source: str = "",
                  overrides: tuple[tuple[str, Any], ...] = ()) -> Pipeline:
        """From a merged, schema-valid pipeline dict (every section present)."""
        return cls(**{_ATTR.get(c.key, c.key): c.from_dict(cfg.get(c.key, {})) for c in SECTIONS},
                   source=source, overrides=overrides)

    def section(self, name: str) -> Section:
        """A section by its pipeline-file name (``"schedule"``, ``"pipeline"``...)."""
        if name not in SECTION_NAMES:
            raise KeyError(f"no pipeline section [{name}] (sections: {', '.join(SECTION_NAMES)})")
        return getattr(self, _ATTR.get(name, name))

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Every section as the pipeline file spells it (what manifest.json records)."""
        return {name: self.section(name).to_dict() for name in SECTION_NAMES}

    def only(self, sections: tuple[str, ...]) -> Pipeline:
        """This pipeline with only ``sections`` readable; any other raises UndeclaredSection."""
        unknown = set(sections) - set(SECTION_NAMES)
        if unknown:
            raise KeyError(f"unknown pipeline sections {sorted(unknown)}")
        hidden = {_ATTR.get(n, n): _Hidden(n, tuple(sections)) for n in SECTION_NAMES if n not in sections}
        return dataclasses.replace(self, **hidden)
