"""`mmcd-model fit`: learning, exact resume, the KD student's inputs, checkpoints and clear
errors."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from support import model_fixtures as fx

from cli.errors import UserError
from mmcd_data import schema
from mmcd_model.data import loader
from mmcd_model.data.case_folder import open_split
from mmcd_model.nets import checkpoint as ck
from mmcd_model.nets.kd import bce_loss
from mmcd_model.nets.model import MMCDModel, build_model
from mmcd_model.training import train
from mmcd_model.training.trainer import Trainer

# One intra-op thread (tests/conftest.py): on a shared 2-core runner more threads spin.
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def world(module_tmp_path):
    root = module_tmp_path
    cases = {name: fx.write_case(root, name) for name in ("A", "C", "D")}
    return root, cases, fx.tiny_preset(root / "tiny.toml", epochs=2)


def fit(world, case, out, **kw):
    """Train `case` of the module's world into the folder `out` (a test's own tmp_path, so
    pytest deletes the checkpoints once the test passes)."""
    _, cases, preset = world
    cfg = train.fit_config(str(cases[case]), str(out), str(preset), **kw)
    return train.run(cfg)


def test_model_overfits_one_small_batch(world):
    _, cases, preset = world
    cfg = train.fit_config(str(cases["A"]), "unused", str(preset))
    mcfg = train.model_config(cfg, schema.case("A"))
    split = open_split(cases["A"] / "train")
    batch = next(loader.eval_batches(split.shards, loader.spec_for(mcfg), 8, 0))
    assert 0 < batch["brake"].sum() < 8
    torch.manual_seed(0)
    model = build_model(mcfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(40):
        opt.zero_grad()
        loss = bce_loss(model(batch), batch["brake"])
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        predicted = model(batch) >= 0
    assert loss.item() < 0.05
    assert torch.equal(predicted, batch["brake"].bool())


def test_resume_continues_exactly(world, tmp_path):
    root = tmp_path
    straight = fit(world, "A", root / "straight")["history"]
    fit(world, "A", root / "stopped", epochs=1)
    with pytest.raises(UserError, match="already holds a run; pass --resume"):
        fit(world, "A", root / "stopped", epochs=2)
    resumed = fit(world, "A", root / "stopped", epochs=2, resume=True)["history"]
    a = ck.read_checkpoint(root / "straight" / "last.pt")
    b = ck.read_checkpoint(root / "stopped" / "last.pt")
    assert a["step"] == b["step"] == 12 and a["epoch"] == b["epoch"] == 2
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert [r["loss"] for r in straight] == [r["loss"] for r in resumed]
    rows = list(csv.DictReader(open(root / "stopped" / "log.csv")))
    assert [r["epoch"] for r in rows] == ["1", "2"] and set(rows[0]) >= {"loss", "adr", "ir"}
    for plot in ("loss.png", "adr.png", "ir.png"):
        assert (root / "stopped" / plot).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(UserError, match=r"last.pt: was trained with different lr"):
        train.run(
            train.fit_config(
                str(world[1]["A"]), str(root / "stopped"), str(world[2]), resume=True, lr=0.1
            )
        )


def test_resume_is_exact_with_schedule_augmentation_and_validation(world, tmp_path, monkeypatch):
    """The cpu recipe's parts (cosine rate, augmentation, validation trials) keep --resume exact."""
    root = tmp_path
    recipe = dict(
        lr_schedule="cosine",
        warmup=0.2,
        grad_clip=1.0,
        val_trials=1,
        augment={"color": 0.2, "shift_px": 2, "point_jitter_m": 0.02, "point_dropout": 0.1},
    )
    straight = fit(world, "C", root / "recipe-straight", **recipe)["history"]
    resumed = fx.interrupted_then_resumed(  # the machine went away during the second epoch
        lambda resume: fit(world, "C", root / "recipe-stopped", resume=resume, **recipe),
        monkeypatch,
    )["history"]
    a = ck.read_checkpoint(root / "recipe-straight" / "last.pt")
    b = ck.read_checkpoint(root / "recipe-stopped" / "last.pt")
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert [r["loss"] for r in straight] == [r["loss"] for r in resumed]
    assert [r["val_score"] for r in straight] == [r["val_score"] for r in resumed]
    with pytest.raises(UserError, match="different epochs"):
        fit(world, "C", root / "recipe-stopped", resume=True, epochs=3, **recipe)


