"""The learnability probe: oracle, LiDAR ego vs collaborative, reproducibility, card section,
errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from support.probe_fixtures import MOUNT, build_probe_dataset
from support.synthetic_trial import make_pose
from typer.testing import CliRunner

from cli.data import app
from mmcd_data import schema
from mmcd_data.probe import card_section, learnability
from mmcd_data.probe.features import ORACLE_FEATURES, GridSpec, oracle_features, points_in_ego
from mmcd_data.report.metrics import accident_detection_rate, imitation_rate
from mmcd_data.split import trials

SCENARIOS = ("left_turn", "overtaking")


@pytest.fixture(scope="module")
def dataset(module_tmp_path):
    root = module_tmp_path / "ds"
    build_probe_dataset(root, SCENARIOS)
    trials.run(trials.SplitConfig(dataset=root, cases=("C", "D"), train=2, test=2, probe=False))
    return root


@pytest.fixture(scope="module")
def result(dataset):
    return learnability.run(learnability.ProbeConfig(dataset=dataset, case="C", seed=0))


def test_oracle_separates_a_synthetic_hazard(result):
    for sc in SCENARIOS:
        oracle = result["scenarios"][sc]["probes"]["oracle"]
        assert oracle["adr"] >= 0.9 and oracle["ir"] >= 0.9, (sc, oracle)


def test_collaborative_lidar_beats_ego_only_when_only_a_collaborator_sees(result):
    for sc in SCENARIOS:
        probes = result["scenarios"][sc]["probes"]
        ego, collab = probes["lidar_ego"], probes["lidar_collab"]
        assert collab["adr"] >= 0.9 and collab["ir"] >= 0.9, (sc, collab)
        assert collab["adr"] >= ego["adr"] + 0.2 and collab["ir"] > ego["ir"], (sc, ego, collab)


def test_result_reports_splits_drive_share_and_pooled_row(result):
    entry = result["scenarios"]["left_turn"]
    test = entry["test"]
    assert test["trials"] == 2 and test["frames"] == 60
    assert test["drive_share"] == pytest.approx(1 - test["brake_frames"] / test["frames"], abs=1e-4)
    pooled = result["all"]["test"]
    assert pooled["frames"] == sum(result["scenarios"][sc]["test"]["frames"] for sc in SCENARIOS)
    assert set(result["all"]["probes"]) == set(learnability.PROBES)


def test_same_seed_same_probe_json(dataset, tmp_path):
    outs = [tmp_path / "a.json", tmp_path / "b.json"]
    for out in outs:
        learnability.run(
            learnability.ProbeConfig(dataset=dataset, case="C", seed=3, out=out, write_cards=False)
        )
    assert outs[0].read_bytes() == outs[1].read_bytes()
    assert json.loads(outs[0].read_text())["seed"] == 3


def test_card_section_parses_back_to_the_result(dataset, result):
    for card_path in (
        dataset / schema.CASES_DIR / "C" / schema.DATASET_CARD,
        dataset / schema.DATASET_CARD,
    ):
        text = card_path.read_text()
        assert text.count(card_section.HEADING + "\n") == 1
        parsed = card_section.parse(text)
        for sc, entry in [*result["scenarios"].items(), ("all", result["all"])]:
            assert parsed[sc]["test_frames"] == entry["test"]["frames"]
            for name in learnability.PROBES:
                got, want = parsed[sc][name], entry["probes"][name]
                assert (got["adr"], got["ir"]) == (round(want["adr"], 3), round(want["ir"], 3)), (
                    sc,
                    name,
                )
    assert text.index(card_section.HEADING) < text.index("## Limitations")


def test_rewriting_the_section_replaces_it(result):
    card = "# t\n\n## Splits\n\nx\n\n## Limitations\n\n- y\n"
    once = card_section.splice(card, card_section.render(result))
    twice = card_section.splice(once, card_section.render(result))
    assert once == twice and once.count(card_section.HEADING) == 1 and once.endswith("- y\n")
    with pytest.raises(ValueError, match="no '## Probe' section"):
        card_section.parse(card)


def test_case_without_lidar_in_test_skips_lidar_probes(dataset, tmp_path):
    res = learnability.run(
        learnability.ProbeConfig(
            dataset=dataset, case="D", out=tmp_path / "d.json", write_cards=False
        )
    )
    probes = res["scenarios"]["left_turn"]["probes"]
    assert (
        probes["lidar_ego"]["adr"] is None
        and "no lidar in its test split" in probes["lidar_ego"]["skipped"]
    )
    assert probes["rgb_ego"]["ir"] is not None and probes["oracle"]["adr"] is not None


def test_oracle_without_ground_truth_is_reported_not_run(tmp_path):
    root = tmp_path / "ds"
    build_probe_dataset(root, ("overtaking",), trials=2, frames=10, hazard_truth=False)
    trials.run(trials.SplitConfig(dataset=root, cases=("C",), train=1, test=1, probe=False))
    res = learnability.run(learnability.ProbeConfig(dataset=root))
    oracle = res["scenarios"]["overtaking"]["probes"]["oracle"]
    assert (
        oracle["adr"] is None
        and oracle["ir"] is None
        and schema.META_HAZARD_ACTOR in oracle["skipped"]
    )
    assert res["scenarios"]["overtaking"]["probes"]["lidar_collab"]["ir"] is not None
    parsed = card_section.parse((root / schema.DATASET_CARD).read_text())
    assert parsed["overtaking"]["oracle"] is None


def test_split_of_case_c_writes_probe_and_card_section(tmp_path):
    root = tmp_path / "ds"
    build_probe_dataset(root, ("overtaking",), trials=2, frames=10)
    trials.run(trials.SplitConfig(dataset=root, cases=("C",), train=1, test=1))
    assert (root / schema.CASES_DIR / "C" / learnability.PROBE_FILE).exists()
    assert "overtaking" in card_section.parse(
        (root / schema.CASES_DIR / "C" / schema.DATASET_CARD).read_text()
    )


@pytest.mark.parametrize("args, names", [(["nope"], "nope"), (["DS", "--case", "B"], "cases/B")])
def test_cli_bad_dataset_is_one_line_error(dataset, tmp_path, args, names):
    args = [str(dataset) if a == "DS" else str(tmp_path / a) if a == "nope" else a for a in args]
    res = CliRunner().invoke(app, ["probe", *args])
    assert res.exit_code == 2
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and names in lines[0], res.output


def test_cli_probe_prints_table_and_writes_json(dataset, tmp_path):
    out = tmp_path / "p.json"
    res = CliRunner().invoke(app, ["probe", str(dataset), "--out", str(out), "--no-cards"])
    assert res.exit_code == 0, res.output
    assert (
        "lidar_collab" in res.output
        and json.loads(out.read_text())["format"] == learnability.PROBE_FORMAT
    )


def test_oracle_features_are_relative_to_the_ego():
    ego = make_pose(10.0, 5.0, 0.0, np.pi / 2)  # facing +y in the world
    meta = {
        "agents": {"ego": {"pose": ego.tolist(), "speed": 2.0}},
        schema.META_HAZARD_ACTOR: {
            "center": [10.0, 25.0, 0.7],
            "velocity": [0.0, -6.0, 0.0],
            "size": [4, 2, 1.5],
            "yaw": -np.pi / 2,
        },
    }
    f = dict(zip(ORACLE_FEATURES, oracle_features(meta, "m")))
    assert f["rel_x"] == pytest.approx(20.0) and f["rel_y"] == pytest.approx(0.0, abs=1e-9)
    assert f["rel_vx"] == pytest.approx(-8.0) and f["closing_speed"] == pytest.approx(8.0)
    assert f["time_to_closest_s"] == pytest.approx(2.5) and f["rel_yaw_cos"] == pytest.approx(-1.0)
    none = dict(zip(ORACLE_FEATURES, oracle_features({"agents": meta["agents"]}, "m")))
    assert none["no_hazard"] == 1.0 and none["ego_speed"] == 2.0


def test_points_move_into_the_ego_frame():
    ego, cav = make_pose(3.0, 0.0, 0.0, 0.2), make_pose(-7.0, 4.0, 0.0, -1.0)
    meta = {
        "agents": {
            a: {"pose": p.tolist(), "lidar_mount": MOUNT.tolist()}
            for a, p in (("ego", ego), ("cav1", cav))
        }
    }
    target = np.array([[12.0, -3.0, 1.0]])  # ego frame
    world = target @ ego[:3, :3].T + ego[:3, 3]
    t = np.linalg.inv(cav @ MOUNT)
    in_cav_lidar = np.column_stack([world @ t[:3, :3].T + t[:3, 3], [0.5]])
    got = points_in_ego(meta, "cav1", in_cav_lidar, np.linalg.inv(ego), "m")
    np.testing.assert_allclose(got, target, atol=1e-9)
    assert GridSpec().shape == (25, 25)


def test_metrics_on_plain_arrays():
    assert accident_detection_rate([1, 0, 1], [1, 1, 0]) == pytest.approx(0.5)
    assert imitation_rate(np.array([True, False]), np.array([1, 0])) == 1.0
    assert math.isnan(accident_detection_rate([1], [0]))


def test_cli_missing_shard_is_one_line_error(tmp_path):
    root = tmp_path / "ds"
    build_probe_dataset(root, ("overtaking",), trials=2, frames=6)
    trials.run(trials.SplitConfig(dataset=root, cases=("C",), train=1, test=1, probe=False))
    victim = sorted((root / schema.CASES_DIR / "C" / "test").glob("*.tar"))[0]
    victim.unlink()
    res = CliRunner().invoke(app, ["probe", str(root)])
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert (
        res.exit_code == 2
        and len(lines) == 1
        and lines[0].startswith("error:")
        and victim.name in lines[0]
    ), res.output
    assert not (root / schema.CASES_DIR / "C" / learnability.PROBE_FILE).exists()
