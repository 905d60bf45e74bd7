"""`mmcd-model fit`: train a teacher / plain model with BCE, or an RGB student by distillation.

Paper §III-C and §IV-A: Adam, lr 1e-3, batch 32, 200 epochs (preset `paper`). The case folder
decides the modalities (`ModelConfig.for_case` on the case's test modalities: what the model has
when deployed); Case D trains the RGB student from a frozen teacher whose logits for the train
samples are computed once (mmcd_model.training.trainer). One process or
`torchrun --nproc_per_node N -m cli.model fit ...`.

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
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from mmcd_data import pins, schema, writer_lock
from mmcd_data.atomic import write_json
from mmcd_data.errors import UserError
from mmcd_model.data import augment, loader
from mmcd_model.data import cache as decoded_cache
from mmcd_model.data.case_folder import (
    case_root,
    check_collaboration,
    check_modalities,
    open_split,
    read_case,
)
from mmcd_model.nets import auxiliary
from mmcd_model.nets import batch_keys as BK
from mmcd_model.nets import checkpoint as ck
from mmcd_model.nets.config import ModelConfig, modalities_of
from mmcd_model.nets.model import build_model
from mmcd_model.nets.resnet import load_torchvision_weights
from mmcd_model.training import distributed, runlog, train_order, validation
from mmcd_model.training.presets import load_preset
from mmcd_model.training.trainer import Trainer, teacher_features, teacher_logits, validation_row

ABLATIONS = {"no_self_attention": {"self_attention": False}, "concat": {"aggregator": "concat"}}
# The model families (docs/model.md "Model families"): `mmcd` is trained here; the others by
# their own procedure, which mmcd_model.families.dispatch dispatches to.
FAMILIES = ("mmcd", "aml", "stg")
# Settings that change the run's result: a resumed run must have the same ones.
RESUME_KEYS = (
    "data",
    "teacher",
    "ablation",
    "rgb_weights",
    "seed",
    "batch_size",
    "lr",
    "rgb_lr_scale",
    "lr_schedule",
    "warmup",
    "grad_clip",
    "chunks",
    "frame_stride",
    "kd_temperature",
    "kd_alpha",
    "brake_weight",
    "val_trials",
    "val_seed",
    "val_pin",
    "augment",
    "aux",
    "model",
    "family",
)
# [train] keys a preset may set (FitConfig fields of the same name; the KD ones come from [kd],
# the AML baseline's from [aml]).
TRAIN_KEYS = (
    "epochs",
    "batch_size",
    "lr",
    "rgb_lr_scale",
    "lr_schedule",
    "warmup",
    "grad_clip",
    "workers",
    "chunks",
    "frame_stride",
    "brake_weight",
    "val_trials",
    "val_seed",
    "val_pin",
    "augment",
    "aux",
    "family",
)
# [train.per_case.X]: settings for case folder X only (e.g. the teacher's epochs), over [train]
PER_CASE = "per_case"
SCHEDULES = ("constant", "cosine")
BALANCED = (
    "balanced",
    "balanced_per_scenario",
)  # brake_weight settings counted on the training samples
VALIDATION_FILE = "validation.json"


@dataclass(frozen=True)
class FitConfig:
    data: str  # a case folder, DATASET/cases/X
    out: str
    preset: str = "cpu"
    teacher: str | None = None  # a teacher's best.pt: train a student by distillation (Case D)
    resume: bool = False
    ablation: str | None = None  # "no_self_attention" or "concat" (paper Tables IV, V)
    rgb_weights: str | None = None  # a torchvision resnet18 state dict file for the RGB trunk
    seed: int = 0
    device: str = "auto"
    epochs: int = 200
    batch_size: int = 32
    lr: float = 1e-3
    # The RGB model's (encoder and aggregator) rate is lr × this; 1 = one rate for all, as the paper.
    rgb_lr_scale: float = 1.0
    lr_schedule: str = "constant"  # or "cosine": warm-up then half-cosine (mmcd_model.training.train_order.learning_rate)
    warmup: float = 0.0  # fraction of all steps spent warming up (cosine)
    grad_clip: float = 0.0  # clip the gradient's global norm to this; 0 = off
    workers: int = 0  # eval loader workers (training reads the memory-mapped cache in-process)
    chunks: int = 1  # forward / backward chunks per rank and step (gradient accumulation)
    frame_stride: int = 1
    val_trials: int = 0  # train trials per scenario held out for validation; 0 = none
    val_seed: int = 0
    val_pin: str | None = None  # a validation pin file to reuse (mmcd_model.training.validation)
    augment: dict = field(default_factory=dict)  # mmcd_model.data.augment.Augment fields; {} = none
    cache: str | None = None  # decoded-cache folder; default OUT/cache
    kd_temperature: float = 3.0
    kd_alpha: float = 0.5
    # Weight of brake frames in the loss: a number; "balanced" = drive frames / brake frames of
    # the training samples; "balanced_per_scenario" = that ratio within each scenario, for the
    # brake frames of that scenario. The paper's plain BCE is 1.0 (preset `paper`).
    brake_weight: float | str = 1.0
    model: dict = field(default_factory=dict)  # ModelConfig sizes from the preset
    # Training-only heads (mmcd_model.nets.auxiliary.AuxWeights fields: cell, state, distill); {} = none
    aux: dict = field(default_factory=dict)
    family: str = (
        "mmcd"  # FAMILIES: which model and training procedure (mmcd_model.families.dispatch)
    )
    aml: dict = field(
        default_factory=dict
    )  # the AML baseline's rounds and weights (mmcd_model.families.aml.AMLSettings)

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise UserError(f"family must be one of {', '.join(FAMILIES)}, not {self.family!r}")
        if self.ablation is not None and self.ablation not in ABLATIONS:
            raise UserError(
                f"ablation must be one of {', '.join(ABLATIONS)}, not {self.ablation!r}"
            )
        if (
            min(self.epochs, self.batch_size, self.frame_stride, self.chunks) < 1
            or min(self.workers, self.val_trials) < 0
        ):
            raise UserError(
                "epochs, batch size, frame stride and chunks must be ≥ 1, workers and val_trials ≥ 0"
            )
        if self.lr_schedule not in SCHEDULES:
            raise UserError(
                f"lr_schedule must be one of {', '.join(SCHEDULES)}, not {self.lr_schedule!r}"
            )
        if not 0.0 <= self.warmup < 1.0 or self.grad_clip < 0 or self.rgb_lr_scale <= 0:
            raise UserError("warmup must be in [0, 1), grad_clip ≥ 0 and rgb_lr_scale > 0")
        try:
            augment.Augment(**self.augment)
        except TypeError as e:
            raise UserError(f"bad augment table ({e})") from None
        try:
            auxiliary.AuxWeights(**self.aux)
        except TypeError as e:
            raise UserError(f"bad aux table ({e})") from None
        if self.brake_weight not in BALANCED and not (
            isinstance(self.brake_weight, (int, float)) and self.brake_weight > 0
        ):
            raise UserError(
                f"brake_weight must be a positive number, {' or '.join(map(repr, BALANCED))}, "
                f"not {self.brake_weight!r}"
            )


def fit_config(
    data: str,
    out: str,
    preset: str = "cpu",
    epochs: int | None = None,
    workers: int | None = None,
    **options,
) -> FitConfig:
    """A FitConfig from a preset plus the command line (which wins where it is given)."""
    p = load_preset(preset)
    t, kd = dict(p["train"]), p["kd"]
    t |= per_case_settings(t.pop(PER_CASE, {}), data, preset)
    if unknown := sorted(set(t) - set(TRAIN_KEYS)):
        raise UserError(
            f"preset {preset}: unknown [train] keys {', '.join(unknown)} (known: {', '.join(TRAIN_KEYS)})"
        )
    settings = {k: t[k] for k in TRAIN_KEYS if k in t}
    if "temperature" in kd:
        settings["kd_temperature"] = kd["temperature"]
    if "alpha" in kd:
        settings["kd_alpha"] = kd["alpha"]
    if p["aml"]:
        settings["aml"] = p["aml"]
    if epochs is not None:
        settings["epochs"] = epochs
    if workers is not None:
        settings["workers"] = workers
    settings.update(options)
    return FitConfig(data=str(data), out=str(out), preset=str(preset), model=p["model"], **settings)


def per_case_settings(per_case: dict, data: str, preset: str) -> dict:
    """The [train.per_case.X] settings of the preset for the case folder `data` holds (X = its
    folder name: `C`, `C-solo`, ...); they replace the [train] values for that case only."""
    if not per_case:
        return {}
    if not isinstance(per_case, dict) or not all(isinstance(v, dict) for v in per_case.values()):
        raise UserError(
            f"preset {preset}: [train.{PER_CASE}] must hold one table per case folder, e.g. [train.{PER_CASE}.C]"
        )
    known = {c.folder for c in schema.ALL_CASES}
    if unknown := sorted(set(per_case) - known):
        raise UserError(
            f"preset {preset}: [train.{PER_CASE}] names unknown case folders {', '.join(unknown)}"
        )
    return dict(per_case.get(read_case(case_root(Path(data))[0]).folder, {}))


def model_config(cfg: FitConfig, case: schema.Case) -> ModelConfig:
    sizes = dict(cfg.model)
    for name in ("keypoints", "lidar_roi"):
        if name in sizes:
            sizes[name] = tuple(sizes[name])
    sizes.update(ABLATIONS.get(cfg.ablation, {}))
    try:
        return ModelConfig.for_case(case, "test", **sizes)
    except TypeError as e:
        raise UserError(f"preset {cfg.preset}: bad [model] table ({e})") from None


# --- the teacher -------------------------------------------------------------------------------
def load_teacher(
    path: Path, student: ModelConfig, device: torch.device
) -> tuple[torch.nn.Module, ModelConfig]:
    """The frozen teacher. Its input sizes may differ from the student's: its logits are computed
    once on its own decoded cache of the same train samples (mmcd_model.training.trainer.teacher_logits)."""
    model, ckpt = ck.load_checkpoint(path)
    tcfg = ck.model_config_of(ckpt, path)
    if not tcfg.use_lidar:
        raise UserError(
            f"{path}: a teacher must use LiDAR (train it on case C); this one uses RGB only"
        )
    for name in ("collaborative", "max_agents"):
        if getattr(tcfg, name) != getattr(student, name):
            raise UserError(
                f"{path}: teacher {name} = {getattr(tcfg, name)} but the student has "
                f"{getattr(student, name)}; a student learns from a teacher of its own setting"
            )
    model.to(device).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model, tcfg


# --- the run -----------------------------------------------------------------------------------
def run(cfg: FitConfig) -> dict:
    """Train; returns the metrics history (per epoch)."""
    if cfg.family != "mmcd":
        raise UserError(
            f"{cfg.out}: family {cfg.family!r} has its own training procedure: mmcd_model.families.dispatch.fit"
        )
    return run_as_writer(cfg, _run)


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


def _run(cfg: FitConfig, ranks: distributed.Ranks) -> dict:
    out = Path(cfg.out)
    split = open_split(cfg.data, "train")
    case = split.case
    mcfg = model_config(cfg, case)
    if case.name == "D" and cfg.teacher is None:
        raise UserError(
            f"{cfg.data}: case D trains the RGB student by distillation: pass --teacher runs/teacher/best.pt"
        )
    if cfg.teacher is not None and case.name != "D":
        raise UserError(
            f"{cfg.data}: --teacher distils into an RGB student on case D; this folder is case {case.folder}"
        )
    teacher, tcfg = (None, None)
    if cfg.teacher is not None:
        teacher, tcfg = load_teacher(Path(cfg.teacher), mcfg, ranks.device)
    needed = modalities_of(mcfg) | (modalities_of(tcfg) if tcfg else frozenset())
    check_modalities(split, needed, exact=True)
    check_collaboration(split, mcfg.collaborative)
    aux = active_aux(cfg, mcfg)
    cache_root = Path(cfg.cache) if cfg.cache else out / "cache"
    # Training caches always carry the auxiliary targets (a few bytes a sample, whether or not this
    # run's heads read them), so a KD student's teacher cache of the same shards is the very cache
    # the teacher's own fit built (mmcd_model.data.cache.open_or_build finds it by its digest).
    cached = decoded_cache.open_or_build(
        split, loader.spec_for(mcfg, cfg.frame_stride, targets=True), cache_root
    )
    if aux.targets and not cached.arrays[BK.TARGET_AVAILABLE].any():
        raise UserError(
            f"{split.folder}: no sample has the hazard ground truth (hazard_actor in meta.json) that the "
            "auxiliary targets come from; set the preset's [train] aux cell and state to 0"
        )
    held_out = hold_out_validation(cfg, cached, out, ranks)
    val_rows = np.array([i for i, t in enumerate(cached.trials) if t in held_out], dtype=np.int64)
    val_rows = val_rows[
        loader.on_stride(cached.frames[val_rows], cfg.frame_stride)
    ]  # the same frames every epoch
    train_rows = np.array(
        [i for i, t in enumerate(cached.trials) if t not in held_out], dtype=np.int64
    )
    plan = train_order.make_plan(
        train_rows,
        cached.frames[train_rows],
        cfg.frame_stride,
        cfg.batch_size,
        ranks.world_size,
        cfg.chunks,
        cfg.seed,
    )

    torch.manual_seed(cfg.seed)  # the same initial weights on every rank and every rerun
    model = build_model(mcfg)
    if cfg.rgb_weights:
        if model.rgb is None:
            raise UserError(
                f"{cfg.rgb_weights}: --rgb-weights needs a model that uses RGB (case {case.folder} does not)"
            )
        if mcfg.rgb_trunk != "resnet18":
            raise UserError(
                f"{cfg.rgb_weights}: --rgb-weights loads a resnet18; this model's rgb_trunk is {mcfg.rgb_trunk!r}"
            )
        load_torchvision_weights(model.rgb.encoder.trunk, cfg.rgb_weights)
    heads = None
    if aux.active:
        teacher_dim = tcfg.lidar_feature_dim if (aux.distill and tcfg is not None) else 0
        heads = auxiliary.AuxiliaryHeads(
            mcfg.trunk_shape.channels, mcfg.rgb_feature_dim, teacher_dim
        )
    model.to(ranks.device)
    if heads is not None:
        heads.to(ranks.device)
    optimizer = make_optimizer(model, cfg.lr, cfg.rgb_lr_scale, heads)
    history, start_epoch, step = _resume_or_start(cfg, out, model, optimizer, mcfg, heads)
    weight = resolve_brake_weight(
        cfg.brake_weight,
        cached.brake[train_rows],
        [cached.scenarios[i] for i in train_rows],
        Path(cfg.data),
    )
    soft = features = None
    if teacher is not None:
        teacher_cache = decoded_cache.open_or_build(
            split, loader.spec_for(tcfg, targets=True), cache_root
        )
        if teacher_cache.keys != cached.keys:
            raise UserError(
                f"{split.folder}: the teacher's and the student's caches list different samples"
            )
        soft = teacher_logits(teacher, tcfg, Path(cfg.teacher), teacher_cache, ranks.device)
        if aux.distill:
            features = teacher_features(
                teacher, tcfg, Path(cfg.teacher), teacher_cache, ranks.device
            )
    trained = model if heads is None else auxiliary.TrainingModel(model, heads, aux)
    trainer = Trainer(
        cfg,
        mcfg,
        distributed.wrap(trained, ranks),
        optimizer,
        plan,
        cached,
        ranks,
        augment.Augment(**cfg.augment),
        soft,
        step,
        weight,
        aux,
        features,
    )
    if ranks.main:
        write_json(
            out / schema.RESOLVED_CONFIG,
            resolved(cfg, mcfg, case, plan)
            | {"brake_weight": weight}
            | {"aux_active": asdict(aux)},
        )
    for epoch in range(start_epoch, cfg.epochs):
        row = trainer.epoch(epoch)
        if ranks.main:
            row |= validation_row(model, cached, val_rows, mcfg, ranks.device, weight)
            history.append(row)
            _save_epoch(cfg, out, model, optimizer, mcfg, case, plan, history, trainer.step, heads)
            val = (
                f"  val ADR {row['val_adr']:.3f} IR {row['val_ir']:.3f}"
                if "val_score" in row
                else ""
            )
            print(
                f"epoch {row['epoch']}/{cfg.epochs}  loss {row['loss']:.4f}  ADR {row['adr']:.3f}  "
                f"IR {row['ir']:.3f}{val}  lr {row['lr']:.2e}  {row['samples_per_s']:.1f} samples/s",
                flush=True,
            )
        else:
            history.append(row)
        distributed.barrier(ranks)
    return {"history": history, "out": str(out)}


def hold_out_validation(
    cfg: FitConfig, cached, out: Path, ranks: distributed.Ranks
) -> frozenset[str]:
    """The held-out validation trials (none when val_trials = 0); the pin goes to OUT/validation.json."""
    if cfg.val_trials == 0:
        return frozenset()
    flags = validation.trial_flags(cached.trials, cached.scenarios, cached.brake)
    pin = validation.resolve(flags, cfg.val_trials, cfg.val_seed, cfg.val_pin)
    if ranks.main:
        pins.write(out / VALIDATION_FILE, pin)
    return validation.held_out(pin)


def make_optimizer(
    model: torch.nn.Module, lr: float, rgb_lr_scale: float, heads: torch.nn.Module | None = None
) -> torch.optim.Adam:
    """Adam over the model (and the training-only heads, at lr). With rgb_lr_scale ≠ 1 in two
    parameter groups, the RGB model's at lr × rgb_lr_scale and the rest at lr; each group keeps
    its `lr_scale`, which the schedule multiplies (mmcd_model.training.trainer)."""
    extra = list(heads.parameters()) if heads is not None else []
    if rgb_lr_scale == 1.0 or model.rgb is None:
        return torch.optim.Adam(
            list(model.parameters()) + extra, lr=lr
        )  # one group, as runs before the option had
    rgb = {id(p) for p in model.rgb.parameters()}
    groups = [
        {"params": [p for p in model.parameters() if id(p) in rgb], "lr_scale": rgb_lr_scale},
        {"params": [p for p in model.parameters() if id(p) not in rgb] + extra, "lr_scale": 1.0},
    ]
    return torch.optim.Adam([g for g in groups if g["params"]], lr=lr)


def active_aux(cfg: FitConfig, mcfg: ModelConfig) -> auxiliary.AuxWeights:
    """The preset's auxiliary weights, less the terms this run cannot have: every head reads the
    RGB model (a LiDAR-only model has none), and the distillation needs a teacher."""
    aux = auxiliary.AuxWeights(**cfg.aux)
    if not mcfg.use_rgb:
        return auxiliary.AuxWeights()
    if cfg.teacher is None:
        return auxiliary.AuxWeights(aux.cell, aux.state, 0.0)
    return aux


def parse_brake_weight(text: str) -> float | str:
    """'balanced', 'balanced_per_scenario' or a number, as the command line gives it."""
    if text in BALANCED:
        return text
    try:
        return float(text)
    except ValueError:
        raise UserError(
            f"--brake-weight must be a number, {' or '.join(map(repr, BALANCED))}, not {text!r}"
        ) from None


def resolve_brake_weight(
    setting: float | str, labels: np.ndarray, scenarios: Sequence[str], data: Path
) -> float | dict[str, float]:
    """A number as given; "balanced" = drive frames / brake frames among the samples the model
    learns from (`labels`, with their `scenarios`: the train split without its validation
    trials; never the test split); "balanced_per_scenario" = {scenario: that ratio within it}."""
    if setting not in BALANCED:
        return float(setting)
    labels = np.asarray(labels) > 0.5
    if setting == "balanced":
        return _drive_per_brake(
            labels,
            f"{data}: brake_weight = 'balanced' needs brake frames among the training samples",
        )
    scenarios = np.asarray(scenarios)
    return {
        str(name): _drive_per_brake(
            labels[scenarios == name],
            f"{data}: brake_weight = 'balanced_per_scenario' "
            f"needs brake frames of every scenario among the training samples; {name}",
        )
        for name in sorted(set(scenarios.tolist()))
    }


def _drive_per_brake(brake: np.ndarray, context: str) -> float:
    n = int(brake.sum())
    if n == 0:
        raise UserError(f"{context} has none")
    return (len(brake) - n) / n


def resolved(
    cfg: FitConfig, mcfg: ModelConfig, case: schema.Case, plan: train_order.TrainPlan
) -> dict:
    return {
        "fit": asdict(cfg),
        "case": case.folder,
        "model_config": mcfg.to_dict(),
        "steps_per_epoch": plan.steps,
        "train_samples": plan.n_samples,
        "slots": plan.slots,
    }


def _resume_or_start(
    cfg: FitConfig,
    out: Path,
    model,
    optimizer,
    mcfg: ModelConfig,
    heads: torch.nn.Module | None = None,
) -> tuple[list, int, int]:
    last = out / "last.pt"
    if not cfg.resume:
        if last.exists():
            raise UserError(
                f"{last}: the output folder already holds a run; pass --resume to continue it or use another --out"
            )
        return [], 0, 0
    if not last.exists():
        return [], 0, 0  # nothing to resume yet: a fresh start, so a rerun command is idempotent
    ckpt = ck.read_checkpoint(last)
    saved = ckpt["config"].get("fit", {})
    now = asdict(cfg)
    # A scheduled rate depends on the total step count: such a run cannot be extended by epochs.
    keys = RESUME_KEYS + (("epochs",) if cfg.lr_schedule != "constant" else ())
    defaults = {
        f.name: f.default for f in fields(FitConfig)
    }  # a key added since the run had its default
    differ = [k for k in keys if saved.get(k, defaults.get(k)) != now.get(k)]
    if differ:
        raise UserError(
            f"{last}: was trained with different {', '.join(differ)}; resume with the same settings"
        )
    if ck.model_config_of(ckpt, last) != mcfg:
        raise UserError(f"{last}: checkpoint model shape differs from this run's model config")
    ck.load_weights(model, ckpt["model"], last)
    if heads is not None:
        ck.load_weights(heads, ckpt.get("heads", {}), last)
    optimizer.load_state_dict(ckpt["optimizer"])
    ck.restore_rng(ckpt["rng"])
    return list(ckpt["metrics"]["history"]), int(ckpt["epoch"]), int(ckpt["step"])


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


def _save_epoch(
    cfg,
    out: Path,
    model,
    optimizer,
    mcfg,
    case,
    plan,
    history: list[dict],
    step: int,
    heads: torch.nn.Module | None = None,
) -> None:
    best, selection = best_epoch(history)
    is_best = history[-1]["epoch"] == best
    ckpt = {
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "step": step,
        "epoch": history[-1]["epoch"],
        "config": resolved(cfg, mcfg, case, plan),
        "model_config": mcfg.to_dict(),
        "metrics": {"history": history, "best_epoch": best, "selection": selection},
        "rng": ck.rng_state(),
    }
    if heads is not None:
        ckpt["heads"] = heads.state_dict()
    ck.save_checkpoint(out / "last.pt", ckpt)
    if is_best:
        # best.pt is what eval, stress and a KD student read: the model's weights without the
        # optimiser and RNG states and the heads, which only --resume needs (from last.pt).
        ck.save_checkpoint(out / "best.pt", {k: v for k, v in ckpt.items() if k not in RESUME_ONLY})
    runlog.write_csv(out / "log.csv", history)
    runlog.write_plots(out, history)
