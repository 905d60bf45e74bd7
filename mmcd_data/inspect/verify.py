"""`mmcd-data verify DATASET`: every check a trainer needs before trusting a dataset
(docs/reliability.md §5).

- every shard re-hashed against the sha256 the manifest holds, and its tar structure read
  member by member: regular files only, safe member names, each sample's members contiguous,
  each manifest key present exactly once, sizes and offsets as the manifest says;
- every trial MCAP read with CRCs on and its summary compared with a full scan
  (`mcap.check.check_mcap`);
- every case folder obeys its mask (paper §IV-A): no member of a masked modality, a `-solo` case
  only `ego.*` members and a `meta.json` that lists only the ego, and no trial on both sides.

Problems are returned as one line each, naming the file; an empty list means the dataset is sound.
"""

from __future__ import annotations

import tarfile
from collections import Counter, defaultdict
from collections.abc import Iterator, Mapping
from pathlib import Path

from mmcd_data import schema
from mmcd_data.dataset import folder_configs, manifest, sample_meta, shards
from mmcd_data.errors import DataError, UserError
from mmcd_data.io import object_store, progress
from mmcd_data.io.digest import file_digest
from mmcd_data.mcap.check import check_mcap
from mmcd_data.split import cases, pins
from mmcd_data.split.pins import SPLIT_PIN_FILE as PIN_FILE

KEPT_DATA = (schema.MEMBER_META, schema.MEMBER_BRAKE)  # members whose bytes verify looks at


def scan_tar(path: Path) -> Iterator[tuple[str, str, int, int, bytes | None]]:
    """(key, member, header offset, size, data-or-None) per tar member; raises on bad structure.

    Data is read only where a check needs it: meta.json (the solo check), brake.cls (the label
    the manifest and the split rely on) and `.npy` members, whose headers must not ask for
    pickled objects (docs/reliability.md §3) and, where the contract fixes one, must have its
    layout (`schema.npy_layout`: a depth image, the LiDAR-derived training targets).
    """
    for info, data in shards.checked_members(path, _needed):
        key, name = shards.split_member(info.name)
        yield key, name, info.offset, info.size, data if name in KEPT_DATA else None


def _needed(member: str) -> bool:
    name = shards.split_member(member)[1]
    return name in KEPT_DATA or name.endswith(".npy")


def check_shard(path: Path, rows: list[Mapping], label: str) -> tuple[list[str], dict[str, dict]]:
    """Problems of one shard against its manifest rows, and what was found:
    key → {members, offset, data}."""
    problems: list[str] = []
    digests = {r["sha256"] for r in rows}
    if len(digests) > 1:
        problems.append(f"{label}: manifest rows disagree on the shard's sha256")
    if (digest := file_digest(path)[0]) not in digests:
        problems.append(
            f"{label}: sha256 {digest[:12]}… does not match the manifest's "
            f"{sorted(digests)[0][:12]}…"
        )
    found: dict[str, dict] = {}
    last = None
    try:
        for key, name, offset, size, data in scan_tar(path):
            if key != last and key in found:
                problems.append(f"{label}: sample {key} appears more than once")
            sample = found.setdefault(key, {"members": {}, "offset": offset, "data": {}})
            if name in sample["members"]:
                problems.append(f"{label}: sample {key} has member {name} twice")
            sample["members"][name] = size
            if data is not None:
                sample["data"][name] = data
            last = key
    except (tarfile.TarError, ValueError, OSError, EOFError) as e:
        problems.append(f"{label}: bad tar structure: {e}")
    problems += _compare_rows(found, rows, label)
    return problems, found


def _compare_rows(found: Mapping[str, dict], rows: list[Mapping], label: str) -> list[str]:
    problems = []
    by_key = {r["key"]: r for r in rows}
    if missing := sorted(set(by_key) - set(found)):
        problems.append(f"{label}: {len(missing)} manifest sample(s) missing, first {missing[0]}")
    if extra := sorted(set(found) - set(by_key)):
        problems.append(f"{label}: {len(extra)} sample(s) not in the manifest, first {extra[0]}")
    for key in sorted(set(by_key) & set(found)):
        row, got = by_key[key], found[key]
        if dict(row["sizes"]) != got["members"]:
            problems.append(f"{label}: sample {key} members/sizes differ from the manifest")
        if int(row["offset"]) != got["offset"]:
            problems.append(
                f"{label}: sample {key} at offset {got['offset']}, manifest says {row['offset']}"
            )
        brake = got["data"].get(schema.MEMBER_BRAKE)
        if brake is not None and brake.strip() != str(int(row["brake"])).encode():
            problems.append(
                f"{label}: sample {key} brake.cls is {brake[:8]!r}, manifest says {row['brake']}"
            )
    return problems


