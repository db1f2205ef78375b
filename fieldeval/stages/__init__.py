"""The replay stages, one module each, in data-flow order (docs/conventions.md, DESIGN.md).

``STAGES`` is the default graph used by ``fieldeval run``.
"""

from .read import read
from .detect import detect
from .localize import localize
from .register import register
from .schedule import schedule
from .actuate import actuate
from .footprint import footprint
from .control import control
from .deposition import deposition
from .evaluate import evaluate

STAGES = [read, detect, localize, register, schedule, actuate, footprint, control, deposition, evaluate]
