"""summary: the deterministic part of metrics.json, evaluate's figures with the hydraulics'.

evaluate judges the replay against the ground truth and does not wait for the hydraulics;
this stage adds the control section (:mod:`.control`) and, with
``[actuate].volume_model = "hydraulics"``, puts the volume of the replayed valve sequence
through the boom model (:mod:`.volume`) in place of the orifice model's chemical saving
(Zhou et al. 2021 Fig 16), which it keeps under ``chemical.orifice``. Split from evaluate
(issue 22) so that evaluate runs beside the volume's re-simulation.
"""

from __future__ import annotations

from ..evaluation import stats
from ..sections import Pipeline
from .graph import Output, Record, stage

#: What the stage returns (checked by the runner: fieldeval.stages.graph.Record).
OUTPUTS: dict[str, Output] = {"metrics": Record()}


@stage(version=1, sections=("actuate",), outputs=OUTPUTS)
def summary(evaluate: dict, control: dict, volume: dict, cfg: Pipeline) -> dict:
    """``metrics``: evaluate's, with ``control`` (+ ``control.replayed_volume``) and the
    chemical saving of the volume model that ``[actuate].volume_model`` names."""
    metrics = dict(evaluate["metrics"])
    orifice = metrics["chemical"]
    hydraulic = volume.get("replayed_volume")
    if cfg.actuate.volume_model == "hydraulics" and hydraulic and orifice.get("available", True):
        metrics["chemical"] = {**stats.chemical_saving(hydraulic["target_l"], hydraulic["broadcast_l"]),
                               "model": f"hydraulics ({hydraulic['controller']})", "orifice": orifice}
    else:
        metrics["chemical"] = {**orifice, "model": "orifice at the recorded pressure"}
    metrics["control"] = {**control["metrics"], **({"replayed_volume": hydraulic} if hydraulic else {})}
    return {"metrics": metrics}
