"""Compare two runs and gate on their differences (``fieldeval compare``, docs/compare.md).

Every numeric metric of run A and run B (metrics.json flattened as in the registry,
:func:`~fieldeval.runs.registry.flatten_metrics`, less ``performance``) with the difference
B - A; for the spray deviation statistics (Zhou et al. 2021 Table 1: AE = mean |d|,
RMSE = sqrt(mean d^2), of ``d_u``, ``d_l`` and both pooled) a percentile bootstrap 95 %
interval of B - A over the evaluated own-band plants of ``tables/evaluate.plant_deviations.parquet``
(``evaluated & n_plants_in_group <= 1``, the population of metrics.json's ``spray_deviation``).

Resampling: plants are the unit (a pooled resample takes both deviations of each drawn
plant). When A and B replayed the same log (same sha256) and evaluated the same plants, the
plants are drawn *paired* (one index draw for both runs); otherwise each run's plants are
drawn independently (*unpaired*). numpy ``Generator`` (PCG64) seeded by ``seed``.
"""

from __future__ import annotations

import difflib
import json
import math
import operator
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FieldevalError
from . import BOOTSTRAP_SAMPLES
from .registry import find_run, flatten_metrics

CONFIDENCE = 0.95
DEVIATION_TABLE = "evaluate.plant_deviations"
#: statistic name -> function of a (resamples x values) array, row-wise (Zhou 2021 Table 1)
STATISTICS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "AE": lambda x: np.mean(np.abs(x), axis=-1),
    "RMSE": lambda x: np.sqrt(np.mean(x * x, axis=-1)),
}
#: metrics.json group -> the plant_deviations columns it pools
GROUPS = {"d_u_mm": ("d_u_mm",), "d_l_mm": ("d_l_mm",), "pooled_mm": ("d_u_mm", "d_l_mm")}
_OPS = {"<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge}
_GATE = re.compile(r"^\s*(B:)?\s*([^\s<>=]+?)\s*(<=|>=|<|>)\s*([+-]?)\s*"
                   r"(\d+(?:\.\d*)?(?:[eE][+-]?\d+)?|\.\d+(?:[eE][+-]?\d+)?)\s*$")


@dataclass(frozen=True)
class Run:
    """A run folder and its metrics.json."""

    label: str
    run_dir: Path
    metrics: dict[str, Any]


@dataclass(frozen=True)
class Gate:
    """``METRIC OP ±T`` (on B - A) or ``B:METRIC OP T`` (on B's value)."""

    text: str
    metric: str
    op: str
    threshold: float
    absolute: bool

    def check(self, a: float, b: float) -> tuple[bool, str]:
        """(tripped, the line that says so)."""
        value = b if self.absolute else b - a
        what = "B" if self.absolute else "B - A"
        thr = f"{self.threshold:g}" if self.absolute else f"{self.threshold:+g}"
        tripped = bool(_OPS[self.op](value, self.threshold))
        return tripped, (f"{'TRIPPED' if tripped else 'ok'}: {self.metric}: {what} = {value:.6g} "
                         f"{'' if tripped else 'not '}{self.op} {thr}")


def parse_gate(text: str) -> Gate:
    """A ``--fail-if`` expression (docs/compare.md); one FieldevalError line when malformed."""
    m = _GATE.match(text)
    if not m:
        raise FieldevalError(f"--fail-if {text!r}: expected METRIC OP SIGNED_NUMBER (B - A, e.g. "
                             "'spray_deviation.pooled_mm.RMSE>+1') or B:METRIC OP NUMBER (B's own value, e.g. "
                             "'B:correct_spray.rate<0.95'); OP is <, <=, > or >=")
    absolute, metric, op, sign, number = m.groups()
    if not absolute and not sign:
        raise FieldevalError(f"--fail-if {text!r}: a threshold on the difference B - A needs its sign "
                             f"({metric}{op}+{number} or {metric}{op}-{number}); for B's own value write "
                             f"B:{metric}{op}{number}")
    value = float(number) * (-1.0 if sign == "-" else 1.0)
    return Gate(text, metric, op, value, bool(absolute))


def load_run(spec: str, registry: str | Path | None) -> Run:
    """RUN = a run folder (holding metrics.json) or a registry run id (or its prefix)."""
    path = Path(spec)
    if (path / "metrics.json").is_file():
        return Run(spec, path, _read_metrics(path / "metrics.json"))
    if path.exists():
        raise FieldevalError(f"{spec}: no metrics.json in it (expected a folder written by `fieldeval run`)")
    if registry is None or not Path(registry).is_file():
        raise FieldevalError(f"{spec}: neither a run folder nor a run id (no registry "
                             f"{registry or 'given'} to look ids up in; pass --registry FILE)")
    row = find_run(registry, spec)
    return Run(f"{spec} ({row['run_dir']})", Path(row["run_dir"]), _read_metrics(Path(row["run_dir"]) / "metrics.json"))


def _read_metrics(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FieldevalError(f"{path}: cannot read it as JSON ({exc})") from None


def numeric_metrics(metrics: Mapping[str, Any]) -> dict[str, float | None]:
    """Flattened metrics (no ``performance``) whose values are numbers (bools and strings
    left out; a null stays, as None)."""
    flat = flatten_metrics({k: v for k, v in metrics.items() if k != "performance"})
    return {k: (None if v is None else float(v)) for k, v in flat.items()
            if v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))}