def check_shards(
    folder: Path, rows: list[Mapping], shard_dirs: tuple[str, ...]
) -> tuple[list[str], dict[str, dict]]:
    """All shards a manifest names (paths relative to `folder`, which holds the manifest), plus
    any `.tar` in `shard_dirs` that it does not name. Returns problems and, per shard, what was
    found."""
    problems: list[str] = []
    label = _label(folder)
    if dup := sorted(k for k, n in Counter(r["key"] for r in rows).items() if n > 1):
        problems.append(
            f"{label}/{schema.MANIFEST}: lists {len(dup)} key(s) more than once, first {dup[0]}"
        )
    by_shard: dict[str, list[Mapping]] = defaultdict(list)
    for r in rows:
        by_shard[r["shard"]].append(r)
    found: dict[str, dict] = {}
    shard_bar = progress.bar(
        sorted(by_shard.items()), desc=f"verify {folder.name} shards", unit="shard"
    )
    for shard, shard_rows in shard_bar:
        path = folder / shard
        if shard.startswith("/") or ".." in shard.split("/"):
            problems.append(f"{label}/{schema.MANIFEST}: shard path {shard!r} leaves the folder")
            continue
        if not path.is_file():
            problems.append(f"{label}/{shard}: shard named in the manifest is missing")
            continue
        shard_problems, found[shard] = check_shard(path, shard_rows, f"{label}/{shard}")
        problems += shard_problems
    on_disk = {
        p.relative_to(folder).as_posix() for d in shard_dirs for p in (folder / d).glob("*.tar")
    }
    for stray in sorted(on_disk - set(by_shard)):
        problems.append(f"{label}/{stray}: shard not in the manifest")
    return problems, found


def _label(folder: Path) -> str:
    """How problems name a folder: the dataset as given, a case as cases/NAME."""
    return (
        f"{schema.CASES_DIR}/{folder.name}"
        if folder.parent.name == schema.CASES_DIR
        else str(folder)
    )


def check_trials(root: Path, rows: list[Mapping]) -> list[str]:
    problems = []
    folder = root / schema.TRIALS_DIR
    named = {r["trial_id"] for r in rows}
    on_disk = {p.stem: p for p in sorted(folder.glob("*.mcap"))} if folder.is_dir() else {}
    for tid in sorted(named - set(on_disk)):
        problems.append(
            f"{folder / schema.TRIAL_FILE.format(trial_id=tid)}: trial of the manifest is missing"
        )
    for tid, path in progress.bar(on_disk.items(), desc="verify trials", unit="trial"):
        problems += check_mcap(path)
        if tid not in named:
            problems.append(f"{path}: trial has no sample in the manifest")
    return problems


def _read_rows(path: Path) -> tuple[list[Mapping] | None, list[str]]:
    if not path.is_file():
        return None, [f"{path}: missing"]
    try:
        return manifest.read_manifest(path), []
    except (ValueError, OSError) as e:
        return None, [f"{path}: unreadable manifest: {e}"]


def check_case(folder: Path, dataset_keys: Mapping[str, str]) -> list[str]:
    """One case folder: its shards, its mask, its train/test disjointness, whole trials only, and
    the trial lists its resolved config records. `dataset_keys`: key → trial_id of the dataset."""
    label = _label(folder)
    try:
        case = schema.case(folder.name)
    except UserError as e:
        return [f"{label}: {e}"]
    rows, problems = _read_rows(folder / schema.MANIFEST)
    if rows is None:
        return problems
    shard_problems, found = check_shards(folder, rows, schema.SPLITS)
    problems += shard_problems
    for shard, samples in found.items():
        split = shard.split("/", 1)[0]
        if split not in schema.SPLITS:
            problems.append(f"{label}/{shard}: shard outside {'/'.join(schema.SPLITS)}")
            continue
        problems += _check_mask(case, split, samples, f"{label}/{shard}")
    if stray := sorted({r["key"] for r in rows} - dataset_keys.keys()):
        problems.append(
            f"{label}: {len(stray)} sample(s) not in the dataset's manifest, first {stray[0]}"
        )
    sides: dict[str, set[str]] = defaultdict(set)
    for r in rows:
        sides[r["trial_id"]].add(r["shard"].split("/", 1)[0])
    if both := sorted(t for t, s in sides.items() if len(s) > 1):
        problems.append(f"{label}: trial(s) in both train and test: {', '.join(both)}")
    return (
        problems
        + _check_whole_trials(rows, dataset_keys, label)
        + _check_recorded_split(folder, rows, label)
    )


