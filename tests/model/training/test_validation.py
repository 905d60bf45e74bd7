"""Validation trials: held out of train, never from test, stratified by braking, pinned."""

from __future__ import annotations

import json

import pytest
from support import model_fixtures as fx

from cli.errors import UserError
from mmcd_data import schema
from mmcd_model.nets import checkpoint as ck
from mmcd_model.training import train, validation

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_choice_is_stratified_seeded_and_pinned(tmp_path):
    flags = {"overtaking": {f"overtaking-{i:04d}": i % 3 == 0 for i in range(12)}}
    pin = validation.make_pin(flags, 2, seed=0)
    chosen = pin["scenarios"]["overtaking"]
    assert (
        len(chosen) == 2 and sum(flags["overtaking"][t] for t in chosen) == 1
    )  # one braking, one not
    assert (
        validation.make_pin(flags, 2, seed=0) == pin
        and validation.make_pin(flags, 2, seed=1) != pin
    )
    path = tmp_path / "val.json"
    path.write_text(json.dumps(pin))
    assert validation.resolve(flags, 2, 0, str(path)) == pin
    with pytest.raises(
        UserError, match=r"pins other validation trials than the run asks for: seed 1 \(pinned 0\)"
    ):
        validation.resolve(flags, 2, 1, str(path))
    other = {"overtaking": {f"overtaking-{i:04d}": False for i in range(20, 30)}}
    with pytest.raises(UserError, match="pinned trials not in the train split"):
        validation.resolve(other, 2, 0, str(path))


def test_a_file_that_is_not_a_validation_pin_is_refused_with_its_name(tmp_path):
    flags = {"overtaking": {f"overtaking-{i:04d}": i % 3 == 0 for i in range(12)}}
    split_pin = tmp_path / "split.json"
    split_pin.write_text(json.dumps({"format": "mmcd.split/1", "scenarios": {}}))
    with pytest.raises(
        UserError, match=r"split.json: not a validation pin \(expected format 'mmcd.validation/1'\)"
    ):
        validation.resolve(flags, 2, 0, str(split_pin))
    for name, content in (("broken.json", "{not json"), ("missing.json", None)):
        if content is not None:
            (tmp_path / name).write_text(content)
        with pytest.raises(UserError, match=f"{name}: not a valid validation pin"):
            validation.resolve(flags, 2, 0, str(tmp_path / name))


def test_validation_trials_never_train_and_never_test(tmp_path, monkeypatch):
    from mmcd_model.data import augment
    from mmcd_model.training import trainer

    case = fx.write_case(tmp_path, "A", trials=4, frames=3)
    preset = fx.tiny_preset(tmp_path / "tiny.toml", epochs=2, val_trials=1)
    trained, validated = [], []
    apply, predict = augment.apply, trainer.predict

    def spy_apply(batch, aug, gen):
        trained.extend(batch["key"])
        return apply(batch, aug, gen)

    def spy_predict(model, cached, rows, mcfg, device):
        validated.extend(cached.keys[i] for i in rows)
        return predict(model, cached, rows, mcfg, device)

    monkeypatch.setattr(augment, "apply", spy_apply)
    monkeypatch.setattr(trainer, "predict", spy_predict)
    train.run(train.fit_config(str(case), str(tmp_path / "run"), str(preset)))
    held = validation.held_out(json.loads((tmp_path / "run" / "validation.json").read_text()))
    trial = lambda key: schema.parse_sample_key(key)[0]  # noqa: E731
    train_trials = {
        f"{s}-{i:04d}" for s in ("overtaking", "left_turn") for i in range(4)
    }  # test: 4..7
    assert len(held) == 2 and held <= train_trials  # one per scenario, from the train split
    assert {trial(k) for k in validated} == held
    assert {trial(k) for k in trained} == train_trials - held  # never a validation or test trial
    ckpt = ck.read_checkpoint(tmp_path / "run" / "best.pt")
    assert ckpt["metrics"]["selection"].startswith("highest validation score")
    history = ckpt["metrics"]["history"]
    assert history and all("val_score" in r for r in history)


def test_excluded_trials_neither_train_nor_validate(tmp_path):
    """The outer fold of a nested cross-validation (bench/kfold.py --nested): left out of the
    fit entirely, and refused where it is also a validation trial."""
    case = fx.write_case(tmp_path, "A", trials=4, frames=3)
    preset = fx.tiny_preset(tmp_path / "tiny.toml", epochs=1, val_trials=1)
    cfg = train.fit_config(str(case), str(tmp_path / "run"), str(preset))
    run = train.prepare(cfg, exclude=frozenset({"overtaking-0001"}))
    data = run.data
    trials = lambda rows: {data.cached.trials[i] for i in rows}  # noqa: E731
    held = validation.held_out(data.validation_pin)
    assert "overtaking-0001" not in trials(data.train_rows) | trials(data.val_rows)
    assert trials(data.val_rows) == held and "overtaking-0001" not in held
    assert trials(data.train_rows) == {
        f"{s}-{i:04d}" for s in ("overtaking", "left_turn") for i in range(4)
    } - held - {"overtaking-0001"}
    with pytest.raises(UserError, match=f"both validated on and excluded: {sorted(held)[0]}"):
        train.prepare(cfg, exclude=frozenset({sorted(held)[0]}))
