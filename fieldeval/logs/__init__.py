"""Log readers (MCAP, ROS 2 bags, ROS 1 bags), topic roles, typed readers and the log writer.

    from fieldeval.logs import images, open_log, roles
    with open_log("run.mcap") as log:
        topic = roles.require(log, pipeline_topics, "frames")
        for frame in images.iter_frames(log, topic): ...
"""

import importlib

#: Public name -> the submodule that defines it; imported on first use (PEP 562), so that
#: ``import fieldeval.logs`` (every command's start-up) loads neither numpy nor pandas.
_HOME = {
    **dict.fromkeys(["read_gt_boxes", "read_gt_plants", "read_gt_sidecar", "read_gt_stains"], "ground_truth"),
    **dict.fromkeys(["Frame", "iter_frames"], "images"),
    **dict.fromkeys(["FORMATS", "Log", "LogDamageWarning", "TopicInfo", "detect_format", "iso_ns", "open_log"],
                    "reader"),
    **dict.fromkeys(["DEFAULT_TOPICS", "require", "resolve_roles", "topic_stats"], "roles"),
    **dict.fromkeys(["read_camera_info", "read_gt_pose", "read_pressure", "read_pump", "read_valves", "read_wheels"],
                    "signals"),
}
_SUBMODULES = ("adapters", "bindings", "ground_truth", "images", "roles", "signals")


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name in _HOME:
        return getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "DEFAULT_TOPICS", "FORMATS", "Frame", "Log", "LogDamageWarning", "TopicInfo", "adapters", "bindings", "detect_format",
    "ground_truth", "images", "iso_ns", "iter_frames", "open_log", "read_camera_info", "read_gt_boxes",
    "read_gt_plants", "read_gt_pose", "read_gt_sidecar", "read_gt_stains", "read_pressure", "read_pump",
    "read_valves", "read_wheels", "require", "resolve_roles", "roles", "signals", "topic_stats",
]
