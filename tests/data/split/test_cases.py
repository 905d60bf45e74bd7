"""Case masks of paper §IV-A applied physically to samples, manifests and shards."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from support import REPO

from mmcd_data import schema
from mmcd_data.dataset import samples
from mmcd_data.errors import DataError
from mmcd_data.split import cases

REPO = REPO


def sample(agents=("ego", "cav1", "cav2")) -> dict:
    s = {"__key__": "overtaking-0000_000003", schema.MEMBER_BRAKE: b"1"}
    for a in agents:
        s[schema.member(schema.MEMBER_RGB, a)] = f"jpeg-{a}".encode()
        s[schema.member(schema.MEMBER_LIDAR, a)] = f"npy-{a}".encode()
    meta = {
        "scenario": "overtaking",
        "brake_raw": 0.9,
        "agents": {
            a: {"speed": 1.0, "distance_m": 0.0, "modalities": ["lidar", "rgb"]} for a in agents
        },
        "hazard": {"actor": 7, "agents": {a: {"lidar_returns": 3, "pixels": 10} for a in agents}},
    }
    s[schema.MEMBER_META] = samples.encode_json(meta)
    return s


def test_case_table_of_the_docs_is_the_schemas():
    """docs/data-contract.md §4.1 prints the masks of paper §IV-A; schema.CASE_MODALITIES is the
    one declaration the code uses, so the table must say the same."""
    words = {"RGB": schema.MODALITY_RGB, "LiDAR": schema.MODALITY_LIDAR}
    text = (REPO / "docs" / "data-contract.md").read_text(encoding="utf-8")
    table = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0] in schema.CASE_MODALITIES:
            table[cells[0]] = tuple(
                frozenset(words[w.strip().split(" (")[0]] for w in c.split("+")) for c in cells[1:]
            )
    assert table == schema.CASE_MODALITIES


@pytest.mark.parametrize("c", schema.ALL_CASES, ids=lambda c: c.folder)
def test_mask_keeps_exactly_the_allowed_members(c):
    for split in schema.SPLITS:
        masked = cases.mask_sample(sample(), c, split)
        assert masked["__key__"] == "overtaking-0000_000003"
        assert masked[schema.MEMBER_BRAKE] == b"1" and schema.MEMBER_META in masked
        agents = [schema.EGO] if c.solo else ["ego", "cav1", "cav2"]
        expected = {
            schema.member(schema.MEMBER_BY_MODALITY[m], a)
            for a in agents
            for m in c.modalities(split)
        }
        assert set(masked) - {"__key__", schema.MEMBER_BRAKE, schema.MEMBER_META} == expected
        for name in expected:
            assert masked[name] == sample()[name]


def test_case_d_test_has_no_lidar_but_train_has():
    d = schema.case("D")
    assert not any(n.endswith(schema.LIDAR_SUFFIX) for n in cases.mask_sample(sample(), d, "test"))
    assert (
        sum(n.endswith(schema.LIDAR_SUFFIX) for n in cases.mask_sample(sample(), d, "train")) == 3
    )


def test_solo_meta_lists_only_the_ego():
    masked = cases.mask_sample(sample(), schema.case("C-solo"), "train")
    meta = json.loads(masked[schema.MEMBER_META])
    assert list(meta["agents"]) == [schema.EGO] and meta["brake_raw"] == 0.9
    assert list(meta["hazard"]["agents"]) == [schema.EGO]
    assert all(
        n.startswith("ego.")
        for n in masked
        if n not in ("__key__", schema.MEMBER_META, schema.MEMBER_BRAKE)
    )


def test_meta_names_only_the_kept_modalities():
    s = sample()
    # Case C keeps everything: meta.json is the very same bytes.
    assert (
        cases.mask_sample(s, schema.case("C"), "test")[schema.MEMBER_META] == s[schema.MEMBER_META]
    )
    meta = json.loads(cases.mask_sample(s, schema.case("D"), "test")[schema.MEMBER_META])
    assert {a: v["modalities"] for a, v in meta["agents"].items()} == {
        a: ["rgb"] for a in ("ego", "cav1", "cav2")
    }


def test_an_unknown_member_is_an_error_not_a_silent_drop():
    s = {**sample(), "cav1.depth.png": b"x"}
    with pytest.raises(ValueError, match="unexpected sample member 'cav1.depth.png'"):
        cases.mask_sample(s, schema.case("A"), "train")


# --- Physical case folders built from a dataset --------------------------------------------------
from support.split_fixtures import build_dataset  # noqa: E402

from mmcd_data.dataset import folder_configs, manifest, shards  # noqa: E402
from mmcd_data.ingest.dataset import IngestConfig, resolved_config  # noqa: E402
from mmcd_data.inspect.verify import verify  # noqa: E402
from mmcd_data.split.trials import SplitConfig, run  # noqa: E402

TRIALS = {"overtaking": [True, False, True, False], "left_turn": [True, False]}


@pytest.fixture
def dataset(tmp_path):
    root = tmp_path / "ds"
    build_dataset(root, TRIALS, agents=("ego", "cav1", "cav2"))
    return root


def members_of(folder: Path) -> dict[str, set[str]]:
    """split → every member suffix found in the split's shards."""
    out = {}
    for split in schema.SPLITS:
        out[split] = {
            n
            for t in sorted((folder / split).glob("*.tar"))
            for s in shards.iter_shard(t)
            for n in s
            if not n.startswith("__")
        }
    return out


