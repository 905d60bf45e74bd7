"""Everything a fit needs before its first step, built from its FitConfig: `prepare(cfg) -> Run`.

In the manner of torchvision's reference scripts, a run is set up in one place and trained in
another (mmcd_model.training.train.train): the benches and the AML baseline build on the same
pieces instead of copying them. Nothing here writes the run's own files: `train` writes the
validation pin and the resolved config as it starts, then the checkpoints and the log. (The
decoded cache and the teacher's logits are built here, under `--cache`, default OUT/cache.)

Order matters for reproducibility: the decoded cache and the teacher come first, then
`torch.manual_seed(cfg.seed)` and the model, so the initial weights are a function of the seed
alone; `--resume` then restores the weights, the optimiser and the RNG states from `last.pt`.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_model.data import cache as decoded_cache
from mmcd_model.data import loader
from mmcd_model.data.cache import DecodedCache
from mmcd_model.data.case_folder import CaseSplit, check_collaboration, check_modalities, open_split
from mmcd_model.nets import auxiliary
from mmcd_model.nets import checkpoint as ck
from mmcd_model.nets.config import ModelConfig, modalities_of
from mmcd_model.nets.model import build_model
from mmcd_model.nets.resnet import load_torchvision_weights
from mmcd_model.training import distributed, train_order, validation
from mmcd_model.training.config import (
    BALANCED,
    RESUME_KEYS,
    FitConfig,
    fit_record,
    model_config,
    saved_setting,
)
from mmcd_model.training.trainer import Trainer, teacher_features, teacher_logits


@dataclass(frozen=True)
class TrainData:
    """The train split as a run reads it: the decoded cache, the held-out validation trials, the
    rows trained on and scored, the data order and the brake weight counted on the train rows."""

    split: CaseSplit
    cached: DecodedCache
    validation_pin: dict | None  # None: no validation trials (val_trials = 0)
    val_rows: np.ndarray  # scored after every epoch, the same frames each time
    train_rows: np.ndarray
    plan: train_order.TrainPlan
    brake_weight: float | dict[str, float]


@dataclass
class Run:
    """A prepared MMCD fit: what `train` steps through, epoch by epoch."""

    cfg: FitConfig
    ranks: distributed.Ranks
    case: schema.Case
    mcfg: ModelConfig
    data: TrainData
    model: torch.nn.Module
    heads: torch.nn.Module | None  # the training-only auxiliary heads, if any
    optimizer: torch.optim.Optimizer
    trainer: Trainer  # its aux: the heads' weights this run can have (active_aux)
    history: list[dict]  # per epoch; a resumed run's earlier epochs included
    start_epoch: int
    # heads the preset asks for that this split has no targets for → why (usable_aux)
    aux_off: dict[str, str] = field(default_factory=dict)

    @property
    def out(self) -> Path:
        return Path(self.cfg.out)


def prepare(
    cfg: FitConfig, ranks: distributed.Ranks | None = None, exclude: frozenset[str] = frozenset()
) -> Run:
    """Open the case, build (or reuse) the decoded cache, load the teacher, build the model, its
    heads and optimiser, and resume from `last.pt` when asked; `ranks` default to one process.
    `exclude`: train trials the run neither trains on nor validates on (the outer fold of a
    nested cross-validation, bench/kfold.py --nested)."""
    ranks = ranks or distributed.start(cfg.device)
    split = open_split(cfg.data, "train")
    case = split.case
    mcfg = model_config(cfg, case)
    if case.name == "D" and cfg.teacher is None:
        raise UserError(
            f"{cfg.data}: case D trains the RGB student by distillation: "
            "pass --teacher runs/teacher/best.pt"
        )
    if cfg.teacher is not None and case.name != "D":
        raise UserError(
            f"{cfg.data}: --teacher distils into an RGB student on case D; "
            f"this folder is case {case.folder}"
        )
    teacher, tcfg = (None, None)
    if cfg.teacher is not None:
        teacher, tcfg = load_teacher(Path(cfg.teacher), mcfg, ranks.device)
    needed = modalities_of(mcfg) | (modalities_of(tcfg) if tcfg else frozenset())
    check_modalities(split, needed, exact=True)
    check_collaboration(split, mcfg.collaborative)
    data = train_data(cfg, split, mcfg, ranks, exclude)
    aux, aux_off = usable_aux(cfg, mcfg, data.cached.arrays, split.folder, ranks.main)

    torch.manual_seed(cfg.seed)  # the same initial weights on every rank and every rerun
    model = build_model(mcfg)
    if cfg.rgb_weights:
        _load_rgb_weights(cfg, model, mcfg, case)
    heads = None
    if aux.active:
        teacher_dim = tcfg.lidar_feature_dim if (aux.distill and tcfg is not None) else 0
        heads = auxiliary.AuxiliaryHeads(
            mcfg.trunk_shape.channels, mcfg.rgb_feature_dim, teacher_dim, aux.lidar_targets
        )
    model.to(ranks.device)
    if heads is not None:
        heads.to(ranks.device)
    optimizer = make_optimizer(model, cfg.train.lr, cfg.train.rgb_lr_scale, heads)
    history, start_epoch, step = resume_or_start(cfg, model, optimizer, mcfg, heads)
    soft = features = None
    if teacher is not None:
        teacher_cache = decoded_cache.open_or_build(
            split, loader.spec_for(tcfg, targets=True), decoded_cache.cache_root(cfg.cache, cfg.out)
        )
        if teacher_cache.keys != data.cached.keys:
            raise UserError(
                f"{split.folder}: the teacher's and the student's caches list different samples"
            )
        soft = teacher_logits(teacher, tcfg, Path(cfg.teacher), teacher_cache, ranks.device)
        if aux.distill:
            features = teacher_features(
                teacher, tcfg, Path(cfg.teacher), teacher_cache, ranks.device
            )
    trained = model if heads is None else auxiliary.TrainingModel(model, heads, aux)
    trainer = trainer_for(
        cfg, mcfg, trained, optimizer, data, ranks,
        teacher_logits=soft, step=step, aux=aux, teacher_features=features,
    )  # fmt: skip
    return Run(
        cfg, ranks, case, mcfg, data, model, heads, optimizer, trainer, history, start_epoch,
        aux_off,
    )  # fmt: skip


def trainer_for(
    cfg: FitConfig, mcfg: ModelConfig, trained, optimizer, data: TrainData, ranks,
    cls: type[Trainer] = Trainer, **fields,
) -> Trainer:  # fmt: skip
    """A Trainer (or a subclass, `cls`) of `trained` over the run's data and its order, with the
    run's [train] and [kd] settings and the brake weight; `fields` are the Trainer's other
    fields."""
    return cls(
        cfg.train, mcfg, distributed.wrap(trained, ranks), optimizer, data.plan, data.cached,
        ranks, kd=cfg.kd, brake_weight=data.brake_weight, **fields,
    )  # fmt: skip


def train_data(
    cfg: FitConfig,
    split: CaseSplit,
    mcfg: ModelConfig,
    ranks: distributed.Ranks,
    exclude: frozenset[str] = frozenset(),
) -> TrainData:
    """The decoded cache of the train split for `mcfg` and the rows of it a run trains on and
    scores. Training caches always carry the auxiliary targets (a few bytes a sample, whether or
    not the run's heads read them), so a KD student's teacher cache of the same shards is the
    very cache the teacher's own fit built (mmcd_model.data.cache.open_or_build finds it by its
    digest)."""
    cached = decoded_cache.open_or_build(
        split,
        loader.spec_for(mcfg, cfg.train.frame_stride, targets=True),
        decoded_cache.cache_root(cfg.cache, cfg.out),
    )
    pin = validation_pin(cfg, cached)
    held_out = validation.held_out(pin) if pin is not None else frozenset()
    if both := sorted(held_out & exclude):
        raise UserError(f"{cfg.out}: trials both validated on and excluded: {', '.join(both)}")
    val_rows = np.array([i for i, t in enumerate(cached.trials) if t in held_out], dtype=np.int64)
    val_rows = val_rows[loader.on_stride(cached.frames[val_rows], cfg.train.frame_stride)]
    unused = held_out | exclude
    train_rows = np.array(
        [i for i, t in enumerate(cached.trials) if t not in unused], dtype=np.int64
    )
    plan = train_order.make_plan(
        train_rows,
        cached.frames[train_rows],
        cfg.train.frame_stride,
        cfg.train.batch_size,
        ranks.world_size,
        cfg.train.chunks,
        cfg.seed,
    )
    weight = resolve_brake_weight(
        cfg.train.brake_weight,
        cached.brake[train_rows],
        [cached.scenarios[i] for i in train_rows],
        Path(cfg.data),
        say=ranks.main,
    )
    return TrainData(split, cached, pin, val_rows, train_rows, plan, weight)


def validation_pin(cfg: FitConfig, cached: DecodedCache) -> dict | None:
    """The held-out validation trials' pin (mmcd_model.training.validation); None when
    val_trials = 0."""
    if cfg.train.val_trials == 0:
        return None
    flags = validation.trial_flags(cached.trials, cached.scenarios, cached.brake)
    return validation.resolve(flags, cfg.train.val_trials, cfg.train.val_seed, cfg.train.val_pin)


def load_teacher(
    path: Path, student: ModelConfig, device: torch.device
) -> tuple[torch.nn.Module, ModelConfig]:
    """The frozen teacher. Its input sizes may differ from the student's: its logits are
    computed once on its own decoded cache of the same train samples
    (mmcd_model.training.trainer.teacher_logits)."""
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


def _load_rgb_weights(cfg: FitConfig, model, mcfg: ModelConfig, case: schema.Case) -> None:
    if model.rgb is None:
        raise UserError(
            f"{cfg.rgb_weights}: --rgb-weights needs a model that uses RGB "
            f"(case {case.folder} does not)"
        )
    if mcfg.rgb_trunk != "resnet18":
        raise UserError(
            f"{cfg.rgb_weights}: --rgb-weights loads a resnet18; "
            f"this model's rgb_trunk is {mcfg.rgb_trunk!r}"
        )
    load_torchvision_weights(model.rgb.encoder.trunk, cfg.rgb_weights)


def make_optimizer(
    model: torch.nn.Module, lr: float, rgb_lr_scale: float, heads: torch.nn.Module | None = None
) -> torch.optim.Adam:
    """Adam over the model (and the training-only heads, at lr). With rgb_lr_scale ≠ 1 in two
    parameter groups, the RGB model's at lr × rgb_lr_scale and the rest at lr; each group keeps
    its `lr_scale`, which the schedule multiplies (mmcd_model.training.trainer)."""
    extra = list(heads.parameters()) if heads is not None else []
    if rgb_lr_scale == 1.0 or model.rgb is None:
        # one group, as runs before the option had
        return torch.optim.Adam(list(model.parameters()) + extra, lr=lr)
    rgb = {id(p) for p in model.rgb.parameters()}
    groups = [
        {"params": [p for p in model.parameters() if id(p) in rgb], "lr_scale": rgb_lr_scale},
        {"params": [p for p in model.parameters() if id(p) not in rgb] + extra, "lr_scale": 1.0},
    ]
    return torch.optim.Adam([g for g in groups if g["params"]], lr=lr)


def active_aux(cfg: FitConfig, mcfg: ModelConfig) -> auxiliary.AuxWeights:
    """The preset's auxiliary weights, less the terms this run cannot have: every head reads the
    RGB model (a LiDAR-only model has none), and the distillation needs a teacher."""
    aux = cfg.train.aux
    if not mcfg.use_rgb:
        return auxiliary.AuxWeights()
    if cfg.teacher is None:
        return replace(aux, distill=0.0)
    return aux


def usable_aux(
    cfg: FitConfig, mcfg: ModelConfig, arrays: dict, folder, say: bool
) -> tuple[auxiliary.AuxWeights, dict[str, str]]:
    """`active_aux` less the heads whose ground truth the split lacks, and why each is off; said
    once on stderr when `say` (rank 0), so a default preset trains on any dataset and the user
    knows which heads it trained without. `train` records the reasons in config.json."""
    aux, off = auxiliary.usable_weights(active_aux(cfg, mcfg), arrays, folder)
    if say:
        for reason in sorted(set(off.values())):
            heads = ", ".join(n for n, r in off.items() if r == reason)
            print(f"fit: auxiliary heads {heads} off: {reason}", file=sys.stderr, flush=True)
    return aux, off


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
    setting: float | str,
    labels: np.ndarray,
    scenarios: Sequence[str],
    data: Path,
    say: bool = False,
) -> float | dict[str, float]:
    """A number as given; "balanced" = drive frames / brake frames among the samples the model
    learns from (`labels`, with their `scenarios`: the train split without its validation
    trials; never the test split); "balanced_per_scenario" = {scenario: that ratio within it}.

    A scenario whose training samples hold no brake frame has no brake frame to weigh: its
    weight is 1 (said on stderr when `say`), so a small dataset of one's own, where a scenario's
    few training trials happen not to brake, trains with the default preset. Training samples
    without any brake frame at all are an error: there is no decision to learn."""
    if setting not in BALANCED:
        return float(setting)
    labels = np.asarray(labels) > 0.5
    if setting == "balanced" or not labels.any():
        return _drive_per_brake(
            labels,
            f"{data}: brake_weight = {setting!r} needs brake frames, and the training samples "
            "have none",
        )
    scenarios = np.asarray(scenarios)
    names = sorted(set(scenarios.tolist()))
    without = [name for name in names if not labels[scenarios == name].any()]
    if say and without:
        print(
            f"fit: brake_weight = 'balanced_per_scenario': no brake frame among the training "
            f"samples of {', '.join(without)}; weight 1 there",
            file=sys.stderr,
            flush=True,
        )
    return {
        str(name): 1.0 if name in without else _drive_per_brake(labels[scenarios == name], "")
        for name in names
    }


def _drive_per_brake(brake: np.ndarray, context: str) -> float:
    n = int(brake.sum())
    if n == 0:
        raise UserError(context)
    return (len(brake) - n) / n


def check_resumable(last: Path, saved: dict, cfg: FitConfig, keys: Sequence[str]) -> None:
    """A resumed run must have the settings `keys` it was trained with (`saved`: the FitConfig its
    checkpoint holds, as `fit_record` saves it); a key added since the run has its default."""
    now = fit_record(cfg)
    differ = [k for k in keys if saved_setting(saved, k) != now.get(k)]
    if differ:
        raise UserError(
            f"{last}: was trained with different {', '.join(differ)}; resume with the same settings"
        )


def resume_or_start(
    cfg: FitConfig,
    model,
    optimizer,
    mcfg: ModelConfig,
    heads: torch.nn.Module | None = None,
) -> tuple[list, int, int]:
    """(history, first epoch, step): a fresh start, or the state of `last.pt` with --resume."""
    last = Path(cfg.out) / "last.pt"
    if not cfg.resume:
        if last.exists():
            raise UserError(
                f"{last}: the output folder already holds a run; "
                "pass --resume to continue it or use another --out"
            )
        return [], 0, 0
    if not last.exists():
        return [], 0, 0  # nothing to resume yet: a fresh start, so a rerun command is idempotent
    ckpt = ck.read_checkpoint(last)
    # A scheduled rate depends on the total step count: such a run cannot be extended by epochs.
    keys = RESUME_KEYS + (("epochs",) if cfg.train.lr_schedule != "constant" else ())
    check_resumable(last, ckpt["config"].get("fit", {}), cfg, keys)
    if ck.model_config_of(ckpt, last) != mcfg:
        raise UserError(f"{last}: checkpoint model shape differs from this run's model config")
    ck.load_weights(model, ckpt["model"], last)
    if heads is not None:
        ck.load_weights(heads, ckpt.get("heads", {}), last)
    optimizer.load_state_dict(ckpt["optimizer"])
    ck.restore_rng(ckpt["rng"])
    return list(ckpt["metrics"]["history"]), int(ckpt["epoch"]), int(ckpt["step"])
