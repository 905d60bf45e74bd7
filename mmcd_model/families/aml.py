"""The AML baseline (Shen et al., ICML 2023, "Auxiliary Modality Learning with Generalized
Curriculum Distillation"): one vehicle, RGB + LiDAR in training, RGB alone at test.

The student is the RGB-only, single-vehicle model of Case A-solo (`build_model`, so `eval`, `stress`
and PS read its checkpoint like any other). The teacher is the student plus an auxiliary LiDAR
branch: a twin of the student (`shared`: RGB model and decision head) and our LiDAR model, whose
feature is projected onto the RGB feature's width and added to it before the shared head, so the
head takes the same input in both networks. Each round:

1. reset: the teacher's shared part ← the student's weights (the LiDAR branch is kept);
2. the teacher trains on the task (the BCE of `mmcd-model fit`, through `trainer.Trainer`);
3. copy: the student's decision head ← the teacher's;
4. the student trains on the task plus β · MSE(f_S, f_T), f_S its head's input and f_T the frozen
   teacher's (RGB + projected LiDAR), computed once per round in eval mode on the clean samples,
   as MMCD's KD computes its teacher's logits once.

The fit's `epochs` is each network's budget: a round gives epochs / rounds to the teacher, then
as many to the student, so the student trains as long as Case A-solo and the teacher as long
as the student; each phase has its own optimiser and learning-rate schedule. The student's
epochs take the data order of epochs 0 … epochs − 1 of a plain fit. `best.pt` is the student
epoch with the best validation score (the last student epoch without validation trials). What
is simplified against the paper is in docs/model.md, "Baselines: AML".

Resume is per phase: `last.pt` is written after each phase (student, teacher, the student's
training-only heads, RNG state); a run stopped inside a phase repeats that phase.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_model.data.batch import model_view
from mmcd_model.data.case_folder import check_collaboration, check_modalities, open_split
from mmcd_model.nets import auxiliary
from mmcd_model.nets import batch_keys as BK
from mmcd_model.nets import checkpoint as ck
from mmcd_model.nets.config import ModelConfig, modalities_of
from mmcd_model.nets.kd import bce_loss
from mmcd_model.nets.lidar import KeypointFusion, LiDARModel, PointEncoder
from mmcd_model.nets.model import MMCDModel, build_model
from mmcd_model.training import distributed, prepare, runlog, train
from mmcd_model.training.config import AMLSettings
from mmcd_model.training.run_config import RUN
from mmcd_model.training.trainer import Trainer, brake_weights, predict, validation_row

TEACHER_LOG = "teacher_log.csv"
# fit settings an AML run must resume with, beyond MMCD's: the phases depend on epochs and rounds
RESUME_KEYS = (*train.RESUME_KEYS, "aml", "epochs")


def phase_epochs(epochs: int, rounds: int) -> list[int]:
    """Each round's epochs per phase: `epochs` split over the rounds, the first ones taking the
    remainder; fewer rounds than asked when there are fewer epochs than rounds (each phase needs
    one epoch)."""
    rounds = min(rounds, epochs)
    return [epochs // rounds + (r < epochs % rounds) for r in range(rounds)]


# --- the two networks ----------------------------------------------------------------------------
class AMLTeacher(nn.Module):
    """The student's twin (`shared`) plus the auxiliary LiDAR branch: forward(batch) → logits
    (B,)."""

    def __init__(
        self, shared: MMCDModel, lidar: LiDARModel, lidar_dim: int, feature_dim: int
    ) -> None:
        super().__init__()
        if shared.lidar is not None or shared.rgb is None:
            raise ValueError("the teacher's shared part is the RGB-only student's twin")
        self.shared, self.lidar = shared, lidar
        self.project = nn.Linear(lidar_dim, feature_dim)  # f_lidar → the head's input width

    @property
    def rgb(
        self,
    ) -> nn.Module:  # train.make_optimizer puts it in its own group when rgb_lr_scale ≠ 1
        return self.shared.rgb

    def fused(self, batch: dict) -> torch.Tensor:
        """f_T = f_rgb + W f_lidar (B, C): the head's input."""
        f_rgb = self.shared.forward_parts(batch)[1]["rgb"]  # (B, C)
        f_lidar = self.lidar(
            batch[BK.LIDAR], batch[BK.LIDAR_MASK], batch[BK.LIDAR_TO_EGO]
        )  # (B, D)
        return f_rgb + self.project(f_lidar)

    def forward(self, batch: dict) -> torch.Tensor:
        return self.shared.decision(self.fused(batch))  # (B,)


