"""A sample's `meta.json` decoded, once, for every reader: the model's loader, the probe, the case
masks, the manifest and verify (docs/data-contract.md §3.2; its keys are `schema.META_*`).

Bad metadata is a `DataError` naming the sample (`where`) and the key at fault.
"""

from __future__ import annotations

import json
from collections.abc import Mapping

import numpy as np

from mmcd_data import schema
from mmcd_data.errors import DataError


def decode(data: bytes | str | None, where: str) -> dict:
    """The meta.json member's bytes → its dict; None (the sample lacks the member) is an error."""
    if data is None:
        raise DataError(where, f"sample lacks {schema.MEMBER_META}")
    try:
        meta = json.loads(data)
    except (UnicodeDecodeError, ValueError) as e:
        raise DataError(where, f"{schema.MEMBER_META} is not JSON ({e})") from None
    if not isinstance(meta, dict):
        raise DataError(where, f"{schema.MEMBER_META} is not a JSON object")
    return meta


def agents(meta: Mapping) -> dict:
    """agent → its entry ({} when the metadata lists none)."""
    entries = meta.get(schema.META_AGENTS)
    return entries if isinstance(entries, dict) else {}


def agent_matrix(
    meta: Mapping, agent: str, key: str, where: str, required: bool = True
) -> np.ndarray | None:
    """A 4×4 of one agent's entry (`schema.META_POSE`, `META_LIDAR_MOUNT`, `META_CAMERA_MOUNT`)
    as float64; an absent one is an error, or None when not `required`; a malformed one is always
    an error."""
    entry = agents(meta).get(agent)
    value = entry.get(key) if isinstance(entry, Mapping) else None
    if value is None:
        if required:
            raise DataError(where, f"{schema.MEMBER_META} has no {key!r} for agent {agent!r}")
        return None
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        m = None
    if m is None or m.shape != (4, 4) or not np.isfinite(m).all():
        raise DataError(
            where, f"{schema.MEMBER_META}: {key!r} of agent {agent!r} is not a finite 4×4 matrix"
        )
    return m
