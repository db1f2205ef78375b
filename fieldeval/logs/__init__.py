"""Log readers (MCAP, ROS 2 bags, ROS 1 bags), topic roles and the log writer.

    from fieldeval.logs import open_log, roles
    with open_log("run.mcap") as log:
        topic = roles.require(log, pipeline_topics, "frames")
        for frame in roles.iter_frames(log, topic): ...
"""

from . import roles
from .reader import FORMATS, Log, LogDamageWarning, TopicInfo, detect_format, iso_ns, open_log
from .roles import (
    DEFAULT_TOPICS,
    Frame,
    iter_frames,
    read_camera_info,
    read_gt_boxes,
    read_gt_plants,
    read_gt_pose,
    read_gt_sidecar,
    read_gt_stains,
    read_pressure,
    read_pump,
    read_valves,
    read_wheels,
    require,
    resolve_roles,
    topic_stats,
)

__all__ = [
    "DEFAULT_TOPICS", "FORMATS", "Frame", "Log", "LogDamageWarning", "TopicInfo", "detect_format",
    "iso_ns", "iter_frames", "open_log", "read_camera_info", "read_gt_boxes", "read_gt_plants",
    "read_gt_pose", "read_gt_sidecar", "read_gt_stains", "read_pressure", "read_pump",
    "read_valves", "read_wheels", "require", "resolve_roles", "roles", "topic_stats",
]