def build_teacher(student_cfg: ModelConfig) -> AMLTeacher:
    lidar = LiDARModel(
        PointEncoder(
            student_cfg.lidar_feature_dim, student_cfg.keypoints, student_cfg.lidar_neighbors
        ),
        KeypointFusion(student_cfg.lidar_feature_dim, student_cfg.lidar_neighbors),
    )
    return AMLTeacher(
        build_model(student_cfg), lidar, student_cfg.lidar_feature_dim, student_cfg.rgb_feature_dim
    )


def reset_teacher(teacher: AMLTeacher, student: MMCDModel) -> None:
    """Step 1 of a round: the teacher's shared part takes the student's weights."""
    teacher.shared.load_state_dict(student.state_dict())


def copy_head(teacher: AMLTeacher, student: MMCDModel) -> None:
    """Step 3 of a round: the student's decision head takes the teacher's."""
    student.decision.load_state_dict(teacher.shared.decision.state_dict())


class StudentTraining(nn.Module):
    """The student with its training-only heads and the feature-matching term, as one module for
    one optimiser and one DDP wrapper: forward(batch, targets, f_T) → (logits, loss terms)."""

    def __init__(
        self,
        student: MMCDModel,
        heads: auxiliary.AuxiliaryHeads | None,
        aux: auxiliary.AuxWeights,
        match_weight: float,
    ) -> None:
        super().__init__()
        self.student, self.heads, self.aux, self.match_weight = student, heads, aux, match_weight

    def forward(self, batch: dict, targets: dict, teacher_feature: torch.Tensor):
        logits, parts = self.student.forward_parts(batch)
        terms = (
            auxiliary.aux_losses(self.heads, self.aux, parts, batch, targets, None)
            if self.heads is not None
            else {}
        )
        terms["match"] = self.match_weight * F.mse_loss(
            parts["rgb"], teacher_feature.to(parts["rgb"].dtype)
        )
        return logits, terms


