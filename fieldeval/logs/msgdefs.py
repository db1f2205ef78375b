"""ROS message definitions: the standard ROS 2 types from rosbags' typestore plus the
custom ones whose .msg text lives in schemas/ (docs/conventions.md)."""

from __future__ import annotations

from collections import ChainMap
from collections.abc import Iterator, Mapping
from functools import cache

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from ..errors import FieldevalError
from ..resources import schemas_dir

#: Custom message types: ROS type name -> .msg file, relative to the schemas/ folder.
CUSTOM_MSGS = {"fieldeval_msgs/msg/ValveCommand": "fieldeval_msgs/msg/ValveCommand.msg"}


def custom_msg_text(msgtype: str) -> str:
    return (schemas_dir() / CUSTOM_MSGS[msgtype]).read_text()


@cache
def typestore(ros_version: int = 2):
    """A rosbags typestore (ROS 2 Humble or ROS 1 Noetic) with fieldeval's custom types."""
    store = get_typestore(Stores.ROS2_HUMBLE if ros_version == 2 else Stores.ROS1_NOETIC)
    types = {}
    for name in CUSTOM_MSGS:
        types.update(get_types_from_msg(custom_msg_text(name), name))
    store.register(types)
    return store


class _StandardTypes(Mapping):
    """The standard ROS 2 field definitions of :func:`typestore`, built on the first lookup:
    a schema that carries every type it uses (as MCAP's ros2msg schemas do) never pays the
    0.1 s of building the store."""

    def __getitem__(self, msgtype: str):
        return typestore(2).fielddefs[msgtype]

    def __iter__(self) -> Iterator[str]:
        return iter(typestore(2).fielddefs)

    def __len__(self) -> int:
        return len(typestore(2).fielddefs)


def schema_field_definitions(schema, where: str) -> Mapping[str, tuple]:
    """rosbags' field definitions of an MCAP schema (ros2msg or ros2idl text) and every type it
    uses, over the standard ROS 2 ones (looked up only for a type the schema does not define);
    FieldevalError naming ``where`` when it does not parse."""
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    from .reader import normalize_msgtype

    own: dict = {}
    if schema is not None and schema.data:
        try:
            text = bytes(schema.data).decode("utf-8")
            if schema.encoding == "ros2msg":
                own = dict(get_types_from_msg(text, normalize_msgtype(schema.name)))
            elif schema.encoding == "ros2idl":
                own = dict(get_types_from_idl(text))
        except Exception as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise FieldevalError(f"{where}: schema {schema.name} does not parse: {first}") from None
    return ChainMap(own, _StandardTypes())


@cache
def msgdef_text(msgtype: str) -> str:
    """Full ROS 2 .msg text of a type including all dependencies (as MCAP's ros2msg schema
    encoding wants it)."""
    return typestore(2).generate_msgdef(msgtype, ros_version=2)[0]
