"""Evaluation metrics: pure functions over numpy arrays and pandas DataFrames.

- :mod:`.deviation`: spray deviation d_u / d_l per plant, stray sprays (Zhou 2021 Fig 4)
- :mod:`.stats`: Table 1 statistics, correct-spray rate, chemical saving (Zhou 2021)
- :mod:`.detection`: precision / recall / F1 at an IoU threshold (Nasir 2023 Eq 12-14)
- :mod:`.agreement`: replayed versus recorded valve commands
- :mod:`.survey_offset`: the survey's along-track origin from the registered plants (issue 20)
"""

from .agreement import command_agreement, match_intervals
from .detection import box_iou, detection_prf, match_detections, prf
from .deviation import plant_deviations, stray_bands
from .stats import (
    bootstrap_mean_ci,
    chemical_saving,
    correct_spray,
    cumulative_volume_l,
    deviation_summary,
    spray_deviation_metrics,
    wilson_interval,
)
from .survey_offset import estimate_offset

__all__ = [
    "bootstrap_mean_ci",
    "box_iou",
    "chemical_saving",
    "command_agreement",
    "correct_spray",
    "cumulative_volume_l",
    "detection_prf",
    "estimate_offset",
    "deviation_summary",
    "match_detections",
    "match_intervals",
    "plant_deviations",
    "prf",
    "spray_deviation_metrics",
    "stray_bands",
    "wilson_interval",
]
