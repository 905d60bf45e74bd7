"""A figure that was not measured: None (JSON's null, what `strict_json` writes for NaN) or NaN
(ADR of a set without brake frames, `mmcd_data.report.metrics`). One test for it and one way to
print it, for the probe, the dataset card and the model's reports.
"""

from __future__ import annotations

import math
from numbers import Real

MISSING = "–"  # the model's reports; the dataset cards keep their own em dash (`card.table`)


def is_missing(value: object) -> bool:
    """None, or a NaN of any real type (float, numpy float32 / float64)."""
    return value is None or (isinstance(value, Real) and math.isnan(value))


def format_figure(value: object, spec: str = ".3f", missing: str = MISSING) -> str:
    """`format(value, spec)`, or `missing` for a figure that was not measured."""
    return missing if is_missing(value) else format(value, spec)
