"""Trial-level split: seeded, stratified by braking, pinned and never changed silently."""

from __future__ import annotations

from support import REPO
import json
from pathlib import Path

import pytest

from mmcd_data.errors import UserError
from mmcd_data.split import pins, trials
from mmcd_data.split.trials import SplitConfig


def rows_for(trials: dict[str, dict[str, bool]], frames: int = 3) -> list[dict]:
    """Manifest-like rows: braking trials brake on their last frame only."""
    rows = []
    for scenario, flags in trials.items():
        for tid, braking in flags.items():
            for f in range(frames):
                rows.append(
                    {
                        "scenario": scenario,
                        "trial_id": tid,
                        "frame": f,
                        "brake": int(braking and f == frames - 1),
                    }
                )
    return rows


def scenario_trials(scenario: str, n: int, n_braking: int) -> dict[str, bool]:
    return {f"{scenario}-{i:04d}": i < n_braking for i in range(n)}


def test_trials_by_scenario_marks_a_trial_braking_if_any_row_brakes():
    rows = rows_for({"left_turn": {"left_turn-0000": True, "left_turn-0001": False}})
    assert trials.trials_by_scenario(rows) == {
        "left_turn": {"left_turn-0000": True, "left_turn-0001": False}
    }


def test_default_split_is_12_12_disjoint_and_stratified():
    flags = scenario_trials("overtaking", 24, 6)
    lists = trials.split_scenario("overtaking", flags, 12, 12, seed=0)
    train, test = set(lists["train"]), set(lists["test"])
    assert len(train) == len(test) == 12 and not train & test and lists["unused"] == []
    assert train | test == set(flags)
    # 6 braking trials over two equal halves: 3 and 3, not whatever chance gives.
    assert sum(flags[t] for t in train) == 3 and sum(flags[t] for t in test) == 3


def test_split_is_seeded():
    flags = scenario_trials("red_light", 24, 5)
    a = trials.split_scenario("red_light", flags, 12, 12, seed=1)
    assert a == trials.split_scenario("red_light", flags, 12, 12, seed=1)
    others = [trials.split_scenario("red_light", flags, 12, 12, seed=s) for s in range(2, 6)]
    assert any(o != a for o in others)


def test_extra_trials_are_listed_unused_and_stratification_holds():
    flags = scenario_trials("overtaking", 30, 10)
    lists = trials.split_scenario("overtaking", flags, 12, 12, seed=3)
    assert len(lists["unused"]) == 6
    assert sorted(lists["train"] + lists["test"] + lists["unused"]) == sorted(flags)
    assert [sum(flags[t] for t in lists[b]) for b in ("train", "test", "unused")] == [4, 4, 2]


def test_two_trials_split_one_one():
    flags = {"t-0000": True, "t-0001": False}
    lists = trials.split_scenario("s", flags, 1, 1, seed=0)
    assert sorted(lists["train"] + lists["test"]) == ["t-0000", "t-0001"]
    assert len(lists["train"]) == len(lists["test"]) == 1


def test_ties_do_not_always_favour_train():
    # One braking and one steady trial split 1/1: which side brakes is a seeded coin, not fixed.
    sides = {
        tuple(trials.split_scenario(f"s{i}", {"a": True, "b": False}, 1, 1, seed=0)["test"])
        for i in range(20)
    }
    assert sides == {("a",), ("b",)}


def test_with_two_braking_trials_both_sides_get_one():
    # 2 braking of 8, 1/1 split: the proportional share would leave a side (or both) without any.
    for seed in range(10):
        flags = scenario_trials("left_turn", 8, 2)
        lists = trials.split_scenario("left_turn", flags, 1, 1, seed=seed)
        assert [sum(flags[t] for t in lists[b]) for b in ("train", "test")] == [1, 1]
        assert len(lists["unused"]) == 6


def test_fewer_trials_than_asked_is_a_clear_error():
    with pytest.raises(
        UserError, match=r"'overtaking' has 10 trials, fewer than the 12 train \+ 12 test"
    ):
        trials.split_scenario("overtaking", scenario_trials("overtaking", 10, 2), 12, 12, seed=0)


@pytest.mark.parametrize("n, share, sizes", [(5, 0.5, (2, 3)), (3, 0.5, (1, 2)), (2, 0.9, (1, 1)),
                                              (24, 0.5, (12, 12)), (10, 0.25, (7, 3))])  # fmt: skip