def own_band_deviations(run_dir: Path):
    """The evaluated own-band plants of a run (plant_id, d_u_mm, d_l_mm, and row, y_start_m,
    y_end_m where the table has them), or None when the run has no per-plant table."""
    import pandas as pd

    path = run_dir / "tables" / f"{DEVIATION_TABLE}.parquet"
    if not path.is_file():
        return None
    df = pd.read_parquet(path)
    need = {"plant_id", "d_u_mm", "d_l_mm", "evaluated", "n_plants_in_group"}
    if not need <= set(df.columns):
        raise FieldevalError(f"{path}: expected columns {', '.join(sorted(need))}")
    keep = df["evaluated"].astype(bool) & (df["n_plants_in_group"] <= 1)
    cols = ["plant_id", "d_u_mm", "d_l_mm"] + [c for c in ("row", "y_start_m", "y_end_m") if c in df.columns]
    return df.loc[keep, cols].sort_values("plant_id").reset_index(drop=True)


def _values(plants, group: str) -> np.ndarray:
    """(plants x k) array of a group's deviations (k = 1, or 2 pooled)."""
    return plants.loc[:, list(GROUPS[group])].to_numpy(dtype=float)


def bootstrap_difference(a: np.ndarray, b: np.ndarray, statistic: Callable[[np.ndarray], np.ndarray], *,
                         paired: bool, samples: int = BOOTSTRAP_SAMPLES, seed: int = 0,
                         confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Percentile bootstrap interval of ``statistic(b) - statistic(a)``; ``a`` and ``b`` are
    (plants x k) arrays, plants (rows) are resampled, all k values of a drawn plant come
    along. Paired: one draw of row indices for both (same plants, same order)."""
    rng = np.random.default_rng(seed)
    ia = rng.integers(0, len(a), size=(samples, len(a)))
    ib = ia if paired else rng.integers(0, len(b), size=(samples, len(b)))
    diff = statistic(b[ib].reshape(samples, -1)) - statistic(a[ia].reshape(samples, -1))
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(diff, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def deviation_intervals(a: Run, b: Run, *, samples: int = BOOTSTRAP_SAMPLES,
                        seed: int = 0) -> tuple[dict[str, tuple[float, float]], str | None]:
    """Bootstrap 95 % intervals of B - A by metric name (``spray_deviation.d_u_mm.AE``...),
    and how the plants were drawn (``paired``/``unpaired``; None when a run lacks the table
    or has no evaluated own-band plants)."""
    pa, pb = own_band_deviations(a.run_dir), own_band_deviations(b.run_dir)
    if pa is None or pb is None or pa.empty or pb.empty:
        return {}, None
    same_log = a.metrics.get("log", {}).get("sha256") == b.metrics.get("log", {}).get("sha256")
    paired = bool(same_log and pa["plant_id"].tolist() == pb["plant_id"].tolist())
    out = {}
    for group in GROUPS:
        xa, xb = _values(pa, group), _values(pb, group)
        for name, fn in STATISTICS.items():
            out[f"spray_deviation.{group}.{name}"] = bootstrap_difference(xa, xb, fn, paired=paired,
                                                                          samples=samples, seed=seed)
    return out, ("paired" if paired else "unpaired")


def check_gates(gates: list[Gate], ma: Mapping[str, float | None],
                mb: Mapping[str, float | None]) -> list[tuple[bool, str]]:
    """Each gate's (tripped, line); an unknown metric or one that is null in a run is a
    FieldevalError line (bad input: exit 2)."""
    known = sorted(set(ma) | set(mb))
    out = []
    for g in gates:
        if g.metric not in ma or g.metric not in mb:
            close = difflib.get_close_matches(g.metric, known, n=3, cutoff=0.5)
            where = "either run" if g.metric not in ma and g.metric not in mb else ("A" if g.metric not in ma else "B")
            hint = f"; close: {', '.join(close)}" if close else ""
            raise FieldevalError(f"--fail-if {g.text!r}: no numeric metric {g.metric!r} in {where}{hint}")
        a, b = ma[g.metric], mb[g.metric]
        if (a is None and not g.absolute) or b is None:
            raise FieldevalError(f"--fail-if {g.text!r}: {g.metric} is null (n/a) in "
                                 f"{'B' if b is None else 'A'}, so the gate cannot be decided")
        out.append(g.check(math.nan if a is None else a, b))
    return out


def comparison_rows(ma: Mapping[str, float | None], mb: Mapping[str, float | None],
                    cis: Mapping[str, tuple[float, float]]) -> list[dict[str, Any]]:
    """One row per metric of A or B (sorted): a, b, b - a (None where either is null), and
    the bootstrap interval of b - a where there is one."""
    rows = []
    for name in sorted(set(ma) | set(mb)):
        a, b = ma.get(name), mb.get(name)
        ci = cis.get(name)
        rows.append({"metric": name, "a": a, "b": b, "diff": None if a is None or b is None else b - a,
                     "ci95_lo": ci[0] if ci else None, "ci95_hi": ci[1] if ci else None})
    return rows
