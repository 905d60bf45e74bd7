"""The AML baseline (mmcd_model/families/aml.py): one round resets, trains, copies and distils as
docs/model.md "Baselines: AML" says; a fit of family `aml` runs and its student evaluates."""

from __future__ import annotations

import json

import pytest
import torch
from support import model_fixtures as fx

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_model.evaluation import evaluate
from mmcd_model.families import aml, dispatch
from mmcd_model.nets import checkpoint as ck
from mmcd_model.nets.model import build_model
from mmcd_model.training import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _aml_preset(path, rounds: int = 1, **train_options):
    preset = fx.tiny_preset(path, epochs=1, **train_options)
    preset.write_text(preset.read_text() + f"\n[aml]\nrounds = {rounds}\nmatch_weight = 1.0\n")
    return preset


def _snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_one_round_resets_the_teacher_copies_the_head_and_trains_the_student(tmp_path, monkeypatch):
    case = fx.write_case(tmp_path / "ds", "D-solo", trials=1, frames=6)
    cfg = train.fit_config(
        case, tmp_path / "run", _aml_preset(tmp_path / "tiny.toml"), family="aml"
    )
    seen = {}
    real_reset, real_copy = aml.reset_teacher, aml.copy_head

    def reset(teacher, student):
        seen["student_at_reset"] = _snapshot(student)
        real_reset(teacher, student)
        seen["teacher_shared_after_reset"] = _snapshot(teacher.shared)

    def copy(teacher, student):
        seen["teacher_before_copy"] = _snapshot(teacher)
        seen["student_rgb_before_copy"] = _snapshot(student.rgb)
        real_copy(teacher, student)
        seen["student_after_copy"] = _snapshot(student)

    monkeypatch.setattr(aml, "reset_teacher", reset)
    monkeypatch.setattr(aml, "copy_head", copy)
    dispatch.fit(cfg)

    # the round started from the untrained student (Case A-solo's model of the same seed) ...
    torch.manual_seed(cfg.seed)
    initial = _snapshot(build_model(train.model_config(cfg, schema.case("D-solo"))))
    assert _same(seen["student_at_reset"], initial)
    # ... and the teacher's shared part was reset to exactly those weights
    assert _same(seen["teacher_shared_after_reset"], initial)
    # the teacher then trained: its shared RGB model moved away from the student's
    teacher_rgb = {
        k.removeprefix("shared.rgb."): v
        for k, v in seen["teacher_before_copy"].items()
        if k.startswith("shared.rgb.")
    }
    assert not _same(teacher_rgb, seen["student_rgb_before_copy"])
    # the head was copied: the student's decision head equals the trained teacher's, tensor for
    # tensor
    head = {
        k.removeprefix("decision."): v
        for k, v in seen["student_after_copy"].items()
        if k.startswith("decision.")
    }
    teacher_head = {
        k.removeprefix("shared.decision."): v
        for k, v in seen["teacher_before_copy"].items()
        if k.startswith("shared.decision.")
    }
    assert _same(head, teacher_head)
    # the student's RGB model was not copied (only the head is)
    student_rgb = {
        k.removeprefix("rgb."): v
        for k, v in seen["student_after_copy"].items()
        if k.startswith("rgb.")
    }
    assert _same(student_rgb, seen["student_rgb_before_copy"])
    # after its phase the student's weights differ from those it started the phase with, and the
    # teacher stayed frozen while the student learned from it
    last = ck.read_checkpoint(tmp_path / "run" / "last.pt")
    trained = {k: v for k, v in last["model"].items()}
    for part in ("rgb.encoder.fc.weight", "decision.layers.0.weight"):
        assert not torch.equal(trained[part], seen["student_after_copy"][part]), part
    assert _same(dict(last["teacher"]), seen["teacher_before_copy"])
    assert last["phase"] == 2 and [r["round"] for r in last["metrics"]["history"]] == [1]


def test_a_fit_of_family_aml_runs_evaluates_and_resumes(tmp_path, capsys):
    ds = tmp_path / "ds"
    case = fx.write_case(ds, "D-solo", trials=1, frames=6)
    preset = _aml_preset(tmp_path / "tiny.toml", rounds=2)
    cfg = train.fit_config(case, tmp_path / "run", preset, epochs=2, family="aml", resume=True)
    out = dispatch.fit(cfg)
    assert [r["epoch"] for r in out["history"]] == [1, 2] and len(out["teacher_history"]) == 2
    assert (
        dispatch.checkpoint_family(tmp_path / "run" / "best.pt") == "aml"
    )  # `mmcd-model eval` → evaluate.run
    metrics = evaluate.run(
        evaluate.EvalConfig(ckpt=str(tmp_path / "run" / "best.pt"), data=str(case / "test"))
    )
    # the student is an RGB-only, one-vehicle model: PS is the RGB feature it would send
    assert metrics["ps_bytes"] == {"rgb": 4 * fx.TINY_MODEL["rgb_feature_dim"]}
    assert metrics["model_config"]["use_lidar"] is False
    resolved = json.loads((tmp_path / "run" / schema.RESOLVED_CONFIG).read_text())
    assert resolved["aml"]["epochs_per_phase"] == [1, 1]
    stamp = (tmp_path / "run" / "last.pt").stat().st_mtime_ns
    capsys.readouterr()
    dispatch.fit(cfg)  # every phase done: nothing is trained again
    assert "AML round" not in capsys.readouterr().out
    assert (tmp_path / "run" / "last.pt").stat().st_mtime_ns == stamp
    with pytest.raises(UserError, match="different aml"):
        dispatch.fit(
            train.fit_config(
                case,
                tmp_path / "run",
                _aml_preset(tmp_path / "t3.toml", rounds=1),
                epochs=2,
                family="aml",
                resume=True,
            )
        )
    # `--set aml.rounds=1` reaches the same setting, FitConfig.aml, which the run compares
    over = train.fit_config(
        case, tmp_path / "run", preset, epochs=2, family="aml", resume=True,
        preset_set=("aml.rounds=1",),
    )  # fmt: skip
    assert over.aml.rounds == 1 and over.train.family == over.family == "aml"
    with pytest.raises(UserError, match="different aml"):
        dispatch.fit(over)


def test_aml_needs_the_d_solo_case_and_a_sane_aml_table(tmp_path):
    case = fx.write_case(tmp_path / "ds", "C-solo", trials=1, frames=3)
    with pytest.raises(UserError, match="D-solo"):
        dispatch.fit(
            train.fit_config(
                case, tmp_path / "run", _aml_preset(tmp_path / "tiny.toml"), family="aml"
            )
        )
    with pytest.raises(UserError, match="family 'aml' has its own training procedure"):
        train.run(
            train.fit_config(
                case, tmp_path / "run2", _aml_preset(tmp_path / "tiny.toml"), family="aml"
            )
        )
    bad = fx.tiny_preset(tmp_path / "bad.toml")
    bad.write_text(bad.read_text() + "\n[aml]\nrounds = 0\n")
    d = fx.write_case(tmp_path / "ds", "D-solo", trials=1, frames=3)
    with pytest.raises(UserError, match=r"bad \[aml\] table"):
        dispatch.fit(train.fit_config(d, tmp_path / "run3", bad, family="aml"))
    assert (
        aml.phase_epochs(8, 2) == [4, 4]
        and aml.phase_epochs(5, 2) == [3, 2]
        and aml.phase_epochs(1, 3) == [1]
    )
