"""`mmcd-model fit`: train a teacher / plain model with BCE, or an RGB student by distillation.

Paper §III-C and §IV-A: Adam, lr 1e-3, batch 32, 200 epochs (preset `paper`). The case folder
decides the modalities (`ModelConfig.for_case` on the case's test modalities: what the model has
when deployed); Case D trains the RGB student from a frozen teacher whose logits for the train
samples are computed once (mmcd_model.training.trainer). One process or
`torchrun --nproc_per_node N -m cli.model fit ...`.

A fit is `prepare(cfg) -> Run` (mmcd_model.training.prepare: the case, the decoded cache, the
teacher, the model and optimiser) and then `train(run)`, here; `run(cfg)` does both while holding
the run folder. The settings are a typed FitConfig (mmcd_model.training.config) from a preset
(mmcd_model.training.presets.fit_config).

The train split is decoded once into a cache (mmcd_model.data.cache; `--cache`, default
`OUT/cache`); `val_trials` train trials per scenario are held out of training
(mmcd_model.training.validation) and scored in eval mode after every epoch.

Outputs in `--out`: `last.pt` (every epoch, with the optimiser and RNG states), `best.pt` (the
weights of the epoch with the best validation score, or of the last epoch when
val_trials = 0), `validation.json`, `config.json`,
`log.csv`, `loss.png`, `adr.png`, `ir.png`. The test split is read by `mmcd-model eval` only.

`--resume` continues from `last.pt` exactly: the data order and the augmentation are functions of
(seed, epoch, step), the learning rate of the step, and the optimiser and RNG states are
restored, so an interrupted run ends with the same weights as an uninterrupted one (a run stopped
mid-epoch repeats that epoch from its start).
"""

from __future__ import annotations

import contextlib
from dataclasses import asdict
from pathlib import Path

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_data.io import writer_lock
from mmcd_data.split import pins
from mmcd_model.nets import checkpoint as ck
from mmcd_model.nets.config import ModelConfig
from mmcd_model.training import distributed, runlog, train_order
from mmcd_model.training.config import (
    ABLATIONS,
    FAMILIES,
    RESUME_KEYS,
    FitConfig,
    fit_record,
    model_config,
)
from mmcd_model.training.prepare import (
    Run,
    active_aux,
    load_teacher,
    make_optimizer,
    parse_brake_weight,
    prepare,
    resolve_brake_weight,
)
from mmcd_model.training.presets import fit_config
from mmcd_model.training.run_config import RUN
from mmcd_model.training.trainer import validation_row

# The fit API: what callers import from here (the settings and the set-up live in their modules)
__all__ = [
    "ABLATIONS",
    "FAMILIES",
    "RESUME_KEYS",
    "FitConfig",
    "Run",
    "active_aux",
    "best_epoch",
    "fit_config",
    "fit_record",
    "load_teacher",
    "make_optimizer",
    "model_config",
    "parse_brake_weight",
    "prepare",
    "resolve_brake_weight",
    "run",
    "run_as_writer",
    "train",
    "write_validation_pin",
]
VALIDATION_FILE = "validation.json"


def run(cfg: FitConfig) -> dict:
    """Prepare and train, holding the run folder; returns the metrics history (per epoch)."""
    if cfg.family != "mmcd":
        raise UserError(
            f"{cfg.out}: family {cfg.family!r} has its own training procedure: "
            "mmcd_model.families.dispatch.fit"
        )
    return run_as_writer(cfg, lambda cfg, ranks: train(prepare(cfg, ranks)))


def run_as_writer(cfg: FitConfig, body) -> dict:
    """`body(cfg, ranks)` on the started ranks, holding the run folder: one writer per run folder
    (docs/reliability.md §7), rank 0 writing for all ranks. Every family's fit runs through it."""
    ranks = distributed.start(cfg.device)
    try:
        with (
            writer_lock.held(cfg.out, "mmcd-model fit") if ranks.main else contextlib.nullcontext()
        ):
            return body(cfg, ranks)
    finally:
        distributed.stop(ranks)


def write_validation_pin(out: Path, pin: dict | None) -> None:
    """OUT/validation.json: which train trials a run held out (none: no file)."""
    if pin is not None:
        pins.write(out / VALIDATION_FILE, pin)


