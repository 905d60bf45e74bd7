"""A case folder as the trainer sees it: which case it is, its shards, what they physically hold.

`mmcd-data split` writes `DATASET/cases/{A..D}[-solo]/{train,test}/*.tar` with a resolved
`config.json` naming the case (docs/data-contract.md §4). The trainer never takes the modalities
from a flag: it reads the case here, and checks the tar headers (names only, no member bytes) so
a shard that holds a modality its case masks, or lacks one it needs, is caught before any
training step.
"""

from __future__ import annotations

import tarfile
from dataclasses import dataclass
from pathlib import Path

from mmcd_data import schema
from mmcd_data.dataset import folder_configs
from mmcd_data.dataset.shards import checked_members
from mmcd_data.errors import DataError, UserError
from mmcd_data.io import object_store


@dataclass(frozen=True)
class ShardInfo:
    path: Path
    keys: tuple[str, ...]  # sample keys in tar order
    modalities: frozenset[str]  # modalities with at least one member in this shard
    agents: frozenset[str]


@dataclass(frozen=True)
class CaseSplit:
    case: schema.Case
    split: str
    folder: Path  # the split folder holding the shards
    shards: tuple[ShardInfo, ...]
    named_as: str = (
        ""  # the split folder as outputs name it: `folder`, or its s3:// URL when read from one
    )

    @property
    def modalities(self) -> frozenset[str]:
        return frozenset().union(*(s.modalities for s in self.shards))

    @property
    def n_samples(self) -> int:
        return sum(len(s.keys) for s in self.shards)


def case_root(path: Path) -> tuple[Path, str | None]:
    """`cases/D` → (cases/D, None); `cases/D/test` → (cases/D, 'test')."""
    path = Path(path)
    if path.name in schema.SPLITS:
        return path.parent, path.name
    return path, None


def read_case(root: Path) -> schema.Case:
    """The case a folder holds: from its resolved config (`folder_configs.CASE`, as `mmcd-data
    split` writes it; a bad one, or one naming no known case, is refused), else from the folder
    name (`D`, `D-solo`)."""
    config = folder_configs.CASE.read(root, missing_ok=True)
    if config is not None:
        try:
            return schema.case(config["case"], solo=config.get("solo", False))
        except UserError as e:
            raise DataError(root / schema.RESOLVED_CONFIG, str(e)) from None
    try:
        return schema.case(root.name)
    except UserError:
        raise UserError(
            f"{root}: not a case folder: no {schema.RESOLVED_CONFIG} naming the case and the "
            f"folder name is not one of {', '.join(c.folder for c in schema.ALL_CASES)}"
        ) from None


def open_split(path: str | Path, split: str | None = None) -> CaseSplit:
    """Index the shards of one split of a case folder (the split from `path` or `split`); an
    s3:// case folder is read from its local copy (docs/data-contract.md §5)."""
    root, named = case_root(object_store.readable_folder(path))
    split = named or split
    if split not in schema.SPLITS:
        raise UserError(f"{path}: name a split folder ({' or '.join(schema.SPLITS)})")
    if not root.is_dir():
        raise UserError(f"{root}: no such case folder")
    case = read_case(root)
    folder = root / split
    tars = sorted(folder.glob("*.tar"))
    if not tars:
        raise UserError(f"{folder}: no .tar shards (run `mmcd-data split` for case {case.folder})")
    named_as = (
        str(folder)
        if not object_store.is_url(path)
        else object_store.join(str(path).removesuffix(f"/{split}"), split)
    )
    return CaseSplit(case, split, folder, tuple(index_shard(t) for t in tars), named_as)


def index_shard(path: Path) -> ShardInfo:
    """Keys, modalities and agents of a shard from its tar headers alone (no member is read),
    through the dataset's one checked tar reader (docs/reliability.md §3: regular files only,
    safe names inside the data contract)."""
    keys: dict[str, None] = {}
    modalities: set[str] = set()
    agents: set[str] = set()
    try:
        for info, _ in checked_members(path, lambda name: False):
            key, _, member = info.name.partition(".")
            keys.setdefault(key)
            agent, modality = schema.member_modality(member)
            if agent is not None and modality != schema.MODALITY_TARGET:
                agents.add(agent)
                modalities.add(modality)
    except (tarfile.TarError, EOFError, OSError, ValueError) as e:
        raise UserError(f"{path}: not a readable tar shard ({e})") from None
    if not keys:
        raise UserError(f"{path}: shard holds no samples")
    return ShardInfo(path, tuple(keys), frozenset(modalities), frozenset(agents))


def check_modalities(data: CaseSplit, needed: frozenset[str], exact: bool) -> None:
    """The case and the shards must give what the model uses (exact: and nothing more)."""
    declared = data.case.modalities(data.split)
    present = data.modalities
    if present - declared:
        raise UserError(
            f"{data.folder}: shards hold {_names(present - declared)} which case "
            f"{data.case.folder} masks in its {data.split} split"
        )
    missing = needed - present
    if missing:
        raise UserError(
            f"{data.folder}: the model needs {_names(missing)} but case {data.case.folder} "
            f"{data.split} shards hold only {_names(present)}: wrong case for this model"
        )
    if exact and present != needed:
        raise UserError(
            f"{data.folder}: case {data.case.folder} {data.split} holds {_names(present)} but the "
            f"model uses {_names(needed)}: wrong case for this model"
        )


def check_collaboration(data: CaseSplit, collaborative: bool) -> None:
    if data.case.solo == collaborative:
        model = "collaborative" if collaborative else "solo (non-collaborative)"
        raise UserError(f"{data.folder}: case {data.case.folder} does not match a {model} model")


def _names(mods: frozenset[str] | set[str]) -> str:
    return "+".join(sorted(mods)) or "nothing"
