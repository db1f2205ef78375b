"""camera: the camera model the log records (its first CameraInfo), apart from the other signals.

It is all that detect needs of the log besides the frames, so detect can start as soon as
this one message is read, and the read stage (every other signal, the ground truth, the
topic statistics) runs beside it with several jobs (fieldeval.pipeline.run_stages).
"""

from __future__ import annotations

from ..logs import signals
from ..sections import Pipeline
from .graph import Output, Record, stage

#: What the stage returns (checked by the runner: fieldeval.stages.graph.Table).
OUTPUTS: dict[str, Output] = {"camera_info": Record(optional=True)}


@stage(version=1, sections=("topics",), outputs=OUTPUTS)
def camera(log, cfg: Pipeline) -> dict:
    """``camera_info`` (fieldeval.logs.signals.read_camera_info: image size, intrinsics,
    distortion) from the first message of ``[topics].camera_info``; nothing when the log holds
    no such topic or no message on it (then ``[rig].camera_matrix`` must give the intrinsics)."""
    topic = cfg.topics.camera_info
    info = log.topics().get(topic)
    if info is None or info.message_count == 0:
        return {}
    return {"camera_info": signals.read_camera_info(log, topic)}
