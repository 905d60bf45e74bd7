"""`verify` finds what is wrong with a dataset, one line per problem, and nothing in a sound one."""

from __future__ import annotations

import json
import pickle

import pytest
from support.split_fixtures import build_dataset
from typer.testing import CliRunner

from cli.data import app
from mmcd_data import schema
from mmcd_data.dataset import manifest, shards
from mmcd_data.inspect.verify import verify

TRIALS = {"overtaking": [True, False, True, False], "left_turn": [True, False]}


@pytest.fixture
def dataset(tmp_path):
    root = tmp_path / "ds"
    build_dataset(root, TRIALS)
    return root


def hand_built_case(root, folder: str, split_of: dict[str, str], mask=None, side=None) -> None:
    """A case folder written by hand from the dataset's samples: trials to splits by `split_of`
    (or per row by `side(row, split_of_its_trial)`), unmasked unless `mask` is given."""
    rows = {r["key"]: r for r in manifest.read_manifest(root / schema.MANIFEST)}
    side = side or (lambda row, split: split)
    out_rows = []
    for split in schema.SPLITS:
        keys = sorted(k for k, r in rows.items() if side(r, split_of.get(r["trial_id"])) == split)
        picked = [
            s
            for shard in sorted({rows[k]["shard"] for k in keys})
            for s in shards.iter_shard(root / shard)
            if s["__key__"] in keys
        ]
        picked = [mask(s, split) for s in picked] if mask else picked
        for info in shards.write_shards(
            picked, root / schema.CASES_DIR / folder / split, "overtaking", 100
        ):
            for e in info.samples:
                out_rows.append(
                    {
                        **rows[e.key],
                        "shard": f"{split}/{info.name}",
                        "offset": e.offset,
                        "sizes": dict(e.sizes),
                        "sha256": info.sha256,
                    }
                )
    manifest.write_manifest(out_rows, root / schema.CASES_DIR / folder / schema.MANIFEST)
    lists = {side: sorted(t for t, s in split_of.items() if s == side) for side in schema.SPLITS}
    config = {"case": folder, "split": {"scenarios": {"overtaking": lists}}}
    (root / schema.CASES_DIR / folder / schema.RESOLVED_CONFIG).write_text(json.dumps(config))


def flip_byte(path, at: int) -> None:
    data = bytearray(path.read_bytes())
    data[at] ^= 0xFF
    path.write_bytes(bytes(data))


def test_a_clean_dataset_has_no_problem(dataset):
    assert verify(dataset) == []


def test_a_flipped_byte_in_a_shard_is_caught(dataset):
    shard = dataset / schema.SHARDS_DIR / "overtaking-00001.tar"
    row = next(
        r
        for r in manifest.read_manifest(dataset / schema.MANIFEST)
        if r["shard"].endswith(shard.name)
    )
    flip_byte(
        shard, row["offset"] + 512 + 100
    )  # inside the first member's data, the tar still parses
    problems = verify(dataset)
    assert len(problems) == 1
    assert "shards/overtaking-00001.tar" in problems[0] and "sha256" in problems[0]


def test_a_case_shard_carrying_a_masked_modality_is_caught(dataset):
    split_of = {"overtaking-0000": "train", "overtaking-0001": "test"}
    hand_built_case(dataset, "D", split_of)  # unmasked: test shards still carry *.lidar.npy
    problems = verify(dataset)
    lidar = [
        p for p in problems if "cases/D/test" in p and ".lidar.npy, masked in case D test" in p
    ]
    assert lidar and len(lidar) == len(problems)  # every test sample, and nothing else
    assert not [p for p in problems if "cases/D/train" in p]


def test_a_properly_masked_hand_built_case_passes_and_a_solo_leak_is_caught(dataset):
    from mmcd_data.split import cases

    split_of = {"overtaking-0000": "train", "overtaking-0001": "test"}
    hand_built_case(
        dataset, "D", split_of, mask=lambda s, split: cases.mask_sample(s, schema.case("D"), split)
    )
    assert verify(dataset) == []

    # Solo case whose members are masked but whose meta.json still lists the collaborator.
    def leaky(s, split):
        masked = cases.mask_sample(s, schema.case("A-solo"), split)
        return {**masked, schema.MEMBER_META: s[schema.MEMBER_META]}

    hand_built_case(dataset, "A-solo", split_of, mask=leaky)
    problems = verify(dataset)
    assert problems and all(
        "cases/A-solo" in p and "meta.json lists cav1 in a solo case" in p for p in problems
    )


def test_a_trial_on_both_sides_of_a_case_is_caught(dataset):
    # Frame 0 of overtaking-0000 goes to test, its other frames to train: a trial split across.
    hand_built_case(
        dataset,
        "C",
        {"overtaking-0000": "train", "overtaking-0001": "test"},
        side=lambda row, split: (
            "test" if row["trial_id"] == "overtaking-0000" and row["frame"] == 0 else split
        ),
    )
    assert verify(dataset) == [
        "cases/C: trial(s) in both train and test: overtaking-0000",
        "cases/C: test trials differ from config.json: overtaking-0000",
    ]