def train(run: Run) -> dict:
    """The epochs of a prepared run, from its first (or resumed) epoch to its epochs: after each,
    the validation score, `last.pt` (and `best.pt` when it is the best epoch so far), the log and
    its plots. Returns {"history": per-epoch rows, "out": the run folder}."""
    cfg, ranks, mcfg, data, out = run.cfg, run.ranks, run.mcfg, run.data, run.out
    if ranks.main:
        write_validation_pin(out, data.validation_pin)
        RUN.write(
            out,
            resolved(cfg, mcfg, run.case, data.plan)
            | {"brake_weight": data.brake_weight}
            | {"aux_active": asdict(run.trainer.aux)}
            # the heads switched off for want of targets, and why; only when some are, so a
            # run with every target keeps the config it had
            | ({"aux_off": run.aux_off} if run.aux_off else {}),
        )
    history = run.history
    for epoch in range(run.start_epoch, cfg.train.epochs):
        row = run.trainer.epoch(epoch)
        if ranks.main:
            row |= validation_row(
                run.model, data.cached, data.val_rows, mcfg, ranks.device, data.brake_weight
            )
            history.append(row)
            _save_epoch(run, history)
            val = (
                f"  val ADR {row['val_adr']:.3f} IR {row['val_ir']:.3f}"
                if "val_score" in row
                else ""
            )
            print(
                f"epoch {row['epoch']}/{cfg.train.epochs}  loss {row['loss']:.4f}  "
                f"ADR {row['adr']:.3f}  IR {row['ir']:.3f}{val}  lr {row['lr']:.2e}  "
                f"{row['samples_per_s']:.1f} samples/s",
                flush=True,
            )
        else:
            history.append(row)
        distributed.barrier(ranks)
    return {"history": history, "out": str(out)}


def resolved(
    cfg: FitConfig, mcfg: ModelConfig, case: schema.Case, plan: train_order.TrainPlan
) -> dict:
    return {
        "fit": fit_record(cfg),
        "case": case.folder,
        "model_config": mcfg.to_dict(),
        "steps_per_epoch": plan.steps,
        "train_samples": plan.n_samples,
        "slots": plan.slots,
    }


def best_epoch(history: list[dict]) -> tuple[int, str]:
    """(epoch, how chosen): the highest validation score (the earliest on a tie), else, without
    validation trials, the last epoch: the training loss of augmented batches says nothing of
    held-out trials, and a scheduled rate ends the run at its smallest step."""
    if all("val_score" in r for r in history):
        return max(history, key=lambda r: (r["val_score"], -r["epoch"]))[
            "epoch"
        ], "highest validation score (balanced accuracy), eval mode"
    return history[-1]["epoch"], "the last epoch (no validation trials)"


# Checkpoint keys last.pt has and best.pt leaves out: the optimiser and RNG states and the
# training-only heads (mmcd_model.nets.auxiliary), which only --resume needs.
RESUME_ONLY = ("optimizer", "rng", "heads")


def _save_epoch(run: Run, history: list[dict]) -> None:
    best, selection = best_epoch(history)
    is_best = history[-1]["epoch"] == best
    ckpt = {
        "model": run.model.state_dict(),
        "optimizer": run.optimizer.state_dict(),
        "step": run.trainer.step,
        "epoch": history[-1]["epoch"],
        "config": resolved(run.cfg, run.mcfg, run.case, run.data.plan),
        "model_config": run.mcfg.to_dict(),
        "metrics": {"history": history, "best_epoch": best, "selection": selection},
        "rng": ck.rng_state(),
    }
    if run.heads is not None:
        ckpt["heads"] = run.heads.state_dict()
    out = run.out
    ck.save_checkpoint(out / "last.pt", ckpt)
    if is_best:
        # best.pt is what eval, stress and a KD student read: the model's weights without the
        # optimiser and RNG states and the heads, which only --resume needs (from last.pt).
        ck.save_checkpoint(out / "best.pt", {k: v for k, v in ckpt.items() if k not in RESUME_ONLY})
    runlog.write_csv(out / "log.csv", history)
    runlog.write_plots(out, history)
