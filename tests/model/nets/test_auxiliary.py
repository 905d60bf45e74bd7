"""Training-only heads (mmcd_model.nets.auxiliary), view poses and `--val-trials`: the heads change
the loss and nothing a deployed model computes or sends; runs with them resume exactly."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from support import model_fixtures as fx
from typer.testing import CliRunner

from cli.model import app
from mmcd_data import schema
from mmcd_model.data import loader
from mmcd_model.data.batch import model_view
from mmcd_model.data.case_folder import open_split
from mmcd_model.evaluation import evaluate
from mmcd_model.nets import auxiliary
from mmcd_model.nets import batch_keys as BK
from mmcd_model.nets import checkpoint as ck
from mmcd_model.nets.model import build_model
from mmcd_model.training import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")

AUX = {"cell": 1.0, "state": 1.0, "distill": 1.0, "vehicles": 1.0, "bev": 1.0}


@pytest.fixture(scope="module")
def world(module_tmp_path):
    root = module_tmp_path
    cases = {
        name: fx.write_case(root / "gt", name, ground_truth=True, visible_to=("cav1",))
        for name in ("A", "C", "D")
    }
    bare = fx.write_case(root / "bare", "A")
    return cases, bare, fx.tiny_preset(root / "tiny.toml", epochs=2, model={"view_pose": True})


def _fit(case, out, preset, **kw):
    return train.run(train.fit_config(str(case), str(out), str(preset), **kw))


def test_targets_reach_training_batches_only(world):
    cases, _, preset = world
    cfg = train.fit_config(str(cases["A"]), "unused", str(preset))
    mcfg = train.model_config(cfg, schema.case("A"))
    split = open_split(cases["A"] / "train")
    trained = next(loader.eval_batches(split.shards, loader.spec_for(mcfg, targets=True), 6, 0))
    assert set(BK.TARGET_KEYS) <= set(trained)
    # the label shows to cav1 only, and so does the hazard: in view of cav1 on brake frames
    brake = trained[BK.BRAKE].bool()
    assert (
        torch.equal(trained[BK.TARGET_IN_VIEW][:, 1], brake)
        and not trained[BK.TARGET_IN_VIEW][:, 0].any()
    )
    assert not set(BK.TARGET_KEYS) & set(model_view(trained, mcfg))
    evaluated = next(
        loader.eval_batches(split.shards, loader.spec_for(mcfg), 6, 0)
    )  # what eval decodes
    assert not set(BK.TARGET_KEYS) & set(evaluated)


def test_heads_change_the_loss_and_not_the_deployed_model(world, tmp_path):
    cases, _, preset = world
    cfg = train.fit_config(str(cases["A"]), "unused", str(preset), aux=AUX)
    mcfg = train.model_config(cfg, schema.case("A"))
    split = open_split(cases["A"] / "train")
    batch = next(loader.eval_batches(split.shards, loader.spec_for(mcfg, targets=True), 6, 0))
    torch.manual_seed(0)
    model = build_model(mcfg).eval()
    heads = auxiliary.AuxiliaryHeads(mcfg.trunk_shape.channels, mcfg.rgb_feature_dim)
    with_heads = auxiliary.TrainingModel(model, heads, train.active_aux(cfg, mcfg)).eval()
    targets = {k: batch[k] for k in BK.TARGET_KEYS}
    with torch.no_grad():
        logits, terms = with_heads(model_view(batch, mcfg), targets)
        assert torch.equal(logits, model(model_view(batch, mcfg)))
    assert set(terms) == {"cell", "state", "vehicles", "bev"} and all(
        float(t) > 0 for t in terms.values()
    )  # no teacher: no distill

    _fit(cases["A"], tmp_path / "aux", preset, aux=AUX)
    _fit(cases["A"], tmp_path / "plain", preset)
    best = ck.read_checkpoint(tmp_path / "aux" / "best.pt")
    plain = ck.read_checkpoint(tmp_path / "plain" / "best.pt")
    assert "heads" not in best and "heads" in ck.read_checkpoint(tmp_path / "aux" / "last.pt")
    assert best["model"].keys() == plain["model"].keys() == model.state_dict().keys()
    assert best["metrics"]["history"][0]["loss"] != plain["metrics"]["history"][0]["loss"]
    got = [
        evaluate.run(
            evaluate.EvalConfig(
                ckpt=str(tmp_path / r / "best.pt"),
                data=str(cases["A"] / "test"),
                out=str(tmp_path / f"{r}.json"),
            )
        )
        for r in ("aux", "plain")
    ]
    assert got[0]["ps_bytes"] == got[1]["ps_bytes"]


def test_a_view_pose_costs_its_16_bytes_of_package_size(world, tmp_path):
    cases, _, preset = world
    for pose in (True, False):
        cfg = train.fit_config(str(cases["A"]), "unused", str(preset))
        mcfg = train.model_config(cfg, schema.case("A"))
        split = open_split(cases["A"] / "test")
        batch = next(loader.eval_batches(split.shards, loader.spec_for(mcfg), 4, 0))
        model = build_model(type(mcfg).from_dict(mcfg.to_dict() | {"view_pose": pose}))
        sizes = evaluate.collaborator_message(model, batch)["sizes"]
        assert sizes[BK.RGB] == 4 * mcfg.rgb_feature_dim
        assert sizes.get("pose") == (16 if pose else None)


def test_feature_distillation_resumes_exactly(world, tmp_path, monkeypatch):
    cases, _, preset = world
    _fit(cases["C"], tmp_path / "teacher", preset, epochs=1)
    teacher = str(tmp_path / "teacher" / "best.pt")
    recipe = dict(
        aux=AUX,
        teacher=teacher,
        lr_schedule="cosine",
        warmup=0.2,
        augment={"color": 0.2, "shift_px": 2},
    )
    straight = _fit(cases["D"], tmp_path / "straight", preset, **recipe)["history"]
    resumed = fx.interrupted_then_resumed(
        lambda resume: _fit(cases["D"], tmp_path / "stopped", preset, resume=resume, **recipe),
        monkeypatch,
    )["history"]
    a = ck.read_checkpoint(tmp_path / "straight" / "last.pt")
    b = ck.read_checkpoint(tmp_path / "stopped" / "last.pt")
    for part in ("model", "heads"):
        assert all(torch.equal(a[part][k], b[part][k]) for k in a[part]), part
    assert a["heads"]["distill.weight"].shape[0] == 32  # the tiny teacher's lidar_feature_dim
    assert [r["loss"] for r in straight] == [r["loss"] for r in resumed]
    config = json.loads((tmp_path / "straight" / schema.RESOLVED_CONFIG).read_text())
    assert config["aux_active"] == AUX | {"depth": 0.0, "occupancy": 0.0, "lidar_heads": "always"}
    # the teacher's per-agent features are computed once, beside its logits
    cache = next((tmp_path / "straight" / "cache").glob("D-train-*/teacher-features-*.npy"))
    assert np.load(cache).shape[1:] == (schema.MAX_AGENTS, 32)


def test_heads_without_targets_switch_off_say_why_and_train_the_plain_model(
    world, tmp_path, capsys
):
    """A split without ground truth (a ROS 2 bag without /carla/objects, an AutoCast trace) trains
    with the preset's heads: those it has no targets for are off, said once on stderr and recorded
    in config.json, and the run is the run without them, weight for weight."""
    _, bare, preset = world
    asked = {"cell": 1.0, "state": 0.5, "bev": 1.0, "distill": 1.0}
    _fit(bare, tmp_path / "asked", preset, aux=asked, epochs=1)
    said = capsys.readouterr().err
    assert said.count("auxiliary heads cell, state off: no sample of") == 1
    assert said.count("auxiliary heads bev off: no sample of") == 1
    assert "hazard_actor" in said and "(actors)" in said
    config = json.loads((tmp_path / "asked" / schema.RESOLVED_CONFIG).read_text())
    assert sorted(config["aux_off"]) == ["bev", "cell", "state"]
    assert "hazard_actor" in config["aux_off"]["cell"]
    weights = {k: v for k, v in config["aux_active"].items() if k != "lidar_heads"}
    assert not any(weights.values())  # distill: no teacher; the rest: no targets
    assert config["fit"]["aux"]["cell"] == 1.0  # the preset's setting, as asked
    _fit(bare, tmp_path / "plain", preset, epochs=1)
    assert "aux_off" not in json.loads((tmp_path / "plain" / schema.RESOLVED_CONFIG).read_text())
    a = ck.read_checkpoint(tmp_path / "asked" / "last.pt")
    b = ck.read_checkpoint(tmp_path / "plain" / "last.pt")
    assert "heads" not in a and all(torch.equal(a["model"][k], b["model"][k]) for k in b["model"])


def test_a_head_trains_on_the_samples_that_have_its_targets(world):
    """Where only some samples have ground truth, a head's loss is the loss over those alone."""
    cases, _, preset = world
    cfg = train.fit_config(str(cases["A"]), "unused", str(preset), aux=AUX)
    mcfg = train.model_config(cfg, schema.case("A"))
    split = open_split(cases["A"] / "train")
    batch = next(loader.eval_batches(split.shards, loader.spec_for(mcfg, targets=True), 8, 0))
    torch.manual_seed(0)
    model = build_model(mcfg).eval()  # eval: batch statistics do not depend on the batch
    heads = auxiliary.AuxiliaryHeads(mcfg.trunk_shape.channels, mcfg.rgb_feature_dim)
    weights = auxiliary.AuxWeights(cell=1.0, state=1.0)
    have = torch.tensor([1, 0, 1, 1, 0, 0, 1, 0], dtype=torch.bool)
    targets = {k: batch[k].clone() for k in BK.TARGET_KEYS}
    targets[BK.TARGET_AVAILABLE] = targets[BK.TARGET_AVAILABLE] * have.to(
        targets[BK.TARGET_AVAILABLE].dtype
    )
    sub = {
        k: v[have] if torch.is_tensor(v) and len(v) == len(have) else v for k, v in batch.items()
    }
    with torch.no_grad():
        _, parts = model.forward_parts(model_view(batch, mcfg))
        mixed = auxiliary.aux_losses(heads, weights, parts, batch, targets, None)
        _, sub_parts = model.forward_parts(model_view(sub, mcfg))
        sub_targets = {k: v[have] for k, v in targets.items()}
        alone = auxiliary.aux_losses(heads, weights, sub_parts, sub, sub_targets, None)
    for name in ("cell", "state"):
        assert torch.allclose(mixed[name], alone[name], atol=1e-6), name


