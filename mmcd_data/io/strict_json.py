"""Strict JSON, one encoder for the whole project: numpy scalars and arrays become plain Python
values and non-finite floats (an infinite time-to-collision, a NaN metric of an empty class)
become null, because strict JSON has no NaN or Infinity and Foxglove's parser rejects them.
`encode_json` is the byte form every recorded or written JSON uses: sorted keys, no spaces."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

_LEAVES = frozenset((str, int, bool, type(None)))  # exact types returned as they are


def to_plain(obj: Any) -> Any:
    # exact-type fast paths first (the generator writes thousands of such values per frame);
    # subclasses and numpy values take the general checks below, with the same result
    kind = type(obj)
    if kind is float:
        return obj if math.isfinite(obj) else None
    if kind in _LEAVES:
        return obj
    if kind is list:
        return [to_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "iub" or (obj.dtype.kind == "f" and np.isfinite(obj).all()):
            return obj.tolist()  # nothing to replace: skip the per-element walk
        return to_plain(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def encode_json(obj: Any) -> bytes:
    return json.dumps(
        to_plain(obj), sort_keys=True, separators=(",", ":"), allow_nan=False
    ).encode()