@dataclass
class StudentTrainer(Trainer):
    """`Trainer` whose loss is the task's BCE plus the student's terms (StudentTraining)."""

    match_targets: torch.Tensor | None = None  # (N, C) the frozen teacher's f_T per cache row

    def loss(self, batch: dict, rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        targets = {k: batch[k] for k in BK.TARGET_KEYS if k in batch}
        feature = self.match_targets[torch.from_numpy(rows)].to(self.ranks.device)
        logits, terms = self.model(model_view(batch, self.mcfg), targets, feature)
        weight = brake_weights(self.brake_weight, batch[BK.SCENARIO])
        return bce_loss(logits, batch[BK.BRAKE], weight) + sum(terms.values()), logits


def teacher_targets(
    teacher: AMLTeacher, tcfg: ModelConfig, cache, device: torch.device
) -> torch.Tensor:
    """f_T of every cache row, (N, C): eval mode, clean samples."""
    return predict(
        teacher, cache, np.arange(len(cache)), tcfg, device, forward=lambda t, view: t.fused(view)
    )


# --- the run -------------------------------------------------------------------------------------
def run(cfg: train.FitConfig) -> dict:
    """Train the AML student; returns its per-epoch history and the teacher's."""
    if cfg.family != "aml":
        raise UserError(
            f"{cfg.out}: mmcd_model.families.aml trains family 'aml', not {cfg.family!r}"
        )
    return train.run_as_writer(cfg, _run)


def _run(cfg: train.FitConfig, ranks: distributed.Ranks) -> dict:
    out = Path(cfg.out)
    settings = cfg.aml  # the preset's [aml] table
    split = open_split(Path(cfg.data), "train")
    case = split.case
    if case.name != "D" or not case.solo or cfg.teacher is not None:
        raise UserError(
            f"{cfg.data}: AML trains one vehicle on RGB + LiDAR and tests it on RGB: "
            "the case folder is D-solo (`mmcd-data split --case D --solo`) and takes no --teacher; "
            f"this is {case.folder}"
        )
    scfg = train.model_config(
        cfg, case
    )  # the student: RGB, one vehicle (the case's test modalities)
    tcfg = replace(scfg, use_lidar=True)  # the teacher's input: RGB + LiDAR
    check_modalities(split, modalities_of(tcfg), exact=True)
    check_collaboration(split, False)
    data = prepare.train_data(cfg, split, tcfg, ranks)
    cached, val_rows, plan, weight = data.cached, data.val_rows, data.plan, data.brake_weight
    aux, aux_off = prepare.usable_aux(cfg, scfg, cached.arrays, split.folder, ranks.main)

    torch.manual_seed(cfg.seed)  # the student starts as Case A-solo's model of the same seed
    student = build_model(scfg).to(ranks.device)
    teacher = build_teacher(scfg).to(ranks.device)
    heads = (
        auxiliary.AuxiliaryHeads(
            scfg.trunk_shape.channels, scfg.rgb_feature_dim, lidar=aux.lidar_targets
        ).to(ranks.device)
        if aux.active
        else None
    )
    rounds = phase_epochs(cfg.train.epochs, settings.rounds)
    state = _resume_or_start(cfg, out, student, teacher, heads, scfg)
    meta = resolved(cfg, scfg, tcfg, case, plan, settings, rounds) | {"brake_weight": weight}
    meta |= {"aux_off": aux_off} if aux_off else {}  # only when some are: configs stay as they were
    if ranks.main:
        train.write_validation_pin(out, data.validation_pin)
        RUN.write(out, meta)
    phases = [(r, who) for r in range(len(rounds)) for who in ("teacher", "student")]
    for index in range(state["phase"], len(phases)):
        r, who = phases[index]
        phase_cfg = replace(cfg, train=replace(cfg.train, epochs=rounds[r]))
        first = sum(
            rounds[:r]
        )  # this phase's epochs take the data order of epochs first … first + n − 1
        if who == "teacher":
            reset_teacher(teacher, student)
            optimizer = prepare.make_optimizer(teacher, cfg.train.lr, cfg.train.rgb_lr_scale)
            trainer = prepare.trainer_for(phase_cfg, tcfg, teacher, optimizer, data, ranks)
        else:
            copy_head(teacher, student)
            targets = teacher_targets(teacher, tcfg, cached, ranks.device)
            optimizer = prepare.make_optimizer(student, cfg.train.lr, cfg.train.rgb_lr_scale, heads)
            trained = StudentTraining(student, heads, aux, settings.match_weight)
            trainer = prepare.trainer_for(
                phase_cfg, scfg, trained, optimizer, data, ranks, StudentTrainer,
                match_targets=targets,
            )  # fmt: skip
        trainer.first_epoch = first
        for epoch in range(first, first + rounds[r]):
            row = trainer.epoch(epoch) | {"round": r + 1}
            if who == "teacher":
                state["teacher_history"].append(row)
            else:
                if ranks.main:
                    row |= validation_row(student, cached, val_rows, scfg, ranks.device, weight)
                state["history"].append(row)
                if ranks.main:
                    _save_student_epoch(out, student, scfg, meta, state, trainer.step)
            if ranks.main:
                print(
                    f"AML round {r + 1}/{len(rounds)} {who} epoch {epoch + 1 - first}/{rounds[r]}  "
                    f"loss {row['loss']:.4f}  ADR {row['adr']:.3f}  IR {row['ir']:.3f}",
                    flush=True,
                )
        state["phase"] = index + 1
        if ranks.main:
            _save_last(out, student, teacher, heads, scfg, meta, state, trainer.step)
        distributed.barrier(ranks)
    return {
        "history": state["history"],
        "teacher_history": state["teacher_history"],
        "out": str(out),
    }


def resolved(
    cfg,
    scfg: ModelConfig,
    tcfg: ModelConfig,
    case: schema.Case,
    plan,
    settings: AMLSettings,
    rounds: list[int],
) -> dict:
    return train.resolved(cfg, scfg, case, plan) | {
        "aml": {
            "settings": asdict(settings),
            "rounds": len(rounds),
            "epochs_per_phase": rounds,
            "teacher_input": tcfg.to_dict(),
        }
    }


def _save_student_epoch(
    out: Path, student, scfg: ModelConfig, meta: dict, state: dict, step: int
) -> None:
    history = state["history"]
    best, selection = train.best_epoch(history)
    if history[-1]["epoch"] == best:
        ck.save_checkpoint(
            out / "best.pt",
            {
                "model": student.state_dict(),
                "step": step,
                "epoch": best,
                "config": meta,
                "model_config": scfg.to_dict(),
                "metrics": {"history": history, "best_epoch": best, "selection": selection},
            },
        )
    runlog.write_csv(out / "log.csv", history)
    runlog.write_plots(out, history)


def _save_last(
    out: Path, student, teacher, heads, scfg: ModelConfig, meta: dict, state: dict, step: int
) -> None:
    history = state["history"]
    best, selection = train.best_epoch(history) if history else (0, "no student epoch yet")
    ckpt = {
        "model": student.state_dict(),
        "teacher": teacher.state_dict(),
        "step": step,
        "epoch": history[-1]["epoch"] if history else 0,
        "phase": state["phase"],
        "config": meta,
        "model_config": scfg.to_dict(),
        "rng": ck.rng_state(),
        "metrics": {
            "history": history,
            "teacher_history": state["teacher_history"],
            "best_epoch": best,
            "selection": selection,
        },
    }
    if heads is not None:
        ckpt["heads"] = heads.state_dict()
    ck.save_checkpoint(out / "last.pt", ckpt)
    runlog.write_csv(out / TEACHER_LOG, state["teacher_history"])


def _resume_or_start(
    cfg: train.FitConfig, out: Path, student, teacher, heads, scfg: ModelConfig
) -> dict:
    fresh = {"phase": 0, "history": [], "teacher_history": []}
    last = out / "last.pt"
    if not cfg.resume:
        if last.exists():
            raise UserError(
                f"{last}: the output folder already holds a run; "
                "pass --resume to continue it or use another --out"
            )
        return fresh
    if not last.exists():
        return fresh
    ckpt = ck.read_checkpoint(last)
    if "teacher" not in ckpt:
        raise UserError(f"{last}: not an AML run (no teacher in the checkpoint); use another --out")
    prepare.check_resumable(last, ckpt["config"].get("fit", {}), cfg, RESUME_KEYS)
    if ck.model_config_of(ckpt, last) != scfg:
        raise UserError(f"{last}: checkpoint model shape differs from this run's model config")
    ck.load_weights(student, ckpt["model"], last)
    ck.load_weights(teacher, ckpt["teacher"], last)
    if heads is not None:
        ck.load_weights(heads, ckpt.get("heads", {}), last)
    ck.restore_rng(ckpt["rng"])
    metrics = ckpt["metrics"]
    return {
        "phase": int(ckpt["phase"]),
        "history": list(metrics["history"]),
        "teacher_history": list(metrics["teacher_history"]),
    }
