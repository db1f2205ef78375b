"""ROS message definitions: the standard ROS 2 types from rosbags' typestore plus the
custom ones whose .msg text lives in schemas/ (docs/conventions.md)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from rosbags.typesys import Stores, get_typestore, get_types_from_msg

#: Custom message types: ROS type name -> .msg file, relative to the schemas/ folder.
CUSTOM_MSGS = {"fieldeval_msgs/msg/ValveCommand": "fieldeval_msgs/msg/ValveCommand.msg"}


def schemas_dir() -> Path:
    """The schemas/ folder (installed inside the package as fieldeval/_schemas in a wheel,
    next to the package in a source checkout)."""
    here = Path(__file__).resolve().parent.parent
    for cand in (here / "_schemas", here.parent / "schemas"):
        if cand.is_dir():
            return cand
    raise FileNotFoundError("fieldeval's schemas/ folder was not found next to the package")


def custom_msg_text(msgtype: str) -> str:
    return (schemas_dir() / CUSTOM_MSGS[msgtype]).read_text()


@lru_cache(maxsize=None)
def typestore(ros_version: int = 2):
    """A rosbags typestore (ROS 2 Humble or ROS 1 Noetic) with fieldeval's custom types."""
    store = get_typestore(Stores.ROS2_HUMBLE if ros_version == 2 else Stores.ROS1_NOETIC)
    types = {}
    for name in CUSTOM_MSGS:
        types.update(get_types_from_msg(custom_msg_text(name), name))
    store.register(types)
    return store


@lru_cache(maxsize=None)
def msgdef_text(msgtype: str) -> str:
    """Full ROS 2 .msg text of a type including all dependencies (as MCAP's ros2msg schema
    encoding wants it)."""
    return typestore(2).generate_msgdef(msgtype, ros_version=2)[0]
