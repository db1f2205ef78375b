"""The metrics document (``metrics.json``): its schema id and the check against
``schemas/metrics.schema.json`` that every write goes through (:func:`fieldeval.run.run_log`)
and every report reads through."""

from __future__ import annotations

import functools
import json
from typing import Any

import jsonschema

from .errors import FieldevalError
from .resources import schemas_dir

METRICS_SCHEMA_ID = "fieldeval/metrics/1"


@functools.cache
def _validator() -> jsonschema.Draft202012Validator:
    schema = json.loads((schemas_dir() / "metrics.schema.json").read_text(encoding="utf-8"))
    return jsonschema.Draft202012Validator(schema)


def _leaf(err: jsonschema.ValidationError) -> jsonschema.ValidationError:
    while err.context:
        err = jsonschema.exceptions.best_match(err.context)
    return err


def validate_metrics(obj: Any, source: str = "metrics.json") -> None:
    """Raise FieldevalError for the first violation of the metrics schema (errors ordered by
    JSON path, so the same document always names the same one): ``source: $.a.b: message``."""
    errors = [_leaf(e) for e in _validator().iter_errors(obj)]
    if not errors:
        return
    errors.sort(key=lambda e: (e.json_path, str(e.validator), e.message))
    err = errors[0]
    message = err.message if len(err.message) <= 200 else err.message[:197] + "..."
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    raise FieldevalError(f"{source}: {err.json_path}: {message}{more}")


def not_clean(metrics: dict) -> tuple[int, int, list[str]]:
    """What ``data_quality`` says was left out of a run: (samples dropped by the signal
    checks, frames skipped, one ``topic: n what (reason)`` entry per topic and reason).
    Frames whose stamp was unusable are counted once, as skipped frames."""
    dq = metrics.get("data_quality", {})
    frames_topic = next((t for t, s in dq.get("topics", {}).items() if s.get("msgtype", "").endswith("Image")), None)
    def entry(topic: str, reasons: dict, what: str, how: str) -> tuple[int, list[str]]:
        counts = {r: int(n) for r, n in sorted(reasons.items()) if n}
        total = sum(counts.values())
        why = ", ".join(f"{n} {r}" for r, n in counts.items())
        return total, [f"{topic}: {total} {what}{'s' * (total != 1)} {how} ({why})"] if total else []

    dropped, parts = 0, []
    for topic, reasons in sorted(dq.get("signal_checks", {}).items()):
        if topic != frames_topic:
            n, line = entry(topic, reasons, "sample", "dropped")
            dropped, parts = dropped + n, parts + line
    skipped, line = entry(frames_topic or "frames", dq.get("frames", {}).get("skipped", {}), "frame", "skipped")
    return dropped, skipped, parts + line
