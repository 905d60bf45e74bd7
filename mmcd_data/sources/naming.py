"""Trial ids and rates for sources that do not carry them."""

from __future__ import annotations

import re

import numpy as np

from mmcd_data import schema

UNKNOWN_SCENARIO = "unknown"


def safe_id(text: str) -> str:
    """Letters, digits, '-' and '_' only (schema.TRIAL_ID_RE): other runs become '_'."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_") or "trial"


def trial_id_for(scenario: str, *parts: str) -> str:
    return safe_id("-".join((scenario, *parts)))


def measured_rate_hz(times_ns: list[int], default: float = schema.DEFAULT_RATE_HZ) -> float:
    """1 / median period of a stream, or `default` for fewer than two messages."""
    t = np.unique(np.asarray(times_ns, dtype=np.int64))
    if len(t) < 2:
        return default
    return float(round(1e9 / float(np.median(np.diff(t))), 6))
