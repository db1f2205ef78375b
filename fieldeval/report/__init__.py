"""Reports: paper-style tables (:mod:`.tables`), figures (:mod:`.figures`); the check of a
run's ``metrics.json`` against ``schemas/metrics.schema.json`` is :mod:`fieldeval.metrics`."""

from ..metrics import METRICS_SCHEMA_ID, validate_metrics

__all__ = ["METRICS_SCHEMA_ID", "validate_metrics"]
