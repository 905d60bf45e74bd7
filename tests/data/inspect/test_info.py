"""`mmcd-data info` reports what the manifests hold: per scenario and per case."""

from __future__ import annotations

from support.split_fixtures import build_dataset
from typer.testing import CliRunner

from cli.data import app
from mmcd_data import schema
from mmcd_data.dataset import manifest
from mmcd_data.inspect import info
from mmcd_data.split.trials import SplitConfig, run


def test_scenario_summary_counts_trials_frames_brakes_agents_and_bytes(tmp_path):
    rows = build_dataset(
        tmp_path, {"overtaking": [True, False, True, False], "left_turn": [False, False]}
    )
    lines = {s["scenario"]: s for s in info.scenario_rows(rows)}
    assert lines["overtaking"]["trials"] == 4 and lines["overtaking"]["frames"] == 12
    assert lines["overtaking"]["brake_share"] == 2 / 12  # braking trials brake on frame 1 of 3
    assert lines["left_turn"]["brake_share"] == 0.0
    assert lines["all"]["frames"] == 18 and lines["all"]["agents_per_frame"] == 2.0
    assert lines["all"]["bytes"] == sum(sum(r["sizes"].values()) for r in rows)


def test_info_cli_prints_scenarios_and_cases(tmp_path):
    build_dataset(tmp_path, {"overtaking": [True, False, True, False], "left_turn": [True, False]})
    runner = CliRunner()
    before = runner.invoke(app, ["info", str(tmp_path)])
    assert before.exit_code == 0 and "cases: none built" in before.output
    run(SplitConfig(dataset=tmp_path, cases=("D", "A-solo"), train=1, test=1))
    out = runner.invoke(app, ["info", str(tmp_path)]).output
    assert "split pinned in manifests/split.json: seed 0, 1 train / 1 test trials" in out
    table = {line.split()[0]: line.split() for line in out.splitlines() if line.strip()}
    assert table["overtaking"][1:4] == ["4", "12", "16.7%"]
    assert table["left_turn"][1:4] == ["2", "6", "16.7%"]
    # case line: name, trials train / test, frames train / test
    assert table["D"][1:7] == ["2", "/", "2", "6", "/", "6"]
    assert table["A-solo"][1:7] == ["2", "/", "2", "6", "/", "6"]
    rows = manifest.read_manifest(tmp_path / schema.CASES_DIR / "A-solo" / schema.MANIFEST)
    assert info.case_rows(tmp_path)[0]["test"]["bytes"] == sum(
        sum(r["sizes"].values()) for r in rows if r["shard"].startswith("test/")
    )


def test_info_on_a_folder_without_manifest_is_a_one_line_error(tmp_path):
    result = CliRunner().invoke(app, ["info", str(tmp_path)])
    assert result.exit_code == 2 and "no manifest" in result.output
