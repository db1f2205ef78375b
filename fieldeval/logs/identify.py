"""Which topic of a log is which role, guessed from message types and shapes only (for
``fieldeval inspect --draft-pipeline``, :mod:`fieldeval.inspection`).

:func:`identify_roles` binds a role only where the log leaves one choice: exactly one image
topic -> frames; one CameraInfo (or the one beside the frames) -> camera_info; one JointState
with the base pipeline's wheel joints, else one Odometry, TwistStamped or NavSatFix -> wheels
with its default adapter (docs/conventions.md); one FluidPressure -> pressure; one
ValveCommand, else one multi-array whose first message is as long as the nozzle list ->
valves per_nozzle; String topics whose first message names a ground-truth schema. A unit the
type does not state is never guessed: such a role stays unbound, with a line ready to bind it
by hand. Each role comes with its reason (a TOML comment in the draft).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..errors import FieldevalError
from ..sections import Pipeline
from .bindings import (
    BITMASK_TYPES,
    BOOL,
    FLUID_PRESSURE,
    JOINT_STATE,
    MULTIARRAY_TYPES,
    NAV_SAT_FIX,
    NUMERIC_STD,
    ODOMETRY,
    POSE_STAMPED,
    PRESSURE_UNITS,
    TWIST_STAMPED,
    VALVE_COMMAND,
    binding_problem,
)
from .reader import Log

CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
#: Travel adapters proposed (docs/conventions.md default adapters), in order of preference:
#: type -> (binding keys after topic and type, what the comment says it measures).
TRAVEL = {
    JOINT_STATE: ({"field": "position", "quantity": "wheel_angle", "unit": "rad"},
                  "mean wheel angle x [rig].wheel_radius_m"),
    ODOMETRY: ({"field": "pose.pose.position", "quantity": "position", "unit": "m"},
               "along-track distance = path length of pose.pose.position"),
    TWIST_STAMPED: ({"field": "twist.linear.x", "quantity": "speed", "unit": "m/s"},
                    "along-track speed twist.linear.x, integrated"),
    NAV_SAT_FIX: ({"quantity": "fix", "unit": "deg"},
                  "along-track distance = path length of the fixes on a local tangent plane"),
}
GT_SCHEMA_IDS = {"fieldeval/ground_truth_plants/1": "gt_plants", "fieldeval/ground_truth_boxes/1": "gt_boxes",
                 "fieldeval/ground_truth_stains/1": "gt_stains"}
ROLE_ORDER = ("frames", "camera_info", "wheels", "pressure", "pump", "valves", "detections", "gt_plants", "gt_boxes",
              "gt_pose", "gt_stains")
DETECTION_ARRAY = "vision_msgs/msg/Detection2DArray"


@dataclass(frozen=True)
class RoleDraft:
    """One role of a drafted ``[topics]``: its value (a topic or a binding table; None: not
    bound), why (the TOML comment), and lines ready to bind it by hand (written commented out)."""

    role: str
    value: str | dict[str, Any] | None
    why: str
    ready: tuple[str, ...] = ()

    @property
    def bound(self) -> bool:
        return self.value is not None


def toml_string(text: str) -> str:
    """A TOML basic string (quotes, backslashes and control characters escaped)."""
    out = []
    for ch in text:
        if ch in ('"', "\\"):
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def toml_value(value: str | dict[str, Any]) -> str:
    """A topic as a TOML string, a binding as an inline table."""
    if isinstance(value, str):
        return toml_string(value)
    parts = [f"{k} = " + ("[" + ", ".join(toml_string(x) for x in v) + "]" if isinstance(v, (list, tuple))
                          else toml_string(str(v))) for k, v in value.items()]
    return "{ " + ", ".join(parts) + " }"


def first_message(log: Log, topic: str) -> Any:
    """The first decoded message of ``topic`` (None if it has none or it does not decode)."""
    it = log.raw_messages([topic])
    try:
        for _, t, payload in it:
            try:
                return log.decode(topic, payload, t)
            except FieldevalError:
                return None
    finally:
        close = getattr(it, "close", None)
        if close:
            close()
    return None


def _bind(topic: str, msgtype: str, **keys: Any) -> dict[str, Any]:
    return {"topic": topic, "type": msgtype, **keys}


def _per_nozzle(topic: str, msgtype: str) -> dict[str, Any]:
    return _bind(topic, msgtype, field="data", encoding="per_nozzle")


def _short(msgtype: str) -> str:
    return msgtype.rsplit("/", 1)[-1]


@dataclass
class _Log:
    """The log as the guesses see it: topics with messages, by type."""

    log: Log
    types: dict[str, str]              # topic -> type

    def of(self, *msgtypes: str) -> list[str]:
        return sorted(t for t, ty in self.types.items() if ty in msgtypes)


def _frames(v: _Log) -> RoleDraft:
    images = v.of("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
    if len(images) == 1:
        return RoleDraft("frames", images[0], f"the only {v.types[images[0]]} topic")
    if images:
        kinds = "/".join(sorted({_short(v.types[t]) for t in images}))
        return RoleDraft("frames", None, f"{len(images)} {kinds} topics: {', '.join(images)}; choose one",
                         tuple(f"frames = {toml_string(t)}" for t in images))
    return RoleDraft("frames", None, "no sensor_msgs/msg/CompressedImage or Image topic in the log")


def _camera_info(v: _Log, base: Pipeline, frames: str | None) -> RoleDraft:
    infos = v.of(CAMERA_INFO)
    if len(infos) == 1:
        return RoleDraft("camera_info", infos[0], f"the only {CAMERA_INFO} topic")
    if infos:
        ns = frames.rsplit("/", 2)[0] if frames and frames.count("/") >= 2 else ""
        beside = [t for t in infos if ns and t.startswith(ns + "/")]
        if len(beside) == 1:
            return RoleDraft("camera_info", beside[0], f"the {CAMERA_INFO} topic beside the frames topic {frames} "
                                                       f"(of {len(infos)})")
        return RoleDraft("camera_info", None, f"{len(infos)} {CAMERA_INFO} topics: {', '.join(infos)}; choose the "
                         "frames camera's", tuple(f"camera_info = {toml_string(t)}" for t in infos))
    fallback = ("BASE's [rig].camera_matrix and image_size_px are used" if base.rig.camera_matrix is not None
                else "set [rig].camera_matrix = [fx, fy, cx, cy] and image_size_px = [w, h]")
    return RoleDraft("camera_info", None, f"no {CAMERA_INFO} topic in the log: {fallback}")


def _wheels(v: _Log, base: Pipeline) -> RoleDraft:
    joints = list(base.rig.wheel_joints)
    states = [t for t in v.of(JOINT_STATE)
              if all(j in list(getattr(first_message(v.log, t), "name", None) or []) for j in joints)]
    candidates = {JOINT_STATE: states, ODOMETRY: v.of(ODOMETRY), TWIST_STAMPED: v.of(TWIST_STAMPED),
                  NAV_SAT_FIX: v.of(NAV_SAT_FIX)}
    listing = [(t, f"{t} ({_short(ty)})") for ty, ts in candidates.items() for t in ts]
    for msgtype, topics in candidates.items():
        if not topics:
            continue
        keys, measures = TRAVEL[msgtype]
        if len(topics) > 1:
            return RoleDraft("wheels", None, f"{len(topics)} {msgtype} topics: {', '.join(topics)}; choose one",
                             tuple(f"wheels = {toml_value(_bind(t, msgtype, **keys))}" for t in topics))
        also = [text for t, text in listing if t != topics[0]]
        what = (f"the only {msgtype} topic with BASE's wheel joints {', '.join(joints)}" if msgtype == JOINT_STATE
                else f"the only {msgtype} topic")
        return RoleDraft("wheels", _bind(topics[0], msgtype, **keys),
                         f"{what}: {measures}" + (f" (also in the log: {', '.join(also)})" if also else ""))
    other = v.of(JOINT_STATE)
    hint = (f" (JointState topics without BASE's wheel joints {', '.join(joints)}: {', '.join(other)}; "
            "set [rig].wheel_joints)" if other else "")
    return RoleDraft("wheels", None, "no travel topic (JointState with BASE's wheel joints, Odometry, TwistStamped, "
                     f"NavSatFix) in the log{hint}; a numeric speed or distance topic takes wheels = {{ topic = ..., "
                     'type = ..., field = "data", quantity = "speed", unit = "m/s" }')


def _pressure(v: _Log) -> RoleDraft:
    fluid = v.of(FLUID_PRESSURE)
    if len(fluid) == 1:
        return RoleDraft("pressure", _bind(fluid[0], FLUID_PRESSURE, field="fluid_pressure", unit="Pa"),
                         f"the only {FLUID_PRESSURE} topic (Pa by its type)")
    if fluid:
        return RoleDraft("pressure", None, f"{len(fluid)} FluidPressure topics: {', '.join(fluid)}; choose one",
                         tuple(f"pressure = {toml_value(_bind(t, FLUID_PRESSURE))}" for t in fluid))
    named = [t for t in v.of(*NUMERIC_STD) if "press" in t.lower()]
    if named:
        *others, last = PRESSURE_UNITS
        units = ", ".join(others) + " or " + last
        whats = "; ".join(f"{t} is a {v.types[t]}" for t in named)
        return RoleDraft("pressure", None, f"{whats}: its unit is not stated by the type, set unit (replace \"?\" "
                         f"with {units}) and uncomment",
                         tuple(f"pressure = {toml_value(_bind(t, v.types[t], field='data', unit='?'))}" for t in named))
    return RoleDraft("pressure", None, "no sensor_msgs/msg/FluidPressure topic (and no numeric topic named like a "
                     "pressure) in the log: the control indices are unavailable")


def _valves(v: _Log, base: Pipeline) -> RoleDraft:
    n = base.rig.n_nozzles
    commands = v.of(VALVE_COMMAND)
    if len(commands) == 1:
        return RoleDraft("valves", _bind(commands[0], VALVE_COMMAND, field="open", encoding="valve_command"),
                         f"the only {VALVE_COMMAND} topic")
    if commands:
        return RoleDraft("valves", None, f"{len(commands)} ValveCommand topics: {', '.join(commands)}; choose one",
                         tuple(f"valves = {toml_string(t)}" for t in commands))
    lengths = {t: len(getattr(first_message(v.log, t), "data", None) or ()) for t in v.of(*MULTIARRAY_TYPES)}
    arrays = [t for t, k in lengths.items() if k == n]
    if len(arrays) == 1:
        return RoleDraft("valves", _per_nozzle(arrays[0], v.types[arrays[0]]),
                         f"the only multi-array whose first message holds {n} entries, one per nozzle of BASE's "
                         "[rig].nozzle_x_m")
    if arrays:
        return RoleDraft("valves", None, f"{len(arrays)} multi-arrays of {n} entries: {', '.join(arrays)}; choose one",
                         tuple(f"valves = {toml_value(_per_nozzle(t, v.types[t]))}" for t in arrays))
    notes = [f"{t} holds {k} entries, BASE has {n} nozzles" for t, k in lengths.items()]
    ready = []
    bools = v.of(BOOL)
    if len(bools) == n:
        notes.append(f"{n} Bool topics: one per nozzle? put them in nozzle order")
        ready.append(f'valves = {{ topics = [{", ".join(toml_string(t) for t in bools)}], encoding = "per_topic" }}')
    for t in v.of(*BITMASK_TYPES):
        notes.append(f"{t} is a {v.types[t]}: a bitmask (bit i = nozzle i)?")
        ready.append(f"valves = {toml_value(_bind(t, v.types[t], field='data', encoding='bitmask'))}")
    return RoleDraft("valves", None, "no ValveCommand and no multi-array of one entry per nozzle in the log: "
                     + ("; ".join(notes) if notes else "command_agreement is unavailable"), tuple(ready))


def _ground_truth(v: _Log, base: Pipeline) -> list[RoleDraft]:
    out: dict[str, RoleDraft] = {}
    for t in v.of("std_msgs/msg/String"):
        try:
            ident = json.loads(getattr(first_message(v.log, t), "data", None) or "{}").get("schema")
        except (ValueError, AttributeError):
            ident = None
        role = GT_SCHEMA_IDS.get(ident) if isinstance(ident, str) else None
        if role and role not in out:
            out[role] = RoleDraft(role, t, f"its first message is {ident} JSON")
    pose = base.topics.gt_pose
    if v.types.get(pose) == POSE_STAMPED:
        out["gt_pose"] = RoleDraft("gt_pose", pose, "BASE's true boom pose topic, a PoseStamped")
    for role, what in (("gt_plants", "plants"), ("gt_stains", "stains")):
        out.setdefault(role, RoleDraft(role, None, f"no ground-truth {what} in the log: give the survey "
                                       f"(fieldeval run --truth FILE, or [survey].{what})"))
    return list(out.values())


def _detections(v: _Log) -> list[RoleDraft]:
    """The robot's own boxes (optional role): bound when one Detection2DArray topic holds them."""
    found = v.of(DETECTION_ARRAY)
    if len(found) == 1:
        return [RoleDraft("detections", found[0], f"the only {DETECTION_ARRAY} topic: the robot's own boxes; "
                          '[detect] detector = "recorded" replays them instead of re-running the detector')]
    if found:
        return [RoleDraft("detections", None, f"{len(found)} {DETECTION_ARRAY} topics: {', '.join(found)}; choose one",
                          tuple(f"detections = {toml_string(t)}" for t in found))]
    return []


