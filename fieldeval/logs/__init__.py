"""Log readers (MCAP, ROS 2 bags, ROS 1 bags), topic roles, typed readers and the log writer.

    from fieldeval.logs import images, open_log, roles
    with open_log("run.mcap") as log:
        topic = roles.require(log, pipeline_topics, "frames")
        for frame in images.iter_frames(log, topic): ...
"""

from . import ground_truth, images, roles, signals
from .ground_truth import read_gt_boxes, read_gt_plants, read_gt_sidecar, read_gt_stains
from .images import Frame, iter_frames
from .reader import FORMATS, Log, LogDamageWarning, TopicInfo, detect_format, iso_ns, open_log
from .roles import DEFAULT_TOPICS, require, resolve_roles, topic_stats
from .signals import read_camera_info, read_gt_pose, read_pressure, read_pump, read_valves, read_wheels

__all__ = [
    "DEFAULT_TOPICS", "FORMATS", "Frame", "Log", "LogDamageWarning", "TopicInfo", "detect_format",
    "ground_truth", "images", "iso_ns", "iter_frames", "open_log", "read_camera_info", "read_gt_boxes",
    "read_gt_plants", "read_gt_pose", "read_gt_sidecar", "read_gt_stains", "read_pressure", "read_pump",
    "read_valves", "read_wheels", "require", "resolve_roles", "roles", "signals", "topic_stats",
]
