"""The case masks of paper §IV-A, applied physically (docs/data-contract.md §4.1).

A case folder `cases/{A,B,C,D}[-solo]/{train,test}/*.tar` holds copies of the dataset's samples
with only the members its case allows: a Case D test shard has no `*.lidar.npy` member at all, so
a test can prove that no LiDAR byte reaches a Case D test run; a `-solo` case (the
non-collaborative setting) keeps only `ego.*` members, and its `meta.json` lists only the ego.
`meta.json` and `brake.cls` are kept in every case: they carry the label and the poses; each
agent's `modalities` in meta.json is cut to what the case keeps, so it never names a missing member.
The train split of a case with RGB also gets the training targets derived from each parent
sample's LiDAR (`derived_targets`, docs/data-contract.md §4.3); no test split ever does.

A case folder is built whole in a hidden sibling and renamed into place: a rerun replaces it
without mixing old and new shards, an interrupted build leaves the previous folder as it was.
"""

from __future__ import annotations

import os
import shutil
from collections import defaultdict
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

from mmcd_data import schema
from mmcd_data.dataset import (
    card,
    folder_configs,
    lidar_targets,
    manifest,
    sample_meta,
    samples,
    shards,
)
from mmcd_data.errors import DataError, UserError
from mmcd_data.io import progress

# suffix of a case folder being built; never read by verify / info / the trainer
BUILDING = ".building"
REPLACED = ".replaced"  # suffix of the previous build while the new one is swapped in


def member_allowed(name: str, case: schema.Case, split: str) -> bool:
    """Whether `case` keeps member `name` in `split`."""
    agent, modality = schema.member_modality(name)
    if modality == schema.MODALITY_TARGET:
        return trains_rgb(case, split) and (not case.solo or agent in (None, schema.EGO))
    if agent is None:
        return True
    if case.solo and agent != schema.EGO:
        return False
    return modality in case.modalities(split)


def trains_rgb(case: schema.Case, split: str) -> bool:
    """Whether `split` of `case` is one an RGB model trains on: where the training targets from
    the LiDAR (mmcd_data.dataset.lidar_targets) belong. Never a test split: a target is no input."""
    return split == "train" and schema.MODALITY_RGB in case.train


def masked_meta(meta: Mapping, case: schema.Case, split: str) -> dict:
    """meta.json as the case sees it: a solo case lists only the ego (also in the hazard ground
    truth), and each agent's `modalities` names only the ones the case keeps, so the metadata
    never promises a member the shard does not carry."""
    out = dict(meta)
    allowed = case.modalities(split)
    agents = sample_meta.agents(meta)
    out[schema.META_AGENTS] = {
        a: _agent_view(v, allowed) for a, v in agents.items() if not case.solo or a == schema.EGO
    }
    hazard = meta.get(schema.META_HAZARD)
    if isinstance(hazard, Mapping) and isinstance(
        seen_by := hazard.get(schema.META_AGENTS), Mapping
    ):
        out[schema.META_HAZARD] = {
            **hazard,
            schema.META_AGENTS: {
                a: v for a, v in seen_by.items() if not case.solo or a == schema.EGO
            },
        }
    return out


def _agent_view(record: object, allowed: frozenset[str]) -> object:
    if isinstance(record, Mapping) and schema.META_MODALITIES in record:
        return {
            **record,
            schema.META_MODALITIES: [m for m in record[schema.META_MODALITIES] if m in allowed],
        }
    return record


def mask_sample(
    sample: Mapping[str, object], case: schema.Case, split: str, targets: bool = False
) -> dict:
    """A copy of `sample` ({"__key__", member: bytes}) with only the members `case` allows; with
    `targets`, in a split an RGB model trains on, plus the targets derived from the sample's
    LiDAR (`lidar_targets`)."""
    out = {"__key__": sample["__key__"]}
    for name, data in sample.items():
        if name.startswith("__") or schema.member_modality(name)[1] == schema.MODALITY_TARGET:
            continue  # a target is derived here from what the case keeps, never copied
        if member_allowed(name, case, split):
            out[name] = data
    if schema.MEMBER_META in out:
        meta = sample_meta.decode(out[schema.MEMBER_META], str(sample["__key__"]))
        if targets and trains_rgb(case, split):
            out |= derived_targets(sample, meta, case)
        out[schema.MEMBER_META] = samples.encode_json(masked_meta(meta, case, split))
    return out