def test_val_trials_on_the_command_line(world, tmp_path):
    cases, _, preset = world
    runner = CliRunner()
    common = ["fit", "--data", str(cases["A"]), "--preset", str(preset), "--epochs", "2"]
    refused = runner.invoke(app, common + ["--out", str(tmp_path / "many"), "--val-trials", "2"])
    assert refused.exit_code != 0 and "--val-trials" in refused.output
    ok = runner.invoke(app, common + ["--out", str(tmp_path / "none"), "--val-trials", "0"])
    assert ok.exit_code == 0, ok.output
    best = ck.read_checkpoint(tmp_path / "none" / "best.pt")
    assert best["epoch"] == 2 and best["metrics"]["selection"].startswith("the last epoch")
    assert not (tmp_path / "none" / train.VALIDATION_FILE).exists()


def test_a_student_s_teacher_reads_the_cache_its_own_fit_built(world, tmp_path):
    """C's and D's train splits hold the same shards: with one --cache, D decodes its RGB only."""
    cases, _, preset = world
    cache = tmp_path / "cache"
    _fit(cases["C"], tmp_path / "teacher", preset, epochs=1, cache=str(cache))
    before = sorted(p.name for p in cache.iterdir())
    _fit(
        cases["D"],
        tmp_path / "student",
        preset,
        epochs=1,
        cache=str(cache),
        teacher=str(tmp_path / "teacher" / "best.pt"),
    )
    added = sorted(set(p.name for p in cache.iterdir()) - set(before))
    assert len(added) == 1 and added[0].startswith("D-train-")  # the student's RGB-only cache
    assert not list((cache / added[0]).glob("teacher-*.npy"))
    assert (
        len(list((cache / before[0]).glob("teacher-*.npy"))) == 1
    )  # the teacher's logits, beside its own cache


