"""The replay stages, one module each, in data-flow order (docs/conventions.md, docs/architecture.md).

``STAGES`` is the default graph used by ``fieldeval run``.
"""

from .actuate import actuate
from .camera import camera
from .control import control
from .deposition import deposition
from .detect import detect
from .evaluate import evaluate
from .footprint import footprint
from .localize import localize
from .read import read
from .register import register
from .schedule import schedule
from .summary import summary
from .volume import volume

STAGES = [camera, read, detect, localize, register, schedule, actuate, footprint, control, volume, deposition, evaluate, summary]
