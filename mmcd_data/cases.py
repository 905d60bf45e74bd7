"""The case masks of paper §IV-A, applied physically (DESIGN §4).

A case folder `cases/{A,B,C,D}[-solo]/{train,test}/*.tar` holds copies of the dataset's samples
with only the members its case allows: a Case D test shard has no `*.lidar.npy` member at all, so
a test can prove that no LiDAR byte reaches a Case D test run; a `-solo` case (the
non-collaborative setting) keeps only `ego.*` members, and its `meta.json` lists only the ego.
`meta.json` and `brake.cls` are kept in every case: they carry the label and the poses.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Mapping

from mmcd_data import schema


def member_modality(name: str) -> tuple[str | None, str | None]:
    """'cav1.lidar.npy' → ('cav1', 'lidar'); 'meta.json' → (None, None).

    Raises ValueError for a member that is neither a sensor member nor meta.json / brake.cls, so
    an unexpected member is reported rather than copied or dropped unseen.
    """
    agent, _ = schema.parse_member(name)
    if agent is None:
        if name in (schema.MEMBER_META, schema.MEMBER_BRAKE):
            return None, None
        raise ValueError(f"unexpected sample member {name!r}")
    for modality, template in schema.MEMBER_BY_MODALITY.items():
        if schema.member(template, agent) == name:
            return agent, modality
    raise ValueError(f"unexpected sample member {name!r}")


def member_allowed(name: str, case: schema.Case, split: str) -> bool:
    """Whether `case` keeps member `name` in `split`."""
    agent, modality = member_modality(name)
    if agent is None:
        return True
    if case.solo and agent != schema.EGO:
        return False
    return modality in case.modalities(split)


def solo_meta(meta: Mapping) -> dict:
    """meta.json of a solo case: the per-agent records of the ego only."""
    out = dict(meta)
    agents = meta.get("agents")
    if isinstance(agents, Mapping):
        out["agents"] = {a: v for a, v in agents.items() if a == schema.EGO}
    elif isinstance(agents, list):
        out["agents"] = [a for a in agents if a == schema.EGO]
    return out


def encode_json(obj: object) -> bytes:
    """The one JSON encoding of a member: sorted keys, so rewritten members are reproducible."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode("utf-8")


def mask_sample(sample: Mapping[str, object], case: schema.Case, split: str) -> dict:
    """A copy of `sample` ({"__key__", member: bytes}) with only the members `case` allows."""
    out = {"__key__": sample["__key__"]}
    for name, data in sample.items():
        if name.startswith("__"):
            continue
        if member_allowed(name, case, split):
            out[name] = data
    if case.solo and schema.MEMBER_META in out:
        meta = json.loads(out[schema.MEMBER_META])
        out[schema.MEMBER_META] = encode_json(solo_meta(meta))
    return out


def mask_samples(samples: Iterable[Mapping], case: schema.Case, split: str) -> Iterator[dict]:
    for s in samples:
        yield mask_sample(s, case, split)


def masked_row(row: Mapping, case: schema.Case, split: str) -> dict:
    """The manifest row of a masked sample, before its new shard / offset / sizes are known."""
    agents = [a for a in row["agents"] if not case.solo or a == schema.EGO]
    modalities = sorted(m for m in row["modalities"] if m in case.modalities(split))
    return {**row, "agents": agents, "modalities": modalities}