def test_a_test_share_sizes_each_scenario_rounding_half_up(n, share, sizes):
    assert trials.shared_sizes("s", n, share) == sizes


def test_a_test_share_splits_scenarios_of_different_sizes_and_is_pinned(tmp_path):
    rows = rows_for(
        {
            "overtaking": scenario_trials("overtaking", 7, 2),
            "unknown": scenario_trials("unknown", 4, 2),
        }
    )
    pin = trials.resolve_pin(SplitConfig(dataset=tmp_path, test_share=0.5), rows)
    sizes = {s: (len(v["train"]), len(v["test"])) for s, v in pin["scenarios"].items()}
    assert sizes == {"overtaking": (3, 4), "unknown": (2, 2)}
    assert pin["test_share"] == 0.5 and pin["train"] is None and pin["test"] is None
    assert all(v["unused"] == [] for v in pin["scenarios"].values())
    # both sides of a scenario with two braking trials have one
    assert all(
        set(v["braking"]) & set(v["train"]) and set(v["braking"]) & set(v["test"])
        for v in pin["scenarios"].values()
    )
    assert trials.resolve_pin(SplitConfig(dataset=tmp_path), rows) == pin  # reused
    with pytest.raises(UserError, match=r"test_share 0.25 \(pinned 0.5\)"):
        trials.resolve_pin(SplitConfig(dataset=tmp_path, test_share=0.25), rows)
    with pytest.raises(UserError, match=r"train 2 \(pinned None\)"):
        trials.resolve_pin(SplitConfig(dataset=tmp_path, train=2, test=2), rows)


def test_a_test_share_needs_two_trials_and_no_sizes():
    rows = rows_for({"tiny": scenario_trials("tiny", 1, 0)})
    with pytest.raises(UserError, match="'tiny' has 1 trial.*at least 2 per scenario"):
        trials.make_pin(trials.trials_by_scenario(rows), 12, 12, 0, test_share=0.5)
    with pytest.raises(UserError, match="--test-share sizes both sides"):
        SplitConfig(dataset="d", test_share=0.5, train=3)
    with pytest.raises(UserError, match="between 0 and 1"):
        SplitConfig(dataset="d", test_share=1.0)


def test_the_size_error_offers_a_share():
    with pytest.raises(UserError, match="--train 3 --test 3.*--test-share 0.5"):
        trials.split_scenario("unknown", scenario_trials("unknown", 6, 2), 12, 12, seed=0)


def test_pin_is_written_then_reused(tmp_path):
    rows = rows_for(
        {
            "overtaking": scenario_trials("overtaking", 8, 2),
            "left_turn": scenario_trials("left_turn", 6, 3),
        }
    )
    cfg = SplitConfig(dataset=tmp_path, seed=5, train=3, test=3)
    pin = trials.resolve_pin(cfg, rows)
    path = tmp_path / pins.SPLIT_PIN_FILE
    assert json.loads(path.read_text()) == pin
    assert pin["seed"] == 5 and set(pin["scenarios"]) == {"overtaking", "left_turn"}
    before = path.read_bytes()
    # Seed and sizes left out follow the pin; the file is reused as is.
    assert trials.resolve_pin(SplitConfig(dataset=tmp_path), rows) == pin
    assert path.read_bytes() == before


def test_a_different_seed_with_a_pin_is_refused_not_resplit(tmp_path):
    rows = rows_for({"overtaking": scenario_trials("overtaking", 8, 2)})
    pin = trials.resolve_pin(SplitConfig(dataset=tmp_path, seed=0, train=4, test=4), rows)
    with pytest.raises(UserError, match=r"seed 9 \(pinned 0\).*--repin"):
        trials.resolve_pin(SplitConfig(dataset=tmp_path, seed=9), rows)
    assert pins.read(tmp_path / pins.SPLIT_PIN_FILE, pins.SPLIT_FORMAT) == pin
    repinned = trials.resolve_pin(
        SplitConfig(dataset=tmp_path, seed=9, train=3, test=3, repin=True), rows
    )
    assert (
        repinned["seed"] == 9
        and pins.read(tmp_path / pins.SPLIT_PIN_FILE, pins.SPLIT_FORMAT) == repinned
    )


