"""End to end: the collaborative machinery learns what only a collaborator can see.

A synthetic case C whose label shows only in cav1's camera and LiDAR (a red image and a close
LiDAR cluster when braking); the ego's own data always looks like driving. A collaborative
teacher must reach ADR and IR ≥ 0.9 on held-out trials (the test split, read by `eval` only);
the solo teacher, which sees the ego alone, cannot: its best is a constant answer. Independent of
the generator, this is the proof that fusion, masking, the cache, validation and checkpoint
choice work together.
"""

from __future__ import annotations

import pytest
from support import model_fixtures as fx

from mmcd_model.evaluation import evaluate
from mmcd_model.training import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SCENARIOS = ("overtaking", "left_turn")


def _fit_and_eval(root, name, preset):
    case = fx.write_case(
        root,
        name,
        scenarios=SCENARIOS,
        trials=4,
        frames=9,
        agents=("ego", "cav1"),
        per_shard=9,
        visible_to=("cav1",),
    )
    out = root / f"run-{name}"
    train.run(train.fit_config(str(case), str(out), str(preset)))
    return evaluate.run(
        evaluate.EvalConfig(
            ckpt=str(out / "best.pt"), data=str(case / "test"), out=str(out / "metrics.json")
        )
    )


def test_collaborative_teacher_learns_what_only_a_collaborator_sees(tmp_path):
    preset = fx.tiny_preset(
        tmp_path / "tiny.toml",
        epochs=6,
        batch_size=8,
        lr_schedule="cosine",
        warmup=0.1,
        grad_clip=5.0,
        brake_weight="balanced",
        val_trials=1,
    )
    collaborative = _fit_and_eval(tmp_path, "C", preset)["overall"]
    solo = _fit_and_eval(tmp_path, "C-solo", preset)["overall"]
    assert collaborative["n"] == 2 * 4 * 9 and collaborative["n_brake"] == 2 * 4 * 3
    assert collaborative["adr"] >= 0.9 and collaborative["ir"] >= 0.9, collaborative
    assert not (solo["adr"] >= 0.9 and solo["ir"] >= 0.9), solo