def test_the_vehicle_targets_are_rasterised_to_the_cells_that_hold_them():
    k = 3
    targets = {
        BK.TARGET_VEHICLE_CENTRE: torch.tensor([[[[0.1, 0.1], [0.9, 0.9], [0.5, 0.5]]]]),
        BK.TARGET_VEHICLE_VALID: torch.tensor([[[True, True, False]]]),
        # x, y, vx, vy: two cars in one 5 m cell, one off the grid (70 m ahead), one slot unused
        BK.TARGET_BEV_STATE: torch.tensor(
            [[[12.0, 3.0, 10.0, 0.0], [13.0, 4.0, 0.0, 0.0], [70.0, 0.0, 5.0, 0.0]]]
        ),
        BK.TARGET_BEV_VALID: torch.tensor([[True, True, True]]),
    }
    assert targets[BK.TARGET_BEV_STATE].shape[1] == k
    truth = auxiliary.vehicle_map_truth(targets, torch.tensor([[True]]), (2, 4))
    assert truth.int().tolist() == [[1, 0, 0, 0, 0, 0, 0, 1]]  # (0.1, 0.1) → cell 0, (0.9, 0.9) → 7
    occupied, velocity = auxiliary.bev_truth(targets)
    nx, ny = auxiliary.BEV.shape
    cell = 3 * ny + 4  # x 12–13 m: row (12 + 5) // 5 = 3; y 3–4 m: column (3 + 20) // 5 = 4
    assert occupied.sum() == 1 and occupied[0, cell]
    assert velocity[0, :, cell].tolist() == pytest.approx([0.5, 0.0])  # (10 + 0) / 2 / 10 m/s
