"""Roles bound to any topic, message type and field (pipeline ``[topics]``, docs/conventions.md).

A role's ``[topics]`` value is a topic (its adapter then follows from the log's message type,
:data:`DEFAULT_ADAPTERS`) or a binding table (:class:`fieldeval.sections.Binding`: topic,
type, field, quantity, unit, encoding). :func:`resolve` checks it against the log before
anything is read: the topic exists, carries the type asked for, the field path exists in the
log's own message definition of that type (MCAP schemas, bag connection records: custom types
need no install, :func:`topic_msgdefs`), its kind fits the adapter, a numeric value has a
declared unit that its quantity takes, a valve array is as long as the nozzle list; what does
not fit is one FieldevalError line naming the log, role, topic, field and what was expected.
It returns a :class:`Bound`, which :mod:`.adapters` reads into the read stage's tables.

Field paths: ``"pose.pose.position"``, ``"data[2]"``, ``"a.b[2].c"`` (:func:`parse_field_path`);
a name matches the definition's exactly, else case-insensitively (ROS 1 ``K`` for ``k``),
and :func:`get_field` follows the resolved names into a decoded message (mcap_ros2 objects
with bytes and lists, rosbags dataclasses with numpy arrays alike).
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from rosbags.typesys.base import Nodetype

from ..errors import FieldevalError
from ..sections import BINDABLE_ROLES, Binding
from .reader import Log, iso_ns, normalize_msgtype
from .roles import role_problem

JOINT_STATE = "sensor_msgs/msg/JointState"
ODOMETRY = "nav_msgs/msg/Odometry"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
NAV_SAT_FIX = "sensor_msgs/msg/NavSatFix"
FLUID_PRESSURE = "sensor_msgs/msg/FluidPressure"
VALVE_COMMAND = "fieldeval_msgs/msg/ValveCommand"
BOOL = "std_msgs/msg/Bool"

_INTS = ("Int8", "UInt8", "Int16", "UInt16", "Int32", "UInt32", "Int64", "UInt64")
#: Plain numeric std_msgs types: their ``data`` has no unit, so a binding must declare one.
NUMERIC_STD = tuple(f"std_msgs/msg/{n}" for n in ("Float32", "Float64", *_INTS))
#: Integer std_msgs types read as a valve bitmask (bit i = nozzle i open).
BITMASK_TYPES = tuple(f"std_msgs/msg/{n}" for n in ("UInt8", "UInt16", "UInt32", "UInt64", "Int32", "Int64"))
#: Multi-array types read one 0/1 entry per nozzle.
MULTIARRAY_TYPES = tuple(f"std_msgs/msg/{n}MultiArray" for n in ("UInt8", "Int8", "Byte", "Int16", "UInt16",
                                                                 "Int32", "UInt32", "Int64", "UInt64"))

#: What a plain topic binding means: role -> type -> (quantity or encoding, field, unit).
DEFAULT_ADAPTERS: dict[str, dict[str, tuple[str, str, str | None]]] = {
    "wheels": {JOINT_STATE: ("wheel_angle", "position", "rad"), ODOMETRY: ("position", "pose.pose.position", "m"),
               TWIST_STAMPED: ("speed", "twist.linear.x", "m/s"), NAV_SAT_FIX: ("fix", "latitude", "deg"),
               POSE_STAMPED: ("position", "pose.position", "m")},
    "pressure": {FLUID_PRESSURE: ("pressure", "fluid_pressure", "Pa")},
    "valves": {VALVE_COMMAND: ("valve_command", "open", None),
               **{t: ("per_nozzle", "data", None) for t in MULTIARRAY_TYPES},
               **{t: ("bitmask", "data", None) for t in BITMASK_TYPES}},
}

#: Default fields of the standard types for a quantity other than their default one.
_OTHER_FIELDS = {(JOINT_STATE, "wheel_speed"): "velocity", (ODOMETRY, "speed"): "twist.twist.linear.x",
                 (BOOL, "per_topic"): "data"}

#: Wheels quantities and the units each takes (factor to metres, metres per second, or 1).
QUANTITY_UNITS: dict[str, dict[str, float]] = {
    "wheel_angle": {"rad": 1.0}, "wheel_speed": {"rad/s": 1.0}, "distance": {"m": 1.0},
    "speed": {"m/s": 1.0, "km/h": 1.0 / 3.6}, "position": {"m": 1.0}, "fix": {"deg": 1.0},
}
#: Pressure units -> Pa (psi: 0.45359237 kg x 9.80665 m/s^2 / (0.0254 m)^2).
PRESSURE_UNITS: dict[str, float] = {"Pa": 1.0, "kPa": 1e3, "bar": 1e5, "psi": 6894.757293168361}
VALVE_ENCODINGS = ("valve_command", "per_nozzle", "bitmask", "per_topic")
#: Types whose unit the type itself states (a binding may omit it).
_UNIT_BY_TYPE = {JOINT_STATE, ODOMETRY, TWIST_STAMPED, POSE_STAMPED, NAV_SAT_FIX, FLUID_PRESSURE}

_NUMBERS = {"bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64",
            "float32", "float64"}
_INTEGERS = _NUMBERS - {"float32", "float64"}
_BITS = {"bool": 1, "byte": 8, "char": 8, "int8": 8, "uint8": 8, "int16": 16, "uint16": 16, "int32": 32,
         "uint32": 32, "int64": 64, "uint64": 64}

FieldPath = tuple[str | int, ...]
_PIECE = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[[0-9]+\])*)")


# --------------------------------------------------------------------------------------
# field paths


def parse_field_path(text: str) -> FieldPath:
    """``"a.b[2].c"`` -> ``("a", "b", 2, "c")``; FieldevalError for anything else."""
    out: list[str | int] = []
    for piece in text.split("."):
        m = _PIECE.fullmatch(piece)
        if not m:
            raise FieldevalError(f"field path {text!r}: {piece!r} is not a field name with optional [index] "
                                 "(expected e.g. 'twist.twist.linear.x', 'position[0]')")
        out.append(m.group(1))
        out += [int(i) for i in re.findall(r"\[([0-9]+)\]", m.group(2))]
    return tuple(out)


def format_field_path(path: FieldPath) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else (f".{p}" if i else p) for i, p in enumerate(path))


def get_field(msg: Any, path: FieldPath) -> Any:
    """The value at ``path`` (names as resolved by :func:`check_field_path`) in a decoded message."""
    v = msg
    for p in path:
        v = v[p] if isinstance(p, int) else getattr(v, p)
    return v


@dataclass(frozen=True)
class MsgDefs:
    """A topic's message definition: its root type and ``{type: [(field, (Nodetype, desc))]}``
    (rosbags' field definitions) for it and every type it uses."""

    root: str
    fields: Mapping[str, list]

    def field_names(self, msgtype: str) -> list[str]:
        return [name for name, _ in self.fields[msgtype][1]]


def topic_msgdefs(log: Log, topic: str) -> MsgDefs:
    """The definition of ``topic``'s type as the log carries it (:meth:`Log.field_definitions`:
    the MCAP channel's schema or the bag's connection record, over rosbags' standard types)."""
    return MsgDefs(log.topics()[topic].msgtype.split(" | ")[0], log.field_definitions(topic))


def _describe(node: tuple) -> str:
    kind, desc = node
    if kind == Nodetype.BASE:
        return desc[0]
    if kind == Nodetype.NAME:
        return desc
    (sub, n) = desc
    return f"{_describe(sub)}[{n if kind == Nodetype.ARRAY else ''}]"


def check_field_path(defs: MsgDefs, path: FieldPath) -> tuple[FieldPath, tuple]:
    """(the path with the definition's own field names, the leaf's (Nodetype, desc)), or
    FieldevalError(reason) when a name or index does not exist in the definition."""
    node: tuple = (Nodetype.NAME, defs.root)
    out: list[str | int] = []
    for part in path:
        kind, desc = node
        where = format_field_path(tuple(out)) or defs.root
        if isinstance(part, int):
            if kind not in (Nodetype.ARRAY, Nodetype.SEQUENCE):
                raise FieldevalError(f"{where} is {_describe(node)}, not a sequence: no [{part}]")
            sub, n = desc
            if kind == Nodetype.ARRAY and part >= n:
                raise FieldevalError(f"{where} is {_describe(node)}: no [{part}]")
            out.append(part)
            node = sub
            continue
        if kind != Nodetype.NAME:
            raise FieldevalError(f"{where} is {_describe(node)}: it has no field {part!r}")
        if desc not in defs.fields:
            raise FieldevalError(f"the log carries no definition of {desc}")
        fields = dict(defs.fields[desc][1])
        name = part if part in fields else next((f for f in fields if f.lower() == part.lower()), None)
        if name is None:
            raise FieldevalError(f"{desc} has no field {part!r} (its fields: {', '.join(fields) or 'none'})")
        out.append(name)
        node = fields[name]
    return tuple(out), node


def _is_number(node: tuple, kinds=frozenset(_NUMBERS)) -> bool:
    return node[0] == Nodetype.BASE and node[1][0] in kinds


def _is_number_sequence(node: tuple, kinds=frozenset(_NUMBERS)) -> bool:
    return node[0] in (Nodetype.ARRAY, Nodetype.SEQUENCE) and _is_number(node[1][0], kinds)


def has_header(defs: MsgDefs) -> bool:
    """Whether the type has ``header`` (std_msgs/Header): its sample time is ``header.stamp``."""
    return dict(defs.fields[defs.root][1]).get("header") == (Nodetype.NAME, "std_msgs/msg/Header")


# --------------------------------------------------------------------------------------
# bindings


@dataclass(frozen=True)
class Bound:
    """A role's binding checked against one log: what :mod:`.adapters` reads.

    ``adapter``: wheels ``wheel_angle | wheel_speed | distance | speed | position | fix``;
    pressure ``pressure``; valves ``valve_command | per_nozzle | bitmask | per_topic``.
    ``fields``: resolved paths (``position``: the point; ``fix``: latitude, longitude and,
    when the type has one, ``status.status``). ``factor``: value x factor = SI (m, m/s, Pa).
    ``stamped``: the type has a header (sample time = ``header.stamp``, else the log time)."""

    role: str
    topics: tuple[str, ...]
    msgtype: str
    adapter: str
    fields: tuple[FieldPath, ...]
    unit: str | None
    factor: float
    stamped: bool
    bits: int = 0          # bitmask: the integer's width

    @property
    def topic(self) -> str:
        return self.topics[0]

    def describe(self) -> str:
        """One line for ``fieldeval inspect``: type, field(s), adapter, unit."""
        fields = ", ".join(format_field_path(f) for f in self.fields)
        topics = "" if len(self.topics) == 1 else f"{len(self.topics)} topics, "
        return f"{topics}{self.msgtype} {fields} -> {self.adapter}" + (f" ({self.unit})" if self.unit else "")


def binding_of(value: str | Binding | Mapping[str, Any], role: str) -> Binding:
    """A ``[topics]`` value (a topic, a table as the file spells it, or a Binding) as a Binding."""
    if isinstance(value, Binding):
        return value
    if isinstance(value, str):
        return Binding(role=role, topic=value)
    return Binding(role=role, **{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})


def _listing(log: Log) -> str:
    return ", ".join(f"{t} ({i.msgtype})" for t, i in log.topics().items()) or "(none)"


def resolve(log: Log, value: str | Binding | Mapping[str, Any], role: str, n_nozzles: int | None = None) -> Bound:
    """``role``'s ``[topics]`` value checked against ``log`` (module doc); FieldevalError,
    one line naming log, role, topic, field and what was expected, where it does not fit.
    ``n_nozzles``: the pipeline's nozzle count (valves: arrays, bitmask width, topic count);
    multi-array lengths are checked on the first message."""
    if role not in BINDABLE_ROLES:
        raise FieldevalError(f"role {role!r} takes a topic only; bindings are for {', '.join(BINDABLE_ROLES)}")
    if isinstance(value, str):            # a plain topic: the role's own types (roles.ROLE_TYPES)
        problem = role_problem(log, {role: value}, role)
        if problem:
            raise FieldevalError(problem)
    b = binding_of(value, role)
    where = f"log {log.path}: [topics].{role}"
    known = log.topics()
    topics = b.all_topics
    if not topics:
        raise FieldevalError(f"{where}: the binding names no topic (expected topic = \"/...\")")
    for t in topics:
        if t not in known:
            raise FieldevalError(f"{where}: no topic {t!r} in the log; topics in the log: {_listing(log)}")
    msgtype = known[topics[0]].msgtype
    for t in topics[1:]:
        if known[t].msgtype != msgtype:
            raise FieldevalError(f"{where}: topic {t} carries {known[t].msgtype}, topic {topics[0]} {msgtype}; "
                                 "expected one type on every topic of the binding")
    at = f"{where}: topic {topics[0]} ({msgtype})"
    given = at + (f", field {b.field!r}" if b.field else "")
    if b.type is not None and normalize_msgtype(b.type) != msgtype:
        raise FieldevalError(f"{given}: the binding expects type {normalize_msgtype(b.type)}, the log carries {msgtype}")
    defs = topic_msgdefs(log, topics[0])
    adapter, field, unit = _adapter(b, msgtype, role, given)
    paths, leaves = [], []
    names = [field] if adapter != "fix" else ["latitude", "longitude"]
    for name in names:
        try:
            path, leaf = check_field_path(defs, parse_field_path(name))
        except FieldevalError as exc:
            raise FieldevalError(f"{at}, field {name!r}: {exc}; expected a field of {msgtype}") from None
        paths.append(path)
        leaves.append(leaf)
    at = f"{at}, field {format_field_path(paths[0])!r}"
    bits = 0
    if role == "wheels":
        _check_wheels_leaf(defs, adapter, paths, leaves, at)
        if adapter == "fix" and "status" in defs.field_names(defs.root):
            with contextlib.suppress(FieldevalError):      # NavSatStatus.status: < 0 = no fix
                paths.append(check_field_path(defs, ("status", "status"))[0])
        factor = _unit_factor(QUANTITY_UNITS[adapter], unit, msgtype, f"{at} ({adapter})")
    elif role == "pressure":
        if not _is_number(leaves[0]):
            raise FieldevalError(f"{at}: is {_describe(leaves[0])}; expected a number (the pressure)")
        if msgtype == FLUID_PRESSURE and unit not in (None, "Pa"):
            raise FieldevalError(f"{at}: unit {unit!r}, but FluidPressure is in Pa by its type; expected unit 'Pa' or none")
        factor = _unit_factor(PRESSURE_UNITS, unit, msgtype, at)
    else:
        factor, unit = 1.0, None
        bits = _check_valves(log, b, defs, adapter, paths[0], leaves[0], topics, n_nozzles, at)
    return Bound(role, topics, msgtype, adapter, tuple(paths), unit, factor, has_header(defs), bits)


def _adapter(b: Binding, msgtype: str, role: str, at: str) -> tuple[str, str, str | None]:
    """(quantity or encoding, field, unit) of a binding: what it says, else the type's default."""
    defaults = DEFAULT_ADAPTERS[role].get(msgtype)
    if role == "valves":
        if b.quantity is not None:
            raise FieldevalError(f"{at}: valves take no quantity; expected encoding = one of {', '.join(VALVE_ENCODINGS)}")
        chosen = b.encoding or ("per_topic" if b.topics else defaults[0] if defaults else None)
        if chosen is None:
            hint = (" (one Bool topic per nozzle: valves = { topics = [...], encoding = \"per_topic\" })"
                    if msgtype == BOOL else "")
            raise FieldevalError(f"{at}: no valve adapter for {msgtype}{hint}; expected an encoding (one of "
                                 f"{', '.join(VALVE_ENCODINGS)}) and a field")
        if (chosen == "per_topic") != bool(b.topics):
            raise FieldevalError(f"{at}: encoding {chosen!r} " + ("needs topics = [one per nozzle]" if chosen == "per_topic"
                                                                 else "takes one topic, not topics = [...]"))
        if b.unit is not None:
            raise FieldevalError(f"{at}: valves take no unit (got {b.unit!r})")
    else:
        if b.encoding is not None:
            raise FieldevalError(f"{at}: encoding is for valves; {role} takes " +
                                 ("quantity and unit" if role == "wheels" else "a unit"))
        if role == "pressure":
            if b.quantity is not None:
                raise FieldevalError(f"{at}: pressure takes no quantity; expected a unit ({', '.join(PRESSURE_UNITS)})")
            chosen = "pressure"
        else:
            chosen = b.quantity or (defaults[0] if defaults else _quantity_of_unit(b.unit))
            if chosen is None:
                raise FieldevalError(f"{at}: no default travel adapter for {msgtype}" +
                                     (" and no unit" if msgtype in NUMERIC_STD else "") +
                                     "; expected quantity (speed, distance, position) and unit, e.g. "
                                     "wheels = { topic = ..., field = \"data\", quantity = \"speed\", unit = \"m/s\" }")
            if chosen in ("wheel_angle", "wheel_speed") and msgtype != JOINT_STATE:
                raise FieldevalError(f"{at}: quantity {chosen!r} reads sensor_msgs/msg/JointState wheel joints, "
                                     f"the topic carries {msgtype}")
            if chosen == "fix" and b.field is not None:
                raise FieldevalError(f"{at}: quantity 'fix' reads latitude/longitude; it takes no field")
    field = b.field
    if field is None:
        if defaults and defaults[0] == chosen:
            field = defaults[1]
        elif (msgtype, chosen) in _OTHER_FIELDS:
            field = _OTHER_FIELDS[(msgtype, chosen)]
        elif msgtype in NUMERIC_STD or msgtype in MULTIARRAY_TYPES or chosen == "fix":
            field = "data" if chosen != "fix" else "latitude"
        else:
            raise FieldevalError(f"{at}: {role} as {chosen!r} has no default field in {msgtype}; expected field = "
                                 "\"path.to.value\"")
    unit = b.unit
    if unit is None and msgtype in _UNIT_BY_TYPE:
        unit = defaults[2] if defaults and defaults[0] == chosen else {"speed": "m/s", "wheel_speed": "rad/s",
                                                                      "position": "m"}.get(chosen)
    return chosen, field, unit


def _quantity_of_unit(unit: str | None) -> str | None:
    return {"m/s": "speed", "km/h": "speed", "m": "distance"}.get(unit or "")


def _unit_factor(units: Mapping[str, float], unit: str | None, msgtype: str, at: str) -> float:
    if unit is None:
        raise FieldevalError(f"{at}: a {msgtype} value has no unit of its own and none is declared; expected "
                             f"unit = one of {', '.join(units)} (fieldeval never guesses one)")
    if unit not in units:
        raise FieldevalError(f"{at}: unit {unit!r} does not fit; expected one of {', '.join(units)}")
    return units[unit]


def _check_wheels_leaf(defs: MsgDefs, adapter: str, paths: list, leaves: list, at: str) -> None:
    leaf = leaves[0]
    if adapter in ("wheel_angle", "wheel_speed"):
        if tuple(paths[0]) not in (("position",), ("velocity",)) or not _is_number_sequence(leaf):
            raise FieldevalError(f"{at}: expected JointState 'position' (wheel_angle) or 'velocity' (wheel_speed)")
    elif adapter in ("speed", "distance"):
        if not _is_number(leaf):
            raise FieldevalError(f"{at}: is {_describe(leaf)}; expected a number (the {adapter})")
    elif adapter == "position":
        ok = leaf[0] == Nodetype.NAME and leaf[1] in defs.fields and \
            all(_is_number(dict(defs.fields[leaf[1]][1]).get(c, (None, None))) for c in ("x", "y"))
        ok = ok or (_is_number_sequence(leaf) and (leaf[0] == Nodetype.SEQUENCE or leaf[1][1] >= 2))
        if not ok:
            raise FieldevalError(f"{at}: is {_describe(leaf)}; expected a point (a message with numbers x and y, "
                                 "e.g. geometry_msgs/msg/Point, or a number array [x, y, ...])")
    elif adapter == "fix" and not all(_is_number(x) for x in leaves):
        raise FieldevalError(f"{at}: expected numbers latitude and longitude (deg)")


def _check_valves(log: Log, b: Binding, defs: MsgDefs, adapter: str, path: FieldPath, leaf: tuple,
                  topics: tuple[str, ...], n_nozzles: int | None, at: str) -> int:
    """Kind of the valve field per encoding; lengths against ``n_nozzles``; the bitmask's width."""
    if adapter in ("valve_command", "per_nozzle"):
        if not _is_number_sequence(leaf, frozenset(_INTEGERS)):
            raise FieldevalError(f"{at}: is {_describe(leaf)}; expected a bool/integer/byte array, one 0/1 entry "
                                 "per nozzle")
        first = first_message(log, topics[0]) if n_nozzles is not None else None
        if first is not None:
            t, msg = first
            try:
                n = len(get_field(msg, path))
            except (AttributeError, IndexError, TypeError) as exc:
                raise FieldevalError(f"{at}: unusable first message, at log time {t} ({iso_ns(t)}): {exc}") from None
            if n != n_nozzles:
                raise FieldevalError(f"{at}: the first message, at log time {t} ({iso_ns(t)}): expected {n_nozzles} "
                                     f"valve states (one per nozzle of the pipeline's [rig].nozzle_x_m), got {n}")
        return 0
    if not _is_number(leaf, frozenset(_INTEGERS)):
        raise FieldevalError(f"{at}: is {_describe(leaf)}; expected " +
                             ("an integer (bit i = nozzle i open)" if adapter == "bitmask" else "a bool (open)"))
    if adapter == "per_topic":
        if n_nozzles is not None and len(topics) != n_nozzles:
            raise FieldevalError(f"{at}: {len(topics)} topics; expected {n_nozzles}, one per nozzle of "
                                 "[rig].nozzle_x_m, in nozzle order")
        return 0
    bits = _BITS[leaf[1][0]]
    if n_nozzles is not None and bits < n_nozzles:
        raise FieldevalError(f"{at}: a {leaf[1][0]} holds {bits} bits; expected at least {n_nozzles}, one per nozzle")
    return bits


def first_message(log: Log, topic: str) -> tuple[int, Any] | None:
    """(log time, decoded message) of the first message of ``topic``, reading no further; None if empty."""
    it = log.raw_messages([topic])
    try:
        for _, t, payload in it:
            return t, log.decode(topic, payload, t)
    finally:
        close = getattr(it, "close", None)
        if close:
            close()
    return None


def binding_problem(log: Log, value: str | Binding | Mapping[str, Any], role: str,
                    n_nozzles: int | None = None) -> str | None:
    """Why ``role``'s binding does not fit ``log`` (:func:`resolve`'s line), or None."""
    try:
        resolve(log, value, role, n_nozzles)
    except FieldevalError as exc:
        return str(exc)
    return None


def check_bindings(log: Log, topics: Mapping[str, Any], n_nozzles: int | None) -> dict[str, Bound]:
    """Every bindable role of a pipeline's ``[topics]`` (``Topics.to_dict()``) checked against
    ``log`` before any stage runs (:func:`resolve`): wheels always; pressure and valves when
    bound by a table, or when their topic is in the log with messages (a role whose plain
    topic the log lacks is absent, as before). Returns role -> Bound of the roles read."""
    out = {}
    known = log.topics()
    for role in BINDABLE_ROLES:
        value = topics.get(role)
        if value is None:
            continue
        if role != "wheels" and isinstance(value, str) and not (value in known and known[value].message_count):
            continue
        out[role] = resolve(log, value, role, n_nozzles)
    return out
