"""Scenario names for recordings that carry none (mmcd_data/ingest/scenarios.py): `--scenario`
and `--scenario-map` label sources; a label is not a sync setting, so ingests of several folders
build one dataset, and a source ingested again under another name is renamed, not duplicated."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from support.ros2_synthetic import write_carla_bag
from support.synthetic_trial import make_trial

from mmcd_data import schema
from mmcd_data.dataset import manifest
from mmcd_data.errors import UserError
from mmcd_data.ingest.dataset import IngestConfig, run, sync_digest
from mmcd_data.mcap.trial_io import write_trial


def ingest(src, out, **kw):
    return run(IngestConfig(sources=tuple(map(str, src)), out=str(out), progress=False, **kw))


@pytest.fixture(scope="module")
def bags(module_tmp_path) -> Path:
    """bags/{overtaking,left_turn}/{a,b}.mcap: carla-ros-bridge bags that name no scenario, each
    of its own length (a source is known by its content)."""
    root = module_tmp_path / "bags"
    frames = iter(range(4, 8))
    for folder in ("overtaking", "left_turn"):
        (root / folder).mkdir(parents=True)
        for name in ("a", "b"):
            write_carla_bag(root / folder / f"{name}.mcap", frames=next(frames))
    return root


def scenarios_of(ds: Path) -> dict[str, list[str]]:
    out: dict[str, set[str]] = {}
    for r in manifest.read_manifest(ds / schema.MANIFEST):
        out.setdefault(str(r["scenario"]), set()).add(str(r["trial_id"]))
    return {k: sorted(v) for k, v in sorted(out.items())}


def test_one_folder_per_call_builds_one_dataset_of_several_scenarios(bags, tmp_path):
    ds = tmp_path / "ds"
    ingest([bags / "overtaking"], ds, scenario="overtaking")
    ingest([bags / "left_turn"], ds, scenario="left_turn")  # not "other sync settings"
    assert scenarios_of(ds) == {
        "left_turn": ["left_turn-a", "left_turn-b"],
        "overtaking": ["overtaking-a", "overtaking-b"],
    }
    assert {p.name.split("-")[0] for p in (ds / schema.SHARDS_DIR).glob("*.tar")} >= {
        "overtaking",
        "left_turn",
    }
    again = ingest([bags / "left_turn"], ds, scenario="left_turn")
    assert sorted(again.skipped) == ["left_turn-a", "left_turn-b"] and not again.built
    card = (ds / "README.md").read_text()
    assert "--scenario left_turn" in card


def test_a_source_ingested_under_another_name_is_renamed(bags, tmp_path):
    ds = tmp_path / "ds"
    ingest([bags / "overtaking"], ds)  # no name: unknown
    assert scenarios_of(ds) == {"unknown": ["unknown-a", "unknown-b"]}
    report = ingest([bags / "overtaking"], ds, scenario="overtaking")
    assert sorted(report.renamed) == ["unknown-a → overtaking-a", "unknown-b → overtaking-b"]
    assert scenarios_of(ds) == {"overtaking": ["overtaking-a", "overtaking-b"]}
    trials = sorted(p.name for p in (ds / schema.TRIALS_DIR).iterdir())
    assert trials == [
        "overtaking-a.mcap",
        "overtaking-a.source.json",
        "overtaking-b.mcap",
        "overtaking-b.source.json",
    ]
    assert not list((ds / schema.SHARDS_DIR).glob("unknown-*"))  # the old scenario's shards


def test_a_scenario_map_names_sources_by_their_longest_path(bags, tmp_path):
    (tmp_path / "scenarios.toml").write_text(
        "[scenarios]\n"
        f'"{bags}" = "mixed"\n'
        f'"{bags / "left_turn"}" = "left_turn"\n'
        f'"{bags / "left_turn" / "b.mcap"}" = "late_turn"\n'
    )
    ds = tmp_path / "ds"
    ingest([bags], ds, scenario_map=str(tmp_path / "scenarios.toml"))
    assert scenarios_of(ds) == {
        "late_turn": ["late_turn-b"],
        "left_turn": ["left_turn-a"],
        "mixed": ["mixed-a", "mixed-b"],
    }


def test_map_paths_are_relative_to_the_map_file(bags):
    (bags / "names.toml").write_text('[scenarios]\n"overtaking" = "overtaking"\n')
    try:
        names = IngestConfig(sources=(), out="x", scenario_map=str(bags / "names.toml"))
        assert names.scenario_names().of(str(bags / "overtaking" / "a.mcap")) == "overtaking"
        assert names.scenario_names().of(str(bags / "left_turn" / "a.mcap")) is None
    finally:
        (bags / "names.toml").unlink()


@pytest.mark.parametrize(
    "text, message",
    [
        ('[scenarios]\n"x" = "over taking"\n', "must be letters, digits"),
        ('[scenarios]\n"x" = 3\n', "must be letters, digits"),
        ('"x" = "overtaking"\n', r"expected one table \[scenarios\]"),
        ("[scenarios\n", "not valid TOML"),
    ],
)
def test_a_bad_scenario_map_is_refused_naming_the_file(tmp_path, text, message):
    (tmp_path / "names.toml").write_text(text)
    with pytest.raises(UserError, match=f"names.toml.*{message}"):
        IngestConfig(sources=(), out="x", scenario_map=str(tmp_path / "names.toml"))


def test_a_map_entry_that_holds_no_source_is_refused(bags, tmp_path):
    (tmp_path / "names.toml").write_text(f'[scenarios]\n"{bags / "overtakng"}" = "overtaking"\n')
    with pytest.raises(UserError, match="overtakng, which holds no source of this call"):
        ingest([bags / "overtaking"], tmp_path / "ds", scenario_map=str(tmp_path / "names.toml"))
    assert not (tmp_path / "ds").exists()


def test_a_bad_scenario_name_is_refused():
    with pytest.raises(UserError, match="--scenario: scenario 'a/b' must be letters"):
        IngestConfig(sources=(), out="x", scenario="a/b")


def test_our_own_trials_keep_their_scenario(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    write_trial(make_trial(), src / "overtaking-0000.mcap")
    same = ingest([src], tmp_path / "same", scenario="overtaking")
    assert same.trials == ["overtaking-0000"]
    with pytest.raises(UserError, match="nothing ingested"):
        ingest([src], tmp_path / "other", scenario="left_turn")
    ingest([src], tmp_path / "kept")
    report = ingest([src], tmp_path / "kept", scenario="left_turn")
    refused = [q for q in report.quarantine if "an mmcd trial of scenario" in q["problem"]]
    assert len(refused) == 1 and report.trials == ["overtaking-0000"]


def test_the_scenario_of_a_topic_map_is_not_a_sync_setting(tmp_path):
    def digest(text: str) -> str:
        path = tmp_path / "map.toml"
        path.write_text(text)
        return sync_digest(IngestConfig(sources=(), out="x", topic_map=str(path)))

    assert digest('scenario = "a"\nego_role = "hero"\n') == digest('ego_role = "hero"\n')
    assert digest('ego_role = "hero"\n') != digest('ego_role = "ego_vehicle"\n')


def test_a_default_run_records_no_scenario_options(bags, tmp_path):
    ingest([bags / "overtaking"], tmp_path / "ds")
    config = json.loads((tmp_path / "ds" / schema.RESOLVED_CONFIG).read_text())["config"]
    assert "scenario" not in config and "scenario_map" not in config
    ingest([bags / "overtaking"], tmp_path / "named", scenario="overtaking")
    config = json.loads((tmp_path / "named" / schema.RESOLVED_CONFIG).read_text())["config"]
    assert config["scenario"] == "overtaking"