def _check_whole_trials(
    rows: list[Mapping], dataset_keys: Mapping[str, str], label: str
) -> list[str]:
    have = {r["key"] for r in rows}
    trials = {r["trial_id"] for r in rows}
    partial = sorted({t for k, t in dataset_keys.items() if t in trials and k not in have})
    return [f"{label}: trial(s) only partly in the case: {', '.join(partial)}"] if partial else []


def _check_recorded_split(folder: Path, rows: list[Mapping], label: str) -> list[str]:
    """The trials on each side are the ones the case's config.json says the split chose."""
    try:
        config = folder_configs.CASE.read(folder, need=("split",))
    except DataError as e:
        return [f"{label}/{schema.RESOLVED_CONFIG}: no readable split record ({e.problem})"]
    recorded = config["split"]["scenarios"]
    problems = []
    for side in schema.SPLITS:
        expected = {t for lists in recorded.values() for t in lists.get(side, [])}
        got = {r["trial_id"] for r in rows if r["shard"].startswith(f"{side}/")}
        if got != expected:
            diff = sorted(got ^ expected)
            problems.append(
                f"{label}: {side} trials differ from {schema.RESOLVED_CONFIG}: {', '.join(diff)}"
            )
    return problems + _check_against_pin(folder, config, label)


def _check_against_pin(folder: Path, config: Mapping, label: str) -> list[str]:
    """A case built from the dataset's default pin must still agree with it: after a `--repin`,
    a case folder that was not rebuilt is stale."""
    pin_path = folder.parent.parent / PIN_FILE
    recorded = config["split"]["scenarios"]
    if not pin_path.is_file() or (config.get("command") or {}).get("pin") is not None:
        return []
    try:
        pinned = pins.read(pin_path, pins.SPLIT_FORMAT)["scenarios"]
    except UserError as e:
        return [str(e)]
    for scenario in sorted(set(pinned) | set(recorded)):
        for side in schema.SPLITS:
            if sorted(pinned.get(scenario, {}).get(side, [])) != sorted(
                recorded.get(scenario, {}).get(side, [])
            ):
                return [
                    f"{label}: built from another split than {PIN_FILE} "
                    f"({scenario} {side} differs); rerun `mmcd-data split` for this case"
                ]
    return []


def _check_mask(
    case: schema.Case, split: str, samples: Mapping[str, dict], label: str
) -> list[str]:
    problems = []
    for key, sample in samples.items():
        for name in sample["members"]:
            try:
                allowed = cases.member_allowed(name, case, split)
            except ValueError as e:
                problems.append(f"{label}: sample {key}: {e}")
                continue
            if not allowed:
                problems.append(
                    f"{label}: sample {key} carries {name}, masked in case {case.folder} {split}"
                )
        meta = sample["data"].get(schema.MEMBER_META)
        if case.solo and meta is not None:
            try:
                agents = sample_meta.agents(sample_meta.decode(meta, f"{label}: sample {key}"))
            except DataError as e:
                problems.append(str(e))
                continue
            if others := sorted(a for a in agents if a != schema.EGO):
                problems.append(
                    f"{label}: sample {key} meta.json lists {', '.join(others)} in a solo case"
                )
    return problems


def verify(dataset_dir: str | Path) -> list[str]:
    """Every problem of the dataset at `dataset_dir`, one line each; [] when it is sound."""
    if object_store.is_url(
        dataset_dir
    ):  # a fresh download, never the readers' cache (docs/data-contract.md §5)
        url = str(dataset_dir).rstrip("/")
        with object_store.fresh_copy(url) as (copy, problems):
            problems += verify(copy)
        return [p.replace(str(copy), url) for p in problems]
    root = Path(dataset_dir)
    rows, problems = _read_rows(root / schema.MANIFEST)
    if rows is None:
        return problems
    problems += check_shards(root, rows, (schema.SHARDS_DIR,))[0]
    problems += check_trials(root, rows)
    keys = {r["key"]: r["trial_id"] for r in rows}
    cases_dir = root / schema.CASES_DIR
    if cases_dir.is_dir():
        for folder in sorted(
            p for p in cases_dir.iterdir() if p.is_dir() and not p.name.startswith(".")
        ):
            problems += check_case(folder, keys)
    return problems