def test_a_pin_that_no_longer_matches_the_dataset_is_refused(tmp_path):
    pin_file = tmp_path / "elsewhere" / "split.json"
    rows = rows_for({"overtaking": scenario_trials("overtaking", 4, 1)})
    trials.resolve_pin(SplitConfig(dataset=tmp_path, train=2, test=2, pin=pin_file), rows)
    assert pin_file.exists() and not (tmp_path / pins.SPLIT_PIN_FILE).exists()
    grown = rows + rows_for({"overtaking": {"overtaking-0099": False}})
    with pytest.raises(UserError, match="trials not in the pin: overtaking-0099"):
        trials.resolve_pin(SplitConfig(dataset=tmp_path, pin=pin_file), grown)
    relabelled = [{**r, "brake": 0} for r in rows]
    with pytest.raises(UserError, match="braking changed since pinning for overtaking-0000"):
        trials.resolve_pin(SplitConfig(dataset=tmp_path, pin=pin_file), relabelled)
    shrunk = [r for r in rows if r["trial_id"] != "overtaking-0003"]
    with pytest.raises(UserError, match="pinned trials not in the dataset: overtaking-0003"):
        trials.resolve_pin(SplitConfig(dataset=tmp_path, pin=pin_file), shrunk)


def test_a_file_that_is_not_a_pin_is_refused(tmp_path):
    bad = tmp_path / "split.json"
    bad.write_text('{"hello": 1}')
    with pytest.raises(UserError, match="not a split pin"):
        pins.read(bad, pins.SPLIT_FORMAT)
    bad.write_text("{not json")
    with pytest.raises(UserError, match="not a valid split pin"):
        pins.read(bad, pins.SPLIT_FORMAT)


def test_the_committed_pins_load_and_a_pin_of_the_other_kind_is_refused():
    root = REPO / "manifests" / "splits"
    split_pin = pins.read(root / "builtin-seed0.json", pins.SPLIT_FORMAT)
    val_pin = pins.read(root / "builtin-seed0-val.json", pins.VALIDATION_FORMAT)
    aerial_pin = pins.read(root / "builtin-aerial-seed0.json", pins.SPLIT_FORMAT)
    assert set(aerial_pin["scenarios"]) == {f"aerial_{s}" for s in split_pin["scenarios"]}
    assert (
        set(split_pin["scenarios"])
        == set(val_pin["scenarios"])
        == {"left_turn", "overtaking", "red_light"}
    )
    # the validation trials are train trials of the pinned split
    for scenario, val_trials in val_pin["scenarios"].items():
        assert set(val_trials) <= set(split_pin["scenarios"][scenario]["train"])
    with pytest.raises(
        UserError,
        match=r"builtin-seed0-val.json: not a split pin \(expected format 'mmcd.split/1'\)",
    ):
        pins.read(root / "builtin-seed0-val.json", pins.SPLIT_FORMAT)


def test_a_pin_is_written_whole_and_only_with_a_known_format(tmp_path):
    pin = {
        "format": pins.VALIDATION_FORMAT,
        "seed": 0,
        "per_scenario": 1,
        "scenarios": {"overtaking": ["overtaking-0001"]},
    }
    pins.write(tmp_path / "validation.json", pin)
    assert pins.read(tmp_path / "validation.json", pins.VALIDATION_FORMAT) == pin
    assert [p.name for p in tmp_path.iterdir()] == ["validation.json"]  # no temporary sibling left
    with pytest.raises(ValueError, match="not a pin"):
        pins.write(tmp_path / "other.json", {"format": "mmcd.other/1", "scenarios": {}})


def test_split_cli_pins_reuses_and_refuses_a_silent_change(tmp_path):
    from support.split_fixtures import build_dataset
    from typer.testing import CliRunner

    from cli.data import app

    build_dataset(tmp_path, {"overtaking": [True, False, True, False]})
    runner = CliRunner()
    first = runner.invoke(
        app, ["split", str(tmp_path), "--case", "A", "--train", "2", "--test", "2", "--seed", "3"]
    )
    assert first.exit_code == 0, first.output
    assert "overtaking: 2 train, 2 test, 0 unused trials" in first.output
    pinned = (tmp_path / pins.SPLIT_PIN_FILE).read_bytes()
    again = runner.invoke(app, ["split", str(tmp_path), "--case", "B", "--solo"])  # follows the pin
    assert again.exit_code == 0 and (tmp_path / "cases" / "B-solo").is_dir()
    changed = runner.invoke(app, ["split", str(tmp_path), "--case", "A", "--seed", "4"])
    assert changed.exit_code == 2 and "seed 4 (pinned 3)" in changed.output
    assert (tmp_path / pins.SPLIT_PIN_FILE).read_bytes() == pinned
    both = runner.invoke(app, ["split", str(tmp_path), "--case", "A", "--all"])
    assert both.exit_code == 2 and "drop --case/--solo or --all" in both.output
    lone = runner.invoke(app, ["split", str(tmp_path), "--solo"])
    assert lone.exit_code == 2 and "--solo needs --case" in lone.output
    unknown = runner.invoke(app, ["split", str(tmp_path), "--case", "E"])
    assert unknown.exit_code == 2 and "unknown case 'E'" in unknown.output
    too_many = runner.invoke(
        app, ["split", str(tmp_path), "--train", "3", "--test", "3", "--repin"]
    )
    assert too_many.exit_code == 2 and "fewer than the 3 train + 3 test" in too_many.output
    assert (tmp_path / pins.SPLIT_PIN_FILE).read_bytes() == pinned