def derived_targets(sample: Mapping[str, object], meta: Mapping, case: schema.Case) -> dict:
    """The LiDAR-derived target members of `sample` (encoded), from the LiDAR of the agents the
    case keeps (the ego alone in a solo case), for the cameras it keeps: the geometry comes from
    the parent sample, the case's train split may keep no LiDAR (Case A)."""
    where = str(sample["__key__"])
    agents = [a for a in samples.sample_agents(dict(sample)) if not case.solo or a == schema.EGO]
    clouds = {
        a: samples.decode_npy(data)
        for a in agents
        if (data := sample.get(schema.member(schema.MEMBER_LIDAR, a))) is not None
    }
    cameras = [a for a in agents if schema.member(schema.MEMBER_RGB, a) in sample]
    derived = lidar_targets.sample_lidar_targets(clouds, meta, cameras, where)
    return {name: samples.encode_array(array) for name, array in derived.items()}


def mask_samples(
    stream: Iterable[Mapping], case: schema.Case, split: str, targets: bool = False
) -> Iterator[dict]:
    for s in stream:
        yield mask_sample(s, case, split, targets)


# --- Physical build: cases/{case}/{train,test}/*.tar + manifest + card + config ----------------
@dataclass(frozen=True)
class ShardLayout:
    """Shard sizing of a case: at most `samples_per_shard`, and at least `min_shards` per split and
    scenario where there are that many samples (mmcd_data.dataset.shards.shard_plan, as ingest
    does)."""

    samples_per_shard: int = 100
    min_shards: int = 8

    @classmethod
    def of_dataset(
        cls, root: Path, samples_per_shard: int | None, min_shards: int | None
    ) -> ShardLayout:
        """Unset values follow the dataset's own resolved config (written by ingest; a bad one is
        refused, `folder_configs.DATASET`), else, for a dataset folder without one, the
        defaults."""
        dataset_config = folder_configs.DATASET.read(root, missing_ok=True)
        made = dataset_config["config"] if dataset_config is not None else {}
        layout = cls(
            samples_per_shard=_first_set(
                samples_per_shard, made.get("samples_per_shard"), cls.samples_per_shard
            ),
            min_shards=_first_set(min_shards, made.get("min_shards"), cls.min_shards),
        )
        if layout.samples_per_shard < 1 or layout.min_shards < 1:
            raise UserError(f"samples per shard and min shards must be at least 1, got {layout}")
        return layout


def _first_set(*values: object) -> int:
    return int(next(v for v in values if v is not None))


def read_samples(root: Path, rows: list[Mapping]) -> Iterator[dict]:
    """The dataset samples of `rows`, in key order, read shard by shard with the safe reader."""
    wanted = {r["key"] for r in rows}
    order: dict[str, str] = {}
    for r in sorted(rows, key=lambda r: r["key"]):
        order.setdefault(r["shard"], r["key"])
    seen = 0
    for shard in sorted(order, key=order.get):
        for sample in shards.iter_shard(root / shard):
            if sample["__key__"] in wanted:
                seen += 1
                yield sample
    if seen != len(wanted):
        missing = len(wanted) - seen
        raise DataError(
            root / schema.MANIFEST,
            f"{missing} sample(s) are not in their shards; run `mmcd-data verify`",
        )


def case_rows(
    infos: list[shards.WrittenShard], rows: Mapping[str, Mapping], case: schema.Case, split: str
) -> list[dict]:
    """Manifest rows of the written case shards, paths relative to the case folder."""
    out = []
    for info in infos:
        for entry in info.samples:
            row = rows[entry.key]
            out.append(
                {
                    **row,
                    "agents": [a for a in row["agents"] if not case.solo or a == schema.EGO],
                    "modalities": samples.sample_modalities(dict.fromkeys(entry.sizes)),
                    "shard": f"{split}/{info.name}",
                    "offset": entry.offset,
                    "sizes": dict(entry.sizes),
                    "sha256": info.sha256,
                }
            )
    return out


def write_split(
    root: Path,
    out: Path,
    case: schema.Case,
    split: str,
    rows: list[Mapping],
    layout: ShardLayout,
    targets: bool = False,
) -> list[dict]:
    """One split of a case: per scenario, the masked samples into `{scenario}-{nnnnn}.tar`, as many
    per shard as lets each split of a scenario have `min_shards` shards (one per rank × worker)."""
    by_scenario: dict[str, list[Mapping]] = defaultdict(list)
    for r in rows:
        by_scenario[r["scenario"]].append(r)
    written = []
    for scenario, group in sorted(by_scenario.items()):
        size = shards.shard_plan(len(group), layout.samples_per_shard, layout.min_shards)
        stream = progress.bar(
            mask_samples(read_samples(root, group), case, split, targets),
            total=len(group),
            desc=f"{case.folder} {split} {scenario}",
            unit="sample",
        )
        infos = shards.write_shards(stream, out / split, scenario, size)
        written += case_rows(infos, {r["key"]: r for r in group}, case, split)
    (out / split).mkdir(parents=True, exist_ok=True)
    return written


