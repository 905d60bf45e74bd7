"""The Parquet manifest: one row per sample (docs/data-contract.md §3.4, columns in
`schema.MANIFEST_COLUMNS`).

`shard` is the shard's path relative to the folder holding the manifest (`shards/x.tar` at the
dataset root, `train/x.tar` in a case folder), `offset` the byte offset of the sample's first
tar header in it, `sizes` member suffix → bytes, `sha256` the shard's digest. Rows are written
in key order with fixed settings, so the same rows give the same file.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from mmcd_data import schema
from mmcd_data.dataset import sample_meta
from mmcd_data.dataset.samples import sample_agents, sample_modalities
from mmcd_data.io.atomic import atomic_path

MANIFEST_SCHEMA = pa.schema(
    [
        ("key", pa.string()),
        ("trial_id", pa.string()),
        ("scenario", pa.string()),
        ("frame", pa.int32()),
        ("t_ns", pa.int64()),
        ("brake", pa.int8()),
        ("agents", pa.list_(pa.string())),
        ("modalities", pa.list_(pa.string())),
        ("shard", pa.string()),
        ("offset", pa.int64()),
        ("sizes", pa.map_(pa.string(), pa.int64())),
        ("sha256", pa.string()),
    ]
)
assert tuple(MANIFEST_SCHEMA.names) == schema.MANIFEST_COLUMNS


def to_table(rows: Iterable[dict[str, Any]]) -> pa.Table:
    rows = sorted(rows, key=lambda r: r["key"])
    keys = [r["key"] for r in rows]
    if len(set(keys)) != len(keys):
        raise ValueError("manifest rows repeat a sample key")
    columns = {name: [r[name] for r in rows] for name in schema.MANIFEST_COLUMNS}
    columns["agents"] = [sorted(a, key=schema.agent_sort_key) for a in columns["agents"]]
    columns["modalities"] = [sorted(m) for m in columns["modalities"]]
    columns["sizes"] = [sorted(s.items()) for s in columns["sizes"]]
    return pa.table(columns, schema=MANIFEST_SCHEMA)


ABSENT_KEY = b"mmcd.absent_modalities"  # file metadata: "agent.modality" → trial_ids lacking it


def write_manifest(
    rows: Iterable[dict[str, Any]],
    path: str | os.PathLike,
    absent: Mapping[str, list[str]] | None = None,
) -> None:
    """`absent`: which trials lack a modality for an agent; stored as the file's key-value
    metadata (per sample, the `sizes` column already shows which members a sample has), and only
    when there is any, so a dataset without absences is the same file as before."""
    table = to_table(rows)
    if absent:
        doc = json.dumps({k: sorted(v) for k, v in sorted(absent.items())}, sort_keys=True)
        table = table.replace_schema_metadata(
            {**(table.schema.metadata or {}), ABSENT_KEY: doc.encode()}
        )
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", write_statistics=True, store_schema=True)


def read_absent(path: str | os.PathLike) -> dict[str, list[str]]:
    """The `absent` mapping `write_manifest` stored ({} when every trial had every modality)."""
    meta = pq.read_schema(path).metadata or {}
    return json.loads(meta[ABSENT_KEY]) if ABSENT_KEY in meta else {}


def read_manifest(path: str | os.PathLike) -> list[dict[str, Any]]:
    table = pq.read_table(path)
    missing = [c for c in schema.MANIFEST_COLUMNS if c not in table.column_names]
    if missing:
        raise ValueError(f"{path}: manifest lacks columns {', '.join(missing)}")
    rows = table.select(list(schema.MANIFEST_COLUMNS)).to_pylist()
    for r in rows:
        r["sizes"] = dict(r["sizes"])
    return rows


def sample_row(sample: Mapping[str, Any]) -> dict[str, Any]:
    """The manifest facts a sample carries itself; the writer adds shard, offset, sizes, sha256."""
    meta = sample_meta.decode(sample.get(schema.MEMBER_META), str(sample["__key__"]))
    return {
        "key": sample["__key__"],
        "trial_id": meta[schema.META_TRIAL_ID],
        "scenario": meta[schema.META_SCENARIO],
        "frame": int(meta[schema.META_FRAME]),
        "t_ns": int(meta[schema.META_T_NS]),
        "brake": int(sample[schema.MEMBER_BRAKE]),
        "agents": sample_agents(sample),
        "modalities": sample_modalities(sample),
    }
