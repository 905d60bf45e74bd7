"""A figure that was not measured: None (JSON's null, what `strict_json` writes for NaN) or NaN
(ADR of a set without brake frames, `mmcd_data.report.metrics`). One test for it and one mark
for it in print, for every report: the dataset cards and their probe section, the model's
results, stress and drive tables, and the benches.
"""

from __future__ import annotations

import math
from numbers import Real

MISSING = "–"  # an en dash, in every table the toolkit writes


def is_missing(value: object) -> bool:
    """None, or a NaN of any real type (float, numpy float32 / float64)."""
    return value is None or (isinstance(value, Real) and math.isnan(value))


def format_figure(value: object, spec: str = ".3f", missing: str = MISSING) -> str:
    """`format(value, spec)`, or `missing` for a figure that was not measured."""
    return missing if is_missing(value) else format(value, spec)
