"""deposition (optional): how much of each spray event landed on its plant (Zhou Eq 20-22).

Each replayed band is paired with the surveyed plant of its nozzle's row that it overlaps
most; the Monte Carlo spray simulator (fieldeval.spray) then flies droplets from the nozzle
over a procedural cabbage scaled to that plant. Needs the ground-truth plant extents (the
bands are in the field frame). Off unless ``[deposition].enabled = true``.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..sections import Pipeline
from .graph import Output, Record, Table, stage


def pair_bands_with_plants(bands: pd.DataFrame, plants: pd.DataFrame) -> pd.DataFrame:
    """Bands with ``plant_id`` of the most-overlapped plant of the same row (-1 when none)."""
    ids = np.full(len(bands), -1, dtype=np.int64)
    for k, (nozzle, y0, y1) in enumerate(zip(bands["nozzle"], bands["y_start_m"], bands["y_end_m"])):
        row = plants[plants["row"] == nozzle]
        overlap = np.minimum(row["y_max_m"], y1) - np.maximum(row["y_min_m"], y0)
        if len(row) and overlap.max() > 0:
            ids[k] = int(row["plant_id"].iloc[int(np.argmax(overlap.to_numpy()))])
    return bands.assign(plant_id=ids)


#: What the stage returns (checked by the runner: fieldeval.stages.graph.Table).
OUTPUTS: dict[str, Output] = {
    # per spray event; plant_id and cv may be missing (no plant under the band): dtypes not fixed
    "per_event": Table(dict.fromkeys(["nozzle", "plant_id", "t_on_ns", "t_off_ns", "steps", "droplets",
                                      "deposition_rate", "cv"], ""), optional=True),
    "metrics": Record(),
}


@stage(version=1, sections=("pipeline", "rig", "deposition"), outputs=OUTPUTS)
def deposition(footprint: dict, read: dict, localize: dict, cfg: Pipeline) -> dict:
    p = cfg.deposition
    if not p.enabled:
        return {"metrics": {"available": False, "reason": "[deposition].enabled = false"}}
    if "gt_plants" not in read:
        return {"metrics": {"available": False, "reason": "needs ground-truth plant extents (role gt_plants)"}}
    from ..spray.event_deposition import deposition_for_events

    events = pair_bands_with_plants(footprint["bands"], read["gt_plants"])
    odo = localize["odometry"]
    speed = float((odo["s_m"].iloc[-1] - odo["s_m"].iloc[0]) / max((odo["t_ns"].iloc[-1] - odo["t_ns"].iloc[0]) / 1e9, 1e-9))
    out = deposition_for_events(events, read["gt_plants"], nozzle_height_m=cfg.rig.nozzle_height_m,
                                speed_m_s=speed, droplets_per_step=int(p.droplets_per_step),
                                seed=int(cfg.info.seed))
    per_event = pd.DataFrame(out.pop("per_event"))
    out["speed_m_s"] = speed
    return {"metrics": out, "per_event": per_event}
