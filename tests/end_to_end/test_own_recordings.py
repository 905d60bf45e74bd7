"""A user's own recordings go from ingest to a trained model with the defaults, as the README's
"Your own recordings" runs them: generated trials of all three scenarios re-recorded as
carla-ros-bridge bags (no `/carla/objects`, a depth camera of another resolution) and as AutoCast
episodes (tests/support/foreign_formats.py), ingested once per scenario with `--scenario` into one
dataset, split with `--train 2 --test 2`, fitted with the default preset (one epoch) and
evaluated: every trial kept (the depth camera registered to the RGB camera), the auxiliary heads
without targets off with their reason recorded, metrics written."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from support.foreign_formats import (
    BagOptions,
    autocast_parent,
    short_name,
    write_autocast_episode,
    write_carla_bag,
)
from typer.testing import CliRunner

from cli.data import app as data_app
from cli.model import app as model_app
from mmcd_data import schema
from mmcd_data.dataset import manifest
from mmcd_data.mcap.trial_io import read_recording
from mmcd_data.sim.generate import GenerateConfig
from mmcd_data.sim.generate import run as generate
from mmcd_data.sim.sensors import CameraSpec, LidarSpec

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SCENARIOS = schema.GROUND_SCENARIOS
TRIALS = 4  # per scenario: 2 train + 2 test
CAMERA = CameraSpec(width=48, height=32)
DEPTH = (24, 16)  # the depth camera at half the RGB camera's resolution
# the braking trials (every second seed) brake from frame 4 to 17 on, so each side brakes
FRAMES = 24


def cli(app, *args: str) -> str:
    result = CliRunner().invoke(app, list(args))
    assert result.exit_code == 0, (args, result.output)
    return result.output


@pytest.fixture(scope="module")
def recorded(module_tmp_path) -> dict[str, list]:
    """Our trials of every scenario, read back as recordings."""
    paths = generate(
        GenerateConfig(
            out=module_tmp_path / "generated",
            scenarios=SCENARIOS,
            trials=TRIALS,
            frames=FRAMES,
            background=2,
            workers=1,
            lidar=LidarSpec(channels=16, azimuths=64),
            camera=CAMERA,
            progress=False,
        )
    )
    by_scenario: dict[str, list] = {}
    for path in paths:
        rec = read_recording(path)
        by_scenario.setdefault(rec.info.scenario, []).append(rec)
    return by_scenario


def fit_and_eval(ds: Path, runs: Path, cases: tuple[str, ...]) -> dict[str, dict]:
    """fit (default preset, one epoch) and eval every case; the student learns from case C."""
    out = {}
    for case in cases:
        teacher = ["--teacher", str(runs / "C" / "best.pt")] if case == "D" else []
        cli(model_app, "fit", "--data", str(ds / "cases" / case), "--out", str(runs / case),
            "--epochs", "1", *teacher)  # fmt: skip
        cli(model_app, "eval", "--ckpt", str(runs / case / "best.pt"),
            "--data", str(ds / "cases" / case / "test"))  # fmt: skip
        out[case] = {
            "config": json.loads((runs / case / schema.RESOLVED_CONFIG).read_text()),
            "metrics": json.loads((runs / case / "metrics.json").read_text()),
        }
    return out


def check_trained_without_ground_truth(runs: dict[str, dict]) -> None:
    for case, run in runs.items():
        off = run["config"]["aux_off"]  # the cpu preset's hazard heads: no hazard in a recording
        assert sorted(off) == ["cell", "state"], case
        assert all("hazard_actor" in reason for reason in off.values()), case
        metrics = run["metrics"]
        assert set(metrics["scenarios"]) == set(SCENARIOS), case
        assert metrics["overall"]["n"] == sum(m["n"] for m in metrics["scenarios"].values())


def test_carla_bags_ingest_split_fit_and_eval_with_the_defaults(recorded, tmp_path):
    bags, ds = tmp_path / "bags", tmp_path / "ds"
    for scenario, recs in recorded.items():
        for rec in recs:
            name = short_name(rec.info.trial_id, scenario)
            write_carla_bag(rec, bags / scenario / name, BagOptions(depth=DEPTH))
    for scenario in SCENARIOS:  # one call per scenario folder, one dataset
        cli(data_app, "ingest", str(bags / scenario), "--out", str(ds), "--scenario", scenario,
            "--no-progress")  # fmt: skip
    rows = manifest.read_manifest(ds / schema.MANIFEST)
    kept = {(str(r["scenario"]), str(r["trial_id"])) for r in rows}
    assert kept == {
        (s, rec.info.trial_id) for s, recs in recorded.items() for rec in recs
    }  # every valid trial, under its scenario and its own id
    entries = list(map(json.loads, (ds / schema.QUARANTINE).read_text().splitlines()))
    assert [q for q in entries if q.get("severity") != "note"] == []
    # every kept trial's notes (its depth registered), those of the earlier calls' scenarios too
    noted = {q["trial_id"] for q in entries if "depth" in q["note"]}
    assert noted == {trial_id for _, trial_id in kept}
    # the depth camera of its own size is registered to the RGB camera by reprojection and kept;
    # the card counts, per scenario, the trials with depth and those with ground-truth boxes
    card = (ds / schema.DATASET_CARD).read_text()
    for scenario in SCENARIOS:
        assert f"| {scenario} | {TRIALS} | {TRIALS} | 0 |" in card, card
    cli(data_app, "split", str(ds), "--case", "C", "--case", "D", "--case", "A",
        "--train", "2", "--test", "2", "--no-probe")  # fmt: skip
    check_trained_without_ground_truth(fit_and_eval(ds, tmp_path / "runs", ("C", "D", "A")))


def test_autocast_episodes_ingest_split_fit_and_eval_with_the_defaults(recorded, tmp_path):
    traces, ds = tmp_path / "autocast", tmp_path / "ds"
    for scenario, recs in recorded.items():
        for rec in recs:
            parent = autocast_parent(traces / scenario, scenario)
            write_autocast_episode(rec, parent / short_name(rec.info.trial_id, scenario))
    for scenario in SCENARIOS:
        cli(data_app, "ingest", str(traces / scenario), "--out", str(ds), "--scenario", scenario,
            "--no-progress")  # fmt: skip
    rows = manifest.read_manifest(ds / schema.MANIFEST)
    per_scenario = {s: {str(r["trial_id"]) for r in rows if r["scenario"] == s} for s in SCENARIOS}
    assert {s: len(t) for s, t in per_scenario.items()} == dict.fromkeys(SCENARIOS, TRIALS)
    cli(data_app, "split", str(ds), "--case", "C", "--train", "2", "--test", "2", "--no-probe")
    check_trained_without_ground_truth(fit_and_eval(ds, tmp_path / "runs", ("C",)))