def test_round_trip_trials_ingest_split_read_back_with_webdataset(tmp_path):
    """Trials → ingest → split → the plain `webdataset` reader: every sample once, the recorded
    bytes and arrays, no key or trial on both sides."""
    import io

    import numpy as np
    import webdataset as wds
    from support.split_fixtures import dataset_trial

    from mmcd_data import schema
    from mmcd_data.dataset import manifest
    from mmcd_data.ingest.dataset import IngestConfig
    from mmcd_data.ingest.dataset import run as ingest
    from mmcd_data.inspect.verify import verify
    from mmcd_data.mcap import trial_io

    recorded = {}
    for scenario, flags in {
        "overtaking": [True, False, True, False],
        "left_turn": [True, False],
    }.items():
        for i, braking in enumerate(flags):
            trial = dataset_trial(scenario, i, braking, n_frames=4, agents=("ego", "cav1", "cav2"))
            trial_io.write_trial(trial, tmp_path / "src" / f"{trial.info.trial_id}.mcap")
            recorded[trial.info.trial_id] = trial
    ds = tmp_path / "ds"
    ingest(IngestConfig(sources=(str(tmp_path / "src"),), out=str(ds), progress=False))
    pin = trials.run(SplitConfig(dataset=ds, cases=("C",), train=1, test=1, seed=2))

    case_dir = ds / schema.CASES_DIR / "C"
    seen: dict[str, list[str]] = {s: [] for s in schema.SPLITS}
    for side in schema.SPLITS:
        urls = sorted(str(p) for p in (case_dir / side).glob("*.tar"))
        for sample in wds.WebDataset(urls, shardshuffle=False, empty_check=False):
            key = sample["__key__"]
            seen[side].append(key)
            trial_id, frame = schema.parse_sample_key(key)
            truth = recorded[trial_id].frames[frame]
            assert int(sample["brake.cls"]) == truth.action["brake"]
            for agent, af in truth.agents.items():
                assert sample[f"{agent}.rgb.jpg"] == af.rgb_jpeg
                points = np.load(io.BytesIO(sample[f"{agent}.lidar.npy"]), allow_pickle=False)
                np.testing.assert_array_equal(points, af.lidar)
    rows = manifest.read_manifest(case_dir / schema.MANIFEST)
    for side in schema.SPLITS:
        listed = sorted(r["key"] for r in rows if r["shard"].startswith(f"{side}/"))
        assert sorted(seen[side]) == listed and len(set(seen[side])) == len(
            seen[side]
        )  # each exactly once
    assert not set(seen["train"]) & set(seen["test"])
    trials_of = {side: {schema.parse_sample_key(k)[0] for k in keys} for side, keys in seen.items()}
    assert not trials_of["train"] & trials_of["test"]
    for side in schema.SPLITS:
        assert trials_of[side] == {t for lists in pin["scenarios"].values() for t in lists[side]}
        # the whole trial, every frame of it, is on its side
        assert len(seen[side]) == 4 * len(trials_of[side])
    # The dataset's own shards, read the same way: every manifest sample exactly once.
    urls = sorted(str(p) for p in (ds / schema.SHARDS_DIR).glob("*.tar"))
    all_keys = [s["__key__"] for s in wds.WebDataset(urls, shardshuffle=False, empty_check=False)]
    assert sorted(all_keys) == sorted(
        r["key"] for r in manifest.read_manifest(ds / schema.MANIFEST)
    )
    assert len(all_keys) == 4 * len(recorded) and len(set(all_keys)) == len(all_keys)
    assert verify(ds) == []