def trial_sides(pin: Mapping) -> dict[str, str]:
    """trial_id → 'train' / 'test' / 'unused', from a split pin (mmcd_data.split.trials)."""
    return {
        t: side
        for lists in pin["scenarios"].values()
        for side, trials in lists.items()
        if side in (*schema.SPLITS, "unused")
        for t in trials
    }


def case_config(
    case: schema.Case, pin: Mapping, layout: ShardLayout, extra: Mapping | None
) -> dict:
    """The resolved config saved beside the case (docs/architecture.md §5); the trainer reads `case`
    from it."""
    return {
        "case": case.folder,
        "name": case.name,
        "solo": case.solo,
        "modalities": {s: sorted(case.modalities(s)) for s in schema.SPLITS},
        "samples_per_shard": layout.samples_per_shard,
        "min_shards": layout.min_shards,
        "split": {
            "seed": pin["seed"],
            "train": pin["train"],
            "test": pin["test"],
            "scenarios": {
                sc: {s: lists[s] for s in schema.SPLITS} for sc, lists in pin["scenarios"].items()
            },
        },
        **({"command": dict(extra)} if extra else {}),
    }


def build_case(
    dataset: str | os.PathLike,
    case: schema.Case,
    rows: list[Mapping],
    pin: Mapping,
    layout: ShardLayout = ShardLayout(),
    config: Mapping | None = None,
    targets: bool = False,
) -> Path:
    """Build `DATASET/cases/{case.folder}` from scratch in a hidden sibling, then swap it in, so a
    rerun never mixes old and new shards and an interrupted one leaves the old folder intact.
    `targets`: derive the training targets from the LiDAR (`derived_targets`) into its train
    split, where an RGB model trains."""
    root = Path(dataset)
    final = root / schema.CASES_DIR / case.folder
    remove_stale(final)
    tmp = final.with_name(f".{case.folder}.{os.getpid()}{BUILDING}")
    sides = trial_sides(pin)
    try:
        written = []
        for split in schema.SPLITS:
            chosen = [r for r in rows if sides.get(r["trial_id"]) == split]
            written += write_split(root, tmp, case, split, chosen, layout, targets)
        manifest.write_manifest(written, tmp / schema.MANIFEST)
        write_case_card(tmp, case, written, pin, targets and trains_rgb(case, "train"))
        folder_configs.CASE.write(tmp, case_config(case, pin, layout, config))
        swap_in(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return final


def swap_in(new: Path, final: Path) -> None:
    old = final.with_name(f".{final.name}.{os.getpid()}{REPLACED}")
    if final.exists():
        os.replace(final, old)
    os.replace(new, final)
    if old.exists():
        shutil.rmtree(old)


def remove_stale(final: Path) -> None:
    """Leftovers of an interrupted build of this case (hidden `.building` / `.replaced` folders)."""
    parent = final.parent
    if not parent.is_dir():
        return
    for p in parent.glob(f".{final.name}.*"):
        if p.is_dir() and p.name.endswith((BUILDING, REPLACED)):
            shutil.rmtree(p)


def write_case_card(
    folder: Path, case: schema.Case, rows: list[Mapping], pin: Mapping, targets: bool = False
) -> None:
    """The case's dataset card, from its own manifest rows (mmcd_data.dataset.card); `targets`: its
    train split was given the LiDAR-derived targets, whose counts the card shows."""
    kept = {s: " + ".join(sorted(case.modalities(s))) for s in schema.SPLITS}
    creation = {
        "case": case.folder,
        "source": "the parent dataset's shards, copied with the case mask applied (paper §IV-A)",
        "modalities": f"train {kept['train']}, test {kept['test']}"
        + ("; ego members only (solo)" if case.solo else ""),
        "split": f"by trial per scenario, seed {pin['seed']}, "
        f"{pin['train']} train / {pin['test']} test trials, "
        "stratified by whether a trial contains braking",
    }
    if targets:
        train = [r for r in rows if str(r["shard"]).startswith("train/")]
        creation["lidar_targets"] = card.lidar_target_counts(train)
    splits = {s: [f"{s}/*.tar"] for s in schema.SPLITS}
    card.write_card(
        folder, rows, title=f"mmcd case {case.folder}", creation=creation, splits=splits
    )
