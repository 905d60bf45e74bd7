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

from mmcd_data import samples, schema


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


def masked_meta(meta: Mapping, case: schema.Case, split: str) -> dict:
    """meta.json as the case sees it: a solo case lists only the ego (also in the hazard ground
    truth), and each agent's `modalities` names only the ones the case keeps, so the metadata
    never promises a member the shard does not carry."""
    out = dict(meta)
    allowed = case.modalities(split)
    agents = meta.get("agents", {})
    out["agents"] = {a: _agent_view(v, allowed) for a, v in agents.items() if not case.solo or a == schema.EGO}
    hazard = meta.get("hazard")
    if isinstance(hazard, Mapping) and isinstance(hazard.get("agents"), Mapping):
        out["hazard"] = {**hazard, "agents": {a: v for a, v in hazard["agents"].items() if not case.solo or a == schema.EGO}}
    return out


def _agent_view(record: object, allowed: frozenset[str]) -> object:
    if isinstance(record, Mapping) and "modalities" in record:
        return {**record, "modalities": [m for m in record["modalities"] if m in allowed]}
    return record


def mask_sample(sample: Mapping[str, object], case: schema.Case, split: str) -> dict:
    """A copy of `sample` ({"__key__", member: bytes}) with only the members `case` allows."""
    out = {"__key__": sample["__key__"]}
    for name, data in sample.items():
        if name.startswith("__"):
            continue
        if member_allowed(name, case, split):
            out[name] = data
    if schema.MEMBER_META in out:
        meta = json.loads(out[schema.MEMBER_META])
        out[schema.MEMBER_META] = samples.encode_json(masked_meta(meta, case, split))
    return out


def mask_samples(stream: Iterable[Mapping], case: schema.Case, split: str) -> Iterator[dict]:
    for s in stream:
        yield mask_sample(s, case, split)


def masked_row(row: Mapping, case: schema.Case, split: str) -> dict:
    """The manifest row of a masked sample, before its new shard / offset / sizes are known."""
    agents = [a for a in row["agents"] if not case.solo or a == schema.EGO]
    modalities = sorted(m for m in row["modalities"] if m in case.modalities(split))
    return {**row, "agents": agents, "modalities": modalities}