def test_a_case_missing_frames_of_a_trial_or_off_its_recorded_split_is_caught(dataset):
    from mmcd_data.split import cases

    hand_built_case(
        dataset,
        "A",
        {"overtaking-0000": "train", "overtaking-0001": "test"},
        mask=lambda s, split: cases.mask_sample(s, schema.case("A"), split),
        side=lambda row, split: (
            None if row["trial_id"] == "overtaking-0001" and row["frame"] == 2 else split
        ),
    )
    assert verify(dataset) == ["cases/A: trial(s) only partly in the case: overtaking-0001"]
    config = dataset / schema.CASES_DIR / "A" / schema.RESOLVED_CONFIG
    config.write_text(
        json.dumps(
            {"case": "A", "split": {"scenarios": {"overtaking": {"train": ["overtaking-0002"]}}}}
        )
    )
    problems = verify(dataset)
    assert (
        "cases/A: train trials differ from config.json: overtaking-0000, overtaking-0002"
        in problems
    )
    # a config.json that breaks the case config's keys is named with the key, not read around
    for record, problem in [
        ({"case": "A"}, "no 'split' (case folder config)"),
        ({"case": "A", "split": {"scenarios": []}}, "'split.scenarios' is a list, not an object"),
        ({"case": "A", "split": {}}, "no 'split.scenarios' (split record)"),
        (["A"], "the file is a list, not an object"),
    ]:
        config.write_text(json.dumps(record))
        assert f"cases/A/config.json: no readable split record ({problem})" in verify(dataset)
    config.write_text("{")
    assert any(
        p.startswith("cases/A/config.json: no readable split record (not a JSON case folder")
        for p in verify(dataset)
    )


def test_missing_stray_and_unlisted_shards_are_named(dataset):
    (dataset / schema.SHARDS_DIR / "left_turn-00000.tar").rename(
        dataset / schema.SHARDS_DIR / "left_turn-00009.tar"
    )
    problems = verify(dataset)
    assert any(
        "shards/left_turn-00000.tar: shard named in the manifest is missing" in p for p in problems
    )
    assert any("shards/left_turn-00009.tar: shard not in the manifest" in p for p in problems)


def test_a_sample_missing_from_its_shard_is_named(dataset):
    rows = manifest.read_manifest(dataset / schema.MANIFEST)
    shard = dataset / rows[0]["shard"]
    kept = [s for s in shards.iter_shard(shard) if s["__key__"] != rows[0]["key"]]
    shards.write_shards(kept, shard.parent, rows[0]["scenario"], 100)
    problems = verify(dataset)
    assert any(f"1 manifest sample(s) missing, first {rows[0]['key']}" in p for p in problems)


def test_a_pickle_in_an_npy_member_is_caught(dataset):
    rows = manifest.read_manifest(dataset / schema.MANIFEST)
    shard = dataset / rows[0]["shard"]
    bad = [
        {**s, "ego.lidar.npy": pickle.dumps([1, 2])} if s["__key__"] == rows[0]["key"] else s
        for s in shards.iter_shard(shard)
    ]
    shards.write_shards(bad, shard.parent, rows[0]["scenario"], 100)
    problems = verify(dataset)
    assert any("bad tar structure" in p and "ego.lidar.npy" in p for p in problems)


def test_a_truncated_or_missing_trial_mcap_is_caught(dataset):
    trial = dataset / schema.TRIALS_DIR / "overtaking-0002.mcap"
    trial.write_bytes(trial.read_bytes()[: trial.stat().st_size // 2])
    (dataset / schema.TRIALS_DIR / "left_turn-0001.mcap").unlink()
    problems = verify(dataset)
    assert any(str(trial) in p for p in problems)
    assert any("left_turn-0001.mcap: trial of the manifest is missing" in p for p in problems)


def test_verify_cli_exits_non_zero_naming_each_problem(dataset):
    runner = CliRunner()
    ok = runner.invoke(app, ["verify", str(dataset)])
    assert ok.exit_code == 0 and "ok" in ok.output
    flip_byte(dataset / schema.SHARDS_DIR / "left_turn-00000.tar", 700)
    bad = runner.invoke(app, ["verify", str(dataset)])
    assert (
        bad.exit_code == 1 and "left_turn-00000.tar" in bad.output and "1 problem(s)" in bad.output
    )
    missing = runner.invoke(app, ["verify", str(dataset / "nope")])
    assert missing.exit_code == 2 and "not a folder" in missing.output


def test_a_label_that_disagrees_with_the_manifest_is_caught(dataset):
    rows = manifest.read_manifest(dataset / schema.MANIFEST)
    rows[3] = {**rows[3], "brake": 1 - rows[3]["brake"]}
    manifest.write_manifest(rows, dataset / schema.MANIFEST)
    problems = verify(dataset)
    assert len(problems) == 1 and f"sample {rows[3]['key']} brake.cls is" in problems[0]
