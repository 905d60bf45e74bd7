"""`mmcd-model reproduce --grid main`: three runs, a table of what was measured, reuse on rerun."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
from support import model_fixtures as fx

from cli.errors import UserError
from mmcd_data import schema
from mmcd_data.sim.sensors import CameraSpec, LidarSpec
from mmcd_model.evaluation import drive_report, paper_tables, reproduce
from mmcd_model.families import dispatch

# One intra-op thread (tests/conftest.py): on a shared 2-core runner more threads spin.
pytestmark = pytest.mark.usefixtures("one_torch_thread")
# the closed loop's episodes with small sensors and little traffic, as
# tests/data/sim/test_episode.py
TINY_DRIVE = dict(
    drive_trials=2,
    drive_background=4,
    drive_lidar=LidarSpec(channels=8, azimuths=32),
    drive_camera=CameraSpec(32, 24),
)


def test_main_grid_table_and_reuse(tmp_path, capsys):
    for name in ("A", "C", "D", "C-solo"):
        fx.write_case(tmp_path / "ds", name, trials=1, frames=8)
    preset = fx.tiny_preset(tmp_path / "tiny.toml", epochs=1)
    cfg = reproduce.ReproduceConfig(
        data=str(tmp_path / "ds"),
        out=str(tmp_path / "runs"),
        preset=str(preset),
        **TINY_DRIVE | {"drive_trials": 1},
    )
    summary = reproduce.run(cfg)
    assert list(summary["runs"]) == ["C", "D", "A", "C-solo"]
    tiny = fx.TINY_MODEL
    assert summary["runs"]["D"]["ps_bytes"] == {"rgb": 4 * tiny["rgb_feature_dim"]}
    assert summary["runs"]["C"]["ps_bytes_total"] == 4 * tiny["rgb_feature_dim"] + 4 * tiny[
        "keypoints"
    ][-1] * (tiny["lidar_feature_dim"] + 3)
    # the paper-size message, measured on a real frame: 256 float32 and 128 × (128 + 3) float32
    assert summary["paper_size_ps_bytes"] == {"lidar": 128 * 131 * 4, "rgb": 1024}
    md = (tmp_path / "runs" / "results.md").read_text()
    assert "| Case D (KD student) | yes | RGB + LiDAR | RGB |" in md
    assert "overtaking ADR" in md and "65.5 KiB" in md
    saved = json.loads((tmp_path / "runs" / "results.json").read_text())
    assert saved["runs"]["A"]["overall"] == summary["runs"]["A"]["overall"]
    stamps = {
        n: (tmp_path / "runs" / n / "best.pt").stat().st_mtime_ns for n in ("A", "C", "D", "C-solo")
    }
    # the closed loop: the reference policies and every row, one episode per scenario
    assert "All figures: `drive/drive.md`" in md
    driven = json.loads((tmp_path / "runs" / "drive" / drive_report.DRIVE_JSON).read_text())
    assert [p["label"] for p in driven["policies"]][:3] == ["expert", "never-brake", "always-brake"]
    assert len(driven["episodes"]) == 7 * 2 and driven["config"]["trials"] == 1
    assert set(summary["drive"]["labels"].values()) == {
        "expert",
        "never-brake",
        "always-brake",
        "C",
        "D",
        "A",
        "C-solo",
    }
    assert "## Closed loop" in md and "| Case C solo (no collaboration) |" in md.split("Closed")[-1]
    assert "| `always-brake` | 0/0/0 | 0/0/0 | 0/0/0 | 0/0/2 |" in md  # trial 0 is normal
    drive_stamp = (tmp_path / "runs" / "drive" / drive_report.DRIVE_JSON).stat().st_mtime_ns
    capsys.readouterr()
    again = reproduce.run(cfg)  # everything is finished: nothing is trained or evaluated again
    out = capsys.readouterr().out
    assert "eval on" not in out and "closed loop:" not in out
    assert (tmp_path / "runs" / "drive" / drive_report.DRIVE_JSON).stat().st_mtime_ns == drive_stamp
    assert {n: (tmp_path / "runs" / n / "best.pt").stat().st_mtime_ns for n in stamps} == stamps
    assert again["runs"]["C"]["overall"] == summary["runs"]["C"]["overall"]


def test_seeds_give_mean_and_std_beside_the_paper(tmp_path):
    for name in ("A", "C", "D", "C-solo"):
        fx.write_case(tmp_path / "ds", name, scenarios=("overtaking",), trials=1, frames=4)
    preset = fx.tiny_preset(tmp_path / "tiny.toml", epochs=1)
    cfg = reproduce.ReproduceConfig(
        data=str(tmp_path / "ds"),
        out=str(tmp_path / "runs"),
        preset=str(preset),
        seeds=(0, 1),
        **TINY_DRIVE,
    )
    summary = reproduce.run(cfg)
    for seed in (0, 1):
        per_seed = json.loads((tmp_path / "runs" / f"seed-{seed}" / "results.json").read_text())
        assert per_seed["seed"] == seed
    c = summary["runs"]["C"]["overall"]["ir"]
    assert len(c["values"]) == 2 and c["mean"] == pytest.approx(sum(c["values"]) / 2)
    md = (tmp_path / "runs" / "results.md").read_text()
    assert (
        "overtaking ADR" in md and " ± " in md and "(0.960)" in md
    )  # the paper's MMCD overtaking ADR
    # the closed loop of each seed's models, pooled: 2 episodes of each policy per seed
    closed = md.split("## Closed loop")[1]
    assert "over 2 training seeds, pooled" in closed and "failure rate over seeds" in closed
    assert "| `never-brake` | 0/2/0 | 0/2/0 | 2/0/0 |" in closed  # 1 accident-prone trial a seed
    assert set(summary["drive"]) == {"0", "1"}
    with pytest.raises(UserError, match="seeds must be distinct"):
        reproduce.ReproduceConfig(data="x", seeds=(1, 1))


def test_missing_case_folder_names_the_split_command(tmp_path):
    fx.write_case(tmp_path / "ds", "C")
    with pytest.raises(UserError, match=r"no case folder A, C-solo, D; run `mmcd-data split"):
        reproduce.run(
            reproduce.ReproduceConfig(data=str(tmp_path / "ds"), out=str(tmp_path / "runs"))
        )


PAPER_GRID_CASES = ("A-solo", "B-solo", "C-solo", "A", "B", "C", "D", "D-solo")


def _unavailable_stg():
    raise dispatch.FamilyUnavailable("STG is left out of this test")


def test_paper_grid_writes_both_tables_the_ablations_and_the_figure(tmp_path, monkeypatch):
    # one ground and one aerial scenario: the set gets Table II and Table III
    for name in PAPER_GRID_CASES:
        fx.write_case(
            tmp_path / "ds", name, scenarios=("overtaking", "aerial_overtaking"), trials=1, frames=3
        )
    preset = fx.tiny_preset(tmp_path / "tiny.toml", epochs=1)
    preset.write_text(preset.read_text() + "\n[aml]\nrounds = 1\n")
    monkeypatch.setattr(
        dispatch, "_stg", _unavailable_stg
    )  # the same rows whether or not STG is in the checkout
    cfg = reproduce.ReproduceConfig(
        data=str(tmp_path / "ds"),
        out=str(tmp_path / "runs"),
        preset=str(preset),
        grid="paper",
        **TINY_DRIVE | {"drive_trials": 1},  # a ground and an aerial episode per row
    )
    summary = reproduce.run(cfg)
    assert summary["runs"]["STG"]["not_run"] == "STG is left out of this test"
    assert summary["runs"]["AML"]["family"] == "aml" and summary["runs"]["AML"]["ps_bytes"] == {
        "rgb": 4 * 32
    }
    md = (tmp_path / "runs" / "results.md").read_text()
    for title in (
        "## Table II: ground vehicles",
        "## Table III: aerial-ground collaboration",
        "## Table IV: self-attention",
        "## Table V: cross-attention vs concatenation",
    ):
        assert title in md
    assert "| STG | not run: STG is left out of this test |" in md
    assert (
        "| **Non-collaborative** |" in md and "| MMCD (Case C) | RGB + LiDAR → RGB + LiDAR |" in md
    )
    assert "Scenario 1 (aerial_overtaking) ADR" in md
    # a set of both settings: each setting's orderings from the mean over its own scenarios
    assert "## Table III: the paper's orderings as measured (the mean over its scenarios)" in md
    # ours beside the paper's: COOPERNAUT is our collaborative Case B, the paper's 0.8813 / 0.9033
    ours_b = summary["runs"]["B"]["scenarios"]["overtaking"]["adr"]
    assert "| COOPERNAUT | LiDAR → LiDAR | " in md and f"{ours_b:.4f} (0.8813)" in md
    assert "(0.9033)" in md and "(0.8319)" in md and "(0.8367)" in md  # Tables III, IV, V
    # the improvement row: STG not run, so ours is "–"; the paper's computed from its own rows
    assert "| Improvement (w.r.t. STG) | MMCD vs STG | – (4.9×) | – (+3.7 %) |" in md
    png = tmp_path / "runs" / "results.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # every row it trained drives, the aerial scenario with its UAV too; STG did not run
    closed = md.split("## Closed loop")[1]
    assert "| policy | overtaking | aerial_overtaking |" in closed
    for label in ("AML", "Case A, concatenation aggregator", "Case D (KD student) (`D-solo`)"):
        assert f"| {label} |" in closed
    assert "| AML | 0/0/0 | 0/0/0 | 0/0/0 |" in closed and "STG" not in closed


def test_improvement_row_is_the_arithmetic_on_the_rows():
    def entry(adr, ir, ps):
        return {
            "label": "x",
            "case": "A",
            "ps_bytes_total": ps,
            "overtaking": {
                "adr": {"mean": adr, "std": 0.0, "values": [adr]},
                "ir": {"mean": ir, "std": 0.0, "values": [ir]},
            },
        }

    runs = {"STG": entry(0.5, 0.8, 5000), "C": entry(0.6, 0.7, 70000), "D": entry(0.55, 0.75, 1000)}
    got = paper_tables.improvement(runs, ["overtaking"])
    assert got["ps"] == pytest.approx(5000 / 1000)
    assert got[("overtaking", "adr")] == pytest.approx((0.6 - 0.5) / 0.5)
    assert got[("overtaking", "ir")] == pytest.approx((0.7 - 0.8) / 0.8)
    assert (
        "| Improvement (w.r.t. STG) | MMCD vs STG | 5.0× (4.9×) | +20.0 % (+3.7 %) "
        "| -12.5 % (+4.1 %) |"
        in paper_tables.markdown({"preset": "p", "data": "d", "seed": 0, "runs": runs}, ())
    )
    # the paper's own rows give its printed improvements (Tables II and III, bold row)
    for scenarios, printed in (
        (("overtaking", "left_turn", "red_light"), (3.7, 4.1, 20.7, 5.9, 6.6, 9.3)),
        (
            ("aerial_overtaking", "aerial_left_turn", "aerial_red_light"),
            (6.3, 4.7, 7.0, 7.4, 3.9, 4.4),
        ),
    ):
        paper = paper_tables.improvement({}, scenarios, paper=True)
        assert [round(100 * paper[(s, m)], 1) for s in scenarios for m in ("adr", "ir")] == list(
            printed
        )
        assert round(paper["ps"], 1) == 4.9
    # a missing row gives no number
    assert paper_tables.improvement({"C": runs["C"]}, ["overtaking"])[("overtaking", "adr")] is None


def test_stg_on_a_set_without_depth_is_unavailable_not_a_failure(tmp_path):
    case = fx.write_case(tmp_path / "ds", "A", scenarios=("overtaking",), trials=1, frames=3)
    cfg = reproduce.train.fit_config(
        case, tmp_path / "run", fx.tiny_preset(tmp_path / "tiny.toml"), family="stg"
    )
    with pytest.raises(dispatch.FamilyUnavailable, match="holds no depth images"):
        dispatch.fit(cfg)
    assert not (tmp_path / "run" / "best.pt").exists()


def test_the_paper_orderings_are_marked_from_the_measured_rows():
    def entry(adr, ir):
        row = {"adr": {"mean": adr, "std": 0.0, "values": [adr]}}
        row |= {"ir": {"mean": ir, "values": [ir]}}
        return {"label": "x", "case": "A", "overall": row, "overtaking": row}

    runs = {
        "C": entry(0.9, 0.9),
        "STG": entry(0.8, 0.85),
        "B": entry(0.9, 0.95),
        "D": entry(0.9, 0.9),
    }
    marks = {claim: (mark, detail) for claim, mark, detail in paper_tables.orderings(runs)}
    assert marks["MMCD (Case C) > STG"] == ("✔", "C vs STG: ADR 0.900 vs 0.800, IR 0.900 vs 0.850")
    assert marks["MMCD (Case C) > COOPERNAUT (Case B)"][0] == "✘"  # IR lower
    assert (
        marks["Case C > Case D (the teacher above its RGB student)"][0] == "✘"
    )  # a tie is no gain
    assert marks["MMCD (Case C) > AML"] == ("–", "not measured")
    section = paper_tables.orderings_section(runs, "Table II", ["overtaking"])
    assert section[0] == "## Table II: the paper's orderings as measured (all test frames)"
    assert len(section) == 13


def test_runs_without_some_heads_are_said_in_the_results(tmp_path):
    (tmp_path / "C").mkdir()
    (tmp_path / "C" / schema.RESOLVED_CONFIG).write_text(
        json.dumps(
            {
                "aux_off": {"cell": "no hazard", "state": "no hazard", "bev": "no actors"},
                "aux_active": {"cell": 0.0, "depth": 1.0, "lidar_heads": "without_ground_truth"},
            }
        )
    )
    (tmp_path / "A").mkdir()
    (tmp_path / "A" / schema.RESOLVED_CONFIG).write_text(json.dumps({"fit": {}}))
    assert (
        reproduce.heads_off(tmp_path / "A") == {} and reproduce.heads_off(tmp_path / "none") == {}
    )
    runs = {
        "C": {"label": "Case C"} | reproduce.heads_off(tmp_path / "C"),
        "A": {"label": "Case A"} | reproduce.heads_off(tmp_path / "A"),
    }
    grid = [reproduce.RunSpec("C", "C", "Case C"), reproduce.RunSpec("A", "A", "Case A")]
    assert reproduce.heads_off_lines(runs, grid) == [
        "",
        "Trained without some of the preset's heads:",
        "- Case C: auxiliary heads bev off: no actors",
        "- Case C: auxiliary heads cell, state off: no hazard",
        "- Case C: auxiliary heads trained: depth",
    ]
    assert reproduce.heads_off_lines({"A": runs["A"]}, grid[1:]) == []


def test_a_set_of_scenarios_the_simulator_lacks_is_not_driven(tmp_path, capsys):
    cfg = reproduce.ReproduceConfig(data="x", out=str(tmp_path))
    results = {"C": {"scenarios": {"town05_route3": {}}}, "D": {"not_run": "no"}}
    driven = reproduce.drive_runs(cfg, reproduce.GRIDS["main"][:2], results, tmp_path)
    assert driven == {
        "skipped": "the built-in simulator has none of the data's scenarios (town05_route3)"
    }
    assert "closed loop: not driven" in capsys.readouterr().out
    section = reproduce.drive_section([driven], results, tmp_path)
    assert "## Closed loop" in section and "Not driven: the built-in simulator" in section
    off = reproduce.drive_runs(replace(cfg, drive_trials=0), (), results, tmp_path)
    assert reproduce.drive_section([off], results, tmp_path).endswith(
        "Not driven: --drive-trials 0.\n"
    )
    with pytest.raises(UserError, match="drive_trials must be ≥ 0"):
        reproduce.ReproduceConfig(data="x", drive_trials=-1)


def test_the_closed_loop_renders_depth_when_stg_drives(tmp_path, monkeypatch):
    """STG's detector reads depth: the grid's drive renders it when an STG row ran, not else."""
    seen = []

    def saved(dcfg):
        seen.append(dcfg)
        return {"policies": []}

    monkeypatch.setattr(reproduce.drive, "saved_result", saved)
    stg_row = reproduce.RunSpec("STG", "A", "STG", family="stg")
    a_row = reproduce.RunSpec("A", "A", "Case A")
    for name in ("STG", "A"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "best.pt").write_bytes(b"")
    cfg = reproduce.ReproduceConfig(data="x", out=str(tmp_path))
    ran = {"scenarios": {"overtaking": {}}}
    reproduce.drive_runs(cfg, (stg_row, a_row), {"STG": ran, "A": ran}, tmp_path)
    reproduce.drive_runs(cfg, (stg_row, a_row), {"STG": {"not_run": "no"}, "A": ran}, tmp_path)
    assert [d.depth for d in seen] == [True, False]
    assert [len(d.ckpts) for d in seen] == [2, 1]