def tree_bytes(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_all_builds_eight_case_folders_each_with_manifest_card_and_config(dataset):
    run(
        SplitConfig(
            dataset=dataset, cases=tuple(c.folder for c in schema.ALL_CASES), train=1, test=1
        )
    )
    folders = sorted(p.name for p in (dataset / schema.CASES_DIR).iterdir())
    assert folders == sorted(c.folder for c in schema.ALL_CASES) and len(folders) == 8
    for c in schema.ALL_CASES:
        folder = dataset / schema.CASES_DIR / c.folder
        rows = manifest.read_manifest(folder / schema.MANIFEST)
        card = (folder / schema.DATASET_CARD).read_text()
        assert (
            card.startswith("---\n") and f"mmcd case {c.folder}" in card and "train/*.tar" in card
        )
        assert json.loads((folder / schema.RESOLVED_CONFIG).read_text())["case"] == c.folder
        # 1 train + 1 test trial of each scenario, 3 frames each.
        assert {s: sum(r["shard"].startswith(f"{s}/") for r in rows) for s in schema.SPLITS} == {
            "train": 6,
            "test": 6,
        }
    assert verify(dataset) == []


def test_case_d_test_shards_physically_lack_lidar(dataset):
    run(SplitConfig(dataset=dataset, cases=("D",), train=1, test=1))
    found = members_of(dataset / schema.CASES_DIR / "D")
    assert not any(n.endswith(schema.LIDAR_SUFFIX) for n in found["test"])
    assert {"ego.lidar.npy", "cav1.lidar.npy", "cav2.lidar.npy", "ego.rgb.jpg"} <= found["train"]
    raw = b"".join(
        p.read_bytes() for p in (dataset / schema.CASES_DIR / "D" / "test").glob("*.tar")
    )
    assert schema.LIDAR_SUFFIX.encode() not in raw and b"\x93NUMPY" not in raw
    rows = manifest.read_manifest(dataset / schema.CASES_DIR / "D" / schema.MANIFEST)
    assert {tuple(r["modalities"]) for r in rows if r["shard"].startswith("test/")} == {("rgb",)}


def test_solo_cases_hold_only_ego_members_and_meta(dataset):
    run(SplitConfig(dataset=dataset, cases=("C-solo",), train=1, test=1))
    folder = dataset / schema.CASES_DIR / "C-solo"
    for split in schema.SPLITS:
        for t in (folder / split).glob("*.tar"):
            for s in shards.iter_shard(t):
                names = {n for n in s if not n.startswith("__")}
                targets = {"ego.target_depth.npy", schema.MEMBER_TARGET_OCCUPANCY}
                assert names == {
                    "ego.rgb.jpg",
                    "ego.lidar.npy",
                    schema.MEMBER_META,
                    schema.MEMBER_BRAKE,
                    *(targets if split == "train" else ()),
                }
                assert list(json.loads(s[schema.MEMBER_META])["agents"]) == ["ego"]
    rows = manifest.read_manifest(folder / schema.MANIFEST)
    assert {tuple(r["agents"]) for r in rows} == {("ego",)}


def test_case_samples_are_the_dataset_bytes_of_the_kept_members(dataset):
    run(
        SplitConfig(dataset=dataset, cases=("A",), train=1, test=1, pin=dataset.parent / "pin.json")
    )
    source = {
        s["__key__"]: s
        for t in sorted((dataset / schema.SHARDS_DIR).glob("*.tar"))
        for s in shards.iter_shard(t)
    }
    copied = 0
    for t in sorted((dataset / schema.CASES_DIR / "A").rglob("*.tar")):
        for s in shards.iter_shard(t):
            for name, data in s.items():
                if name.endswith(schema.RGB_SUFFIX) or name == schema.MEMBER_BRAKE:
                    assert data == source[s["__key__"]][name]
                    copied += 1
    assert copied > 0


def test_rerun_is_byte_identical_without_duplicates(dataset):
    cfg = SplitConfig(dataset=dataset, cases=("D", "B-solo"), train=1, test=1)
    run(cfg)
    first = {c: tree_bytes(dataset / schema.CASES_DIR / c) for c in cfg.cases}
    run(cfg)
    assert {c: tree_bytes(dataset / schema.CASES_DIR / c) for c in cfg.cases} == first
    assert sorted(p.name for p in (dataset / schema.CASES_DIR).iterdir()) == ["B-solo", "D"]


def test_an_interrupted_build_keeps_the_previous_case_folder(dataset, monkeypatch):
    cfg = SplitConfig(dataset=dataset, cases=("A",), train=1, test=1)
    run(cfg)
    before = tree_bytes(dataset / schema.CASES_DIR / "A")
    calls = []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    real = shards.write_shards
    monkeypatch.setattr(shards, "write_shards", failing)
    with pytest.raises(KeyboardInterrupt):
        run(cfg)
    assert tree_bytes(dataset / schema.CASES_DIR / "A") == before
    assert [p.name for p in (dataset / schema.CASES_DIR).iterdir()] == ["A"]


def write_dataset_config(dataset: Path, **settings) -> Path:
    """The config.json ingest would have written for this dataset, with these settings."""
    cfg = IngestConfig(sources=("recordings",), out=str(dataset), **settings)
    return folder_configs.DATASET.write(dataset, resolved_config(cfg, {}))


def test_case_shards_follow_the_dataset_layout_or_the_options(dataset):
    def shard_counts(folder):
        return {s: len(list((folder / s).glob("*.tar"))) for s in schema.SPLITS}

    # 2 train trials (1 per scenario) of 3 frames: at least 8 shards per split and scenario if
    # possible.
    run(SplitConfig(dataset=dataset, cases=("A",), train=1, test=1))
    assert shard_counts(dataset / schema.CASES_DIR / "A") == {"train": 6, "test": 6}
    run(SplitConfig(dataset=dataset, cases=("A",), samples_per_shard=2, min_shards=1))
    assert shard_counts(dataset / schema.CASES_DIR / "A") == {
        "train": 4,
        "test": 4,
    }  # 2 + 1 per scenario
    write_dataset_config(dataset, samples_per_shard=100, min_shards=1)
    run(SplitConfig(dataset=dataset, cases=("A",)))
    assert shard_counts(dataset / schema.CASES_DIR / "A") == {"train": 2, "test": 2}
    config = json.loads((dataset / schema.CASES_DIR / "A" / schema.RESOLVED_CONFIG).read_text())
    assert (config["samples_per_shard"], config["min_shards"]) == (100, 1)
    assert verify(dataset) == []


@pytest.mark.parametrize(
    "change, problem",
    [
        (lambda c: c["config"].pop("min_shards"), "no 'config.min_shards' (ingest settings)"),
        (lambda c: c["config"].update(min_shards="8"), "'config.min_shards' is a string, not an"),
        (lambda c: c["config"].update(min_shards=True), "'config.min_shards' is true or false"),
        (lambda c: c.update(config=[]), "'config' is a list, not an object"),
        (lambda c: c.update(extra=1), "unknown key 'extra' (dataset config"),
    ],
)
def test_a_bad_dataset_config_is_refused_not_replaced_by_defaults(dataset, change, problem):
    """split takes the dataset's shard layout from its config.json: a file that breaks the
    dataset config's keys is an error naming it and the key, never the default layout."""
    path = write_dataset_config(dataset)
    config = json.loads(path.read_text())
    change(config)
    path.write_text(json.dumps(config))
    with pytest.raises(DataError) as refused:
        run(SplitConfig(dataset=dataset, cases=("A",), train=1, test=1))
    assert str(refused.value).startswith(f"{path}: {problem}")
    assert "\n" not in str(refused.value)
    path.write_text("{not json")
    with pytest.raises(DataError, match="config.json: not a JSON dataset config"):
        run(SplitConfig(dataset=dataset, cases=("A",), train=1, test=1))
    assert not (dataset / schema.CASES_DIR / "A").exists()


def test_a_case_left_over_from_an_older_pin_is_reported_stale(dataset):
    run(SplitConfig(dataset=dataset, cases=("A", "B"), train=1, test=1, seed=0))
    seeds = iter(range(1, 50))
    old = json.loads((dataset / "manifests" / "split.json").read_text())["scenarios"]
    while True:  # a seed whose split differs from seed 0's
        seed = next(seeds)
        new = run(
            SplitConfig(dataset=dataset, cases=("A",), train=1, test=1, seed=seed, repin=True)
        )["scenarios"]
        if new != old:
            break
    problems = verify(dataset)
    assert len(problems) == 1 and problems[0].startswith(
        "cases/B: built from another split than manifests/split.json"
    )


def test_a_case_config_missing_a_key_is_not_written(tmp_path):
    """The writer checks its record against the case folder config's keys (a hand-made folder
    may name only its case; split's own config names everything)."""
    with pytest.raises(ValueError, match="case folder config not written: no 'min_shards'"):
        folder_configs.CASE.write(tmp_path, {"case": "A", "solo": False})
    assert not (tmp_path / schema.RESOLVED_CONFIG).exists()
    assert folder_configs.CASE.read(tmp_path, missing_ok=True) is None
