"""`mmcd-model eval`: metrics.json per scenario, PS measured on the real message, case checks."""

from __future__ import annotations

import json

import pytest
import torch
from support import model_fixtures as fx

from cli.errors import UserError
from mmcd_model.data import loader
from mmcd_model.data.case_folder import open_split
from mmcd_model.evaluation import evaluate
from mmcd_model.evaluation.metrics import metrics_by_scenario
from mmcd_model.nets import checkpoint as ck

# One intra-op thread (tests/conftest.py): on a shared 2-core runner more threads spin.
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def runs(module_tmp_path):
    root = module_tmp_path
    cases = {
        name: fx.write_case(root, name, scenarios=("overtaking", "red_light", "left_turn"))
        for name in ("C", "D")
    }
    preset = fx.tiny_preset(root / "tiny.toml", epochs=1)
    fx.fit_teacher_and_student(root, cases["C"], cases["D"], preset)
    return root, cases


def test_metrics_json_matches_a_direct_computation(runs, capsys):
    root, cases = runs
    result = evaluate.run(
        evaluate.EvalConfig(
            ckpt=str(root / "teacher" / "best.pt"),
            data=str(cases["C"] / "test"),
            batch_size=5,
            workers=2,
        )
    )
    saved = json.loads((root / "teacher" / evaluate.METRICS_FILE).read_text())
    assert saved["case"] == "C" and saved["trained_on"] == "C"
    assert (
        saved["n_frames"] == 36 and saved["n_brake_frames"] == 12
    )  # 3 scenarios × 2 trials × 6 frames
    assert set(saved["scenarios"]) == {"overtaking", "red_light", "left_turn"}
    assert all(m["n"] == 12 and m["n_brake"] == 4 for m in saved["scenarios"].values())
    assert saved["samples_per_s"] > 0 and saved["peak_rss_mib"] > 0
    # the same numbers from a direct forward pass over the same frames
    model, _ = ck.load_checkpoint(root / "teacher" / "best.pt")
    model.eval()
    split = open_split(cases["C"] / "test")
    logits, targets, scenarios = [], [], []
    with torch.no_grad():
        for batch in loader.eval_batches(
            split.shards, loader.spec_for(model_cfg(model, root / "teacher")), 7, 0
        ):
            logits.append(model(batch))
            targets.append(batch["brake"])
            scenarios += batch["scenario"]
    direct = metrics_by_scenario(torch.cat(logits), torch.cat(targets), scenarios)
    for name, m in saved["scenarios"].items():
        assert m["ir"] == pytest.approx(direct[name]["ir"])
    assert saved["overall"]["ir"] == pytest.approx(direct["all"]["ir"])
    # PS: one collaborator's message, float32: RGB feature, LiDAR keypoints × (features + xyz)
    tiny = fx.TINY_MODEL
    assert saved["ps_bytes"] == {
        "rgb": 4 * tiny["rgb_feature_dim"],
        "lidar": 4 * tiny["keypoints"][-1] * (tiny["lidar_feature_dim"] + 3),
    }
    assert saved["ps_source"] == "agent 1"
    out = capsys.readouterr().out
    assert "overtaking" in out and "red_light" in out and "overall" in out and "KiB" in out
    assert result["overall"]["n"] == 36


def model_cfg(model, folder):
    return ck.model_config_of(ck.read_checkpoint(folder / "best.pt"), folder)


def test_student_on_its_test_split(runs):
    root, cases = runs
    result = evaluate.run(
        evaluate.EvalConfig(
            ckpt=str(root / "student" / "best.pt"),
            data=str(cases["D"] / "test"),
            out=str(root / "student-eval.json"),
        )
    )
    assert result["ps_bytes"] == {"rgb": 4 * fx.TINY_MODEL["rgb_feature_dim"]}
    assert json.loads((root / "student-eval.json").read_text())["case"] == "D"


def test_wrong_case_is_a_clear_error(runs):
    root, cases = runs
    with pytest.raises(UserError, match=r"D/test: the model needs lidar .* wrong case"):
        evaluate.run(
            evaluate.EvalConfig(
                ckpt=str(root / "teacher" / "best.pt"), data=str(cases["D"] / "test")
            )
        )
    with pytest.raises(
        UserError, match=r"C/test: case C test holds lidar\+rgb but the model uses rgb"
    ):
        evaluate.run(
            evaluate.EvalConfig(
                ckpt=str(root / "student" / "best.pt"), data=str(cases["C"] / "test")
            )
        )
    with pytest.raises(UserError, match="missing.pt: no such checkpoint"):
        evaluate.run(
            evaluate.EvalConfig(ckpt=str(root / "missing.pt"), data=str(cases["C"] / "test"))
        )