def identify_roles(log: Log, base: Pipeline) -> list[RoleDraft]:
    """Every role of ``log`` that its types and shapes identify (module doc), in the order of
    a pipeline's ``[topics]``. Each binding is checked as a run will check it
    (:func:`fieldeval.logs.bindings.binding_problem`): one that does not fit stays unbound."""
    v = _Log(log, {t: i.msgtype for t, i in sorted(log.topics().items()) if i.message_count > 0})
    frames = _frames(v)
    drafts = [frames, _camera_info(v, base, frames.value if frames.bound else None), _wheels(v, base),
              _pressure(v), _valves(v, base), *_detections(v), *_ground_truth(v, base)]
    pump = base.topics.pump
    if v.types.get(pump) in ("std_msgs/msg/Float32", "std_msgs/msg/Float64"):   # by BASE's name: no type tells a duty
        drafts.append(RoleDraft("pump", pump, f"BASE's pump topic, a {v.types[pump]} (PWM duty 0..255)"))
    checked: list[RoleDraft] = []
    for d in drafts:
        problem = binding_problem(log, d.value, d.role, base.rig.n_nozzles) if d.bound and isinstance(d.value, dict) \
            else None
        checked.append(d if problem is None else
                       RoleDraft(d.role, None, f"{d.why}, but: {problem}", (f"{d.role} = {toml_value(d.value)}",)))
    order: Callable[[RoleDraft], int] = lambda d: ROLE_ORDER.index(d.role)   # noqa: E731
    return sorted(checked, key=order)