def test_rgb_rate_scale_applies_to_the_rgb_model_only_and_resumes_exactly(
    world, tmp_path, monkeypatch
):
    """rgb_lr_scale puts the RGB model in its own Adam group at lr × scale under the schedule;
    the LiDAR model and the decision MLP keep lr, and --resume restores both groups."""
    root = tmp_path
    recipe = dict(rgb_lr_scale=0.25, lr_schedule="cosine", warmup=0.2)
    cfg = train.fit_config(str(world[1]["C"]), "unused", str(world[2]), **recipe)
    model = build_model(train.model_config(cfg, schema.case("C")))
    opt = train.make_optimizer(model, cfg.train.lr, cfg.train.rgb_lr_scale)
    rgb, rest = opt.param_groups
    assert {id(p) for p in rgb["params"]} == {id(p) for p in model.rgb.parameters()}
    assert not {id(p) for p in rest["params"]} & {id(p) for p in model.rgb.parameters()}
    seen = []
    step = Trainer._set_lr

    def spy(self):
        step(self)
        seen.append([g["lr"] for g in self.optimizer.param_groups])

    monkeypatch.setattr(Trainer, "_set_lr", spy)
    straight = fit(world, "C", root / "rgb-rate", **recipe)["history"]
    assert len(seen) == straight[-1]["step"] and any(r > 0 for r, _ in seen)
    assert all(r == pytest.approx(0.25 * o) for r, o in seen)
    monkeypatch.setattr(Trainer, "_set_lr", step)
    fit(world, "C", root / "rgb-rate-stopped", epochs=1, **{**recipe, "lr_schedule": "constant"})
    with pytest.raises(UserError, match="different rgb_lr_scale"):
        fit(world, "C", root / "rgb-rate-stopped", epochs=2, resume=True, lr_schedule="constant")
    assert len(train.make_optimizer(model, 1e-3, 1.0).param_groups) == 1  # the paper's one rate


def test_a_run_saved_before_a_setting_existed_resumes_with_its_default(world, tmp_path):
    root = tmp_path
    fit(world, "A", root / "older", epochs=1)
    ckpt = ck.read_checkpoint(root / "older" / "last.pt")
    fit_saved = ckpt["config"]["fit"]
    del fit_saved["rgb_lr_scale"]  # as a run of an earlier version saved it
    # and its nested tables as the preset gave them, only the keys set: the defaults fill in
    fit_saved["augment"], fit_saved["aux"] = {}, {}
    torch.save(ckpt, root / "older" / "last.pt")
    resumed = fit(world, "A", root / "older", epochs=2, resume=True)["history"]
    assert [r["epoch"] for r in resumed] == [1, 2]
    fit_saved["augment"] = {"color": 0.5}  # a setting it did change is a different run
    torch.save(ckpt, root / "older" / "last.pt")
    with pytest.raises(UserError, match="different augment"):
        fit(world, "A", root / "older", epochs=3, resume=True)


def test_checkpoint_rebuilds_model_and_reports_bad_files(world, tmp_path):
    root = tmp_path
    fit(world, "A", root / "plain", epochs=1)
    model, ckpt = ck.load_checkpoint(root / "plain" / "best.pt")
    assert isinstance(model, MMCDModel) and model.modalities == {"rgb"}
    assert ckpt["config"]["case"] == "A" and ckpt["metrics"]["history"][0]["epoch"] == 1
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes((root / "plain" / "best.pt").read_bytes()[:500])
    with pytest.raises(UserError, match=r"corrupt.pt: not a readable checkpoint"):
        ck.load_checkpoint(bad)
    shape = tmp_path / "shape.pt"
    ckpt["model_config"] = {**ckpt["model_config"], "rgb_feature_dim": 48}
    torch.save(ckpt, shape)
    with pytest.raises(
        UserError, match=r"shape.pt: checkpoint weights do not fit this model shape"
    ):
        ck.load_checkpoint(shape)
    pickled = tmp_path / "pickled.pt"
    torch.save({"format": ck.FORMAT, "model": object()}, pickled)
    with pytest.raises(UserError, match=r"pickled.pt: not a readable checkpoint"):
        ck.load_checkpoint(pickled)


def test_a_failed_checkpoint_write_names_the_file_and_keeps_the_earlier_one(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    ck.save_checkpoint(path, {"model": {}, "epoch": 1})
    before = path.read_bytes()

    def disk_full(obj, f):
        f.write_bytes(b"half a checkpoint")
        raise RuntimeError("[enforce fail at inline_container.cc:664] . unexpected pos 64 vs 0")

    monkeypatch.setattr(ck.torch, "save", disk_full)
    with pytest.raises(
        UserError, match=r"last.pt: could not write the checkpoint \(\[enforce fail.* MiB free\)"
    ):
        ck.save_checkpoint(path, {"model": {}, "epoch": 2})
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["last.pt"]


def test_student_gets_rgb_only_and_teacher_both(world, tmp_path, monkeypatch):
    root = tmp_path
    fit(world, "C", root / "teacher", epochs=1)
    seen: list[tuple[frozenset, frozenset]] = []
    forward = MMCDModel.forward

    def spy(self, batch):
        seen.append(
            (self.modalities, frozenset(k for k in batch if isinstance(batch[k], torch.Tensor)))
        )
        return forward(self, batch)

    monkeypatch.setattr(MMCDModel, "forward", spy)
    shared = str(root / "shared-cache")
    history = fit(
        world,
        "D",
        root / "student",
        epochs=1,
        teacher=str(root / "teacher" / "best.pt"),
        cache=shared,
    )["history"]
    students = [keys for mods, keys in seen if mods == {"rgb"}]
    teachers = [keys for mods, keys in seen if mods == {"rgb", "lidar"}]
    # The frozen teacher runs once over the train samples (eval batches of 32), not every step.
    assert len(students) == history[0]["step"] and len(teachers) == 1
    seen.clear()
    fit(
        world,
        "D",
        root / "student-again",
        epochs=1,
        teacher=str(root / "teacher" / "best.pt"),
        cache=shared,
    )
    assert [m for m, _ in seen if m == {"rgb", "lidar"}] == []  # its logits were cached
    assert all("lidar" not in k and "lidar_mask" not in k for k in students)
    assert all({"lidar", "rgb"} <= k for k in teachers)
    saved = ck.read_checkpoint(root / "student" / "best.pt")
    assert saved["model_config"]["use_lidar"] is False and saved["config"]["fit"]["kd_alpha"] == 0.5


def test_wrong_case_or_teacher_is_refused(world, tmp_path):
    root = tmp_path
    with pytest.raises(UserError, match="case D trains the RGB student by distillation"):
        fit(world, "D", root / "no-teacher")
    fit(world, "A", root / "rgb-teacher", epochs=1)
    with pytest.raises(UserError, match="--teacher distils into an RGB student on case D"):
        fit(world, "C", root / "x", teacher=str(root / "rgb-teacher" / "best.pt"))
    with pytest.raises(UserError, match="rgb-teacher/best.pt: a teacher must use LiDAR"):
        fit(world, "D", root / "y", teacher=str(root / "rgb-teacher" / "best.pt"))
    with pytest.raises(UserError, match="ablation must be one of"):
        fit(world, "A", root / "z", ablation="dropout")


def test_rgb_weights_file_initialises_the_trunk(world, tmp_path):
    _, cases, small = world
    root = tmp_path
    preset = fx.tiny_preset(tmp_path / "resnet18.toml", epochs=2, model={"rgb_trunk": "resnet18"})
    with pytest.raises(UserError, match="loads a resnet18; this model's rgb_trunk is 'small'"):
        train.run(
            train.fit_config(str(cases["A"]), str(root / "small"), str(small), rgb_weights="w.pth")
        )
    cfg = train.fit_config(str(cases["A"]), "unused", str(preset))
    torch.manual_seed(123)
    trunk = build_model(train.model_config(cfg, schema.case("A"))).rgb.encoder.trunk
    state = {
        **trunk.state_dict(),
        "fc.weight": torch.zeros(1000, 512),
        "fc.bias": torch.zeros(1000),
    }
    torch.save(state, tmp_path / "resnet18.pth")  # a torchvision resnet18 state dict's layout
    train.run(
        train.fit_config(
            str(cases["A"]),
            str(root / "pretrained"),
            str(preset),
            epochs=1,
            lr=0.0,
            rgb_weights=str(tmp_path / "resnet18.pth"),
        )
    )
    saved = ck.read_checkpoint(root / "pretrained" / "best.pt")["model"]
    assert torch.equal(saved["rgb.encoder.trunk.conv1.weight"], state["conv1.weight"])
    assert torch.equal(
        saved["rgb.encoder.trunk.layer4.1.conv2.weight"], state["layer4.1.conv2.weight"]
    )


def test_balanced_brake_weight_counts_the_training_samples_only(tmp_path, capsys):
    from mmcd_model.training.train import resolve_brake_weight

    labels = np.array([1, 1] + [0] * 8 + [1] + [0] * 2, np.float32)
    scenarios = ["overtaking"] * 10 + ["red_light"] * 3
    assert resolve_brake_weight("balanced", labels, scenarios, tmp_path) == 10 / 3
    assert resolve_brake_weight("balanced_per_scenario", labels, scenarios, tmp_path) == {
        "overtaking": 8 / 2,
        "red_light": 2 / 1,
    }
    assert resolve_brake_weight(2.5, np.zeros(3), ["overtaking"] * 3, tmp_path) == 2.5
    with pytest.raises(
        UserError, match="'balanced' needs brake frames, and the training samples have none"
    ):
        resolve_brake_weight("balanced", np.zeros(10, np.float32), ["overtaking"] * 10, tmp_path)
    # a scenario without brake frames has none to weigh: 1, said; none at all is an error
    assert resolve_brake_weight(
        "balanced_per_scenario",
        np.r_[labels[:10], 0, 0],
        scenarios[:10] + ["red_light"] * 2,
        tmp_path,
        say=True,
    ) == {"overtaking": 8 / 2, "red_light": 1.0}
    assert "no brake frame among the training samples of red_light" in capsys.readouterr().err
    with pytest.raises(
        UserError,
        match="'balanced_per_scenario' needs brake frames, and the training samples have none",
    ):
        resolve_brake_weight("balanced_per_scenario", np.zeros(4), ["overtaking"] * 4, tmp_path)


def test_per_scenario_weights_reach_the_loss_of_each_frame(world, tmp_path, monkeypatch):
    """With "balanced_per_scenario" every training step weighs each brake frame by its own
    scenario's drive / brake ratio, as the resolved config records it."""
    seen = []
    from mmcd_model.training import trainer as trainer_module

    real = trainer_module.bce_loss

    def spy(logits, targets, brake_weight=1.0):
        seen.append(brake_weight)
        return real(logits, targets, brake_weight)

    monkeypatch.setattr(trainer_module, "bce_loss", spy)
    fit(
        world,
        "A",
        tmp_path / "per-scenario",
        epochs=1,
        brake_weight="balanced_per_scenario",
        val_trials=0,
    )
    resolved = json.loads((tmp_path / "per-scenario" / schema.RESOLVED_CONFIG).read_text())[
        "brake_weight"
    ]
    assert set(resolved) == {"overtaking", "left_turn"} and all(w > 0 for w in resolved.values())
    assert seen and all(
        isinstance(w, torch.Tensor) and set(w.tolist()) <= set(resolved.values()) for w in seen
    )


def test_per_case_settings_apply_to_their_case_folder_only(tmp_path):
    preset = fx.tiny_preset(tmp_path / "tiny.toml", epochs=4)
    preset.write_text(preset.read_text() + "\n[train.per_case.C]\nepochs = 2\nlr = 5e-4\n")
    teacher = fx.write_case(tmp_path, "C", trials=1, frames=3)
    solo = fx.write_case(tmp_path, "C-solo", trials=1, frames=3)
    cfg = train.fit_config(str(teacher), "unused", str(preset))
    assert (cfg.train.epochs, cfg.train.lr) == (2, 5e-4)
    other = train.fit_config(str(solo), "unused", str(preset))
    assert (other.train.epochs, other.train.lr) == (4, 1e-3)
    assert (
        train.fit_config(str(teacher), "unused", str(preset), epochs=3).train.epochs == 3
    )  # the command line wins
    preset.write_text(preset.read_text().replace("[train.per_case.C]", "[train.per_case.E]"))
    with pytest.raises(UserError, match="unknown case folders E"):
        train.fit_config(str(teacher), "unused", str(preset))
