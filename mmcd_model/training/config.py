"""The typed settings of one `mmcd-model fit` run: a preset (mmcd_model.training.presets) plus the
command line, resolved into a `FitConfig`, and from it and the case the `ModelConfig`.

Nested settings are dataclasses (`augment`: mmcd_model.data.augment.Augment, `aux`:
mmcd_model.nets.auxiliary.AuxWeights, `aml`: presets.AMLSettings); a caller may pass them as
tables (dicts), which become those dataclasses, so a run's settings have one shape wherever they
come from.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_data.io import object_store
from mmcd_model.data.augment import Augment
from mmcd_model.data.case_folder import case_root, read_case
from mmcd_model.nets.auxiliary import AuxWeights
from mmcd_model.nets.config import ModelConfig
from mmcd_model.training import presets
from mmcd_model.training.presets import AMLSettings, load_preset, sizes_of

ABLATIONS = {"no_self_attention": {"self_attention": False}, "concat": {"aggregator": "concat"}}
# The model families (docs/model.md "Model families"): `mmcd` is trained by
# mmcd_model.training.train; the others by their own procedure (mmcd_model.families.dispatch).
FAMILIES = ("mmcd", "aml", "stg")
# Settings that change the run's result: a resumed run must have the same ones.
RESUME_KEYS = (
    "data", "teacher", "ablation", "rgb_weights", "seed", "batch_size", "lr", "rgb_lr_scale",
    "lr_schedule", "warmup", "grad_clip", "chunks", "frame_stride", "kd_temperature", "kd_alpha",
    "kd_soft_on", "kd_weigh_soft", "brake_weight", "val_trials", "val_seed", "val_pin", "augment",
    "aux", "model", "family",
)  # fmt: skip
SCHEDULES = ("constant", "cosine")
# brake_weight settings counted on the training samples (mmcd_model.training.prepare)
BALANCED = ("balanced", "balanced_per_scenario")
# FitConfig fields held as dataclasses, and the dataclass of each: [train]'s nested tables and
# the [aml] table
NESTED = presets.NESTED | {"aml": AMLSettings}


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
    # The RGB model's (encoder and aggregator) rate is lr × this; 1 = one rate for all (paper).
    rgb_lr_scale: float = 1.0
    # or "cosine": warm-up then half-cosine (mmcd_model.training.train_order.learning_rate)
    lr_schedule: str = "constant"
    warmup: float = 0.0  # fraction of all steps spent warming up (cosine)
    grad_clip: float = 0.0  # clip the gradient's global norm to this; 0 = off
    workers: int = 0  # eval loader workers (training reads the memory-mapped cache in-process)
    chunks: int = 1  # forward / backward chunks per rank and step (gradient accumulation)
    frame_stride: int = 1
    val_trials: int = 0  # train trials per scenario held out for validation; 0 = none
    val_seed: int = 0
    val_pin: str | None = None  # a validation pin file to reuse (mmcd_model.training.validation)
    augment: Augment = field(default_factory=Augment)  # the default: no augmentation
    cache: str | None = None  # decoded-cache folder; default OUT/cache
    kd_temperature: float = 3.0
    kd_alpha: float = 0.5
    kd_soft_on: str = "all"  # mmcd_model.nets.kd.SOFT_ON
    kd_weigh_soft: bool = False  # mmcd_model.nets.kd.kd_loss
    # Weight of brake frames in the loss: a number; "balanced" = drive frames / brake frames of
    # the training samples; "balanced_per_scenario" = that ratio within each scenario, for the
    # brake frames of that scenario. The paper's plain BCE is 1.0 (preset `paper`).
    brake_weight: float | str = 1.0
    model: dict = field(default_factory=dict)  # ModelConfig sizes from the preset's [model]
    aux: AuxWeights = field(default_factory=AuxWeights)  # training-only heads; default none
    family: str = "mmcd"  # FAMILIES: the model and training procedure
    aml: AMLSettings = field(default_factory=AMLSettings)  # the AML baseline's rounds, weights
    # `fit --set KEY=VALUE` settings over the preset, as given: their values are in the fields
    # above (so --resume compares those); kept to say how the run was asked for
    preset_set: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name, cls in NESTED.items():
            value = getattr(self, name)
            if isinstance(value, Mapping):
                object.__setattr__(self, name, _nested(name, cls, value))
            elif not isinstance(value, cls):
                raise UserError(f"{name} must be a {cls.__name__} or a table, not {value!r}")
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
                "epochs, batch size, frame stride and chunks must be ≥ 1, "
                "workers and val_trials ≥ 0"
            )
        if self.lr_schedule not in SCHEDULES:
            raise UserError(
                f"lr_schedule must be one of {', '.join(SCHEDULES)}, not {self.lr_schedule!r}"
            )
        if not 0.0 <= self.warmup < 1.0 or self.grad_clip < 0 or self.rgb_lr_scale <= 0:
            raise UserError("warmup must be in [0, 1), grad_clip ≥ 0 and rgb_lr_scale > 0")
        if self.brake_weight not in BALANCED and not (
            isinstance(self.brake_weight, (int, float)) and self.brake_weight > 0
        ):
            raise UserError(
                f"brake_weight must be a positive number, {' or '.join(map(repr, BALANCED))}, "
                f"not {self.brake_weight!r}"
            )


def fit_record(cfg: FitConfig) -> dict:
    """The FitConfig as a run's config.json and checkpoints save it: `preset_set` only when
    given, so a run without `--set` saves what runs saved before the option."""
    record = asdict(cfg)
    if not cfg.preset_set:
        del record["preset_set"]
    return record


def _nested(name: str, cls, table: Mapping):
    try:
        return cls(**table)
    except (TypeError, ValueError) as e:
        raise UserError(f"bad {name} table ({e})") from None


def fit_config(
    data: str,
    out: str,
    preset: str = "cpu",
    epochs: int | None = None,
    workers: int | None = None,
    preset_set: tuple[str, ...] = (),
    **options,
) -> FitConfig:
    """A FitConfig from a preset, `preset_set` over it (`fit --set KEY=VALUE`, checked as the
    file is), plus the command line's options (which win where they are given)."""
    p = load_preset(preset, preset_set)
    settings = dict(p.train_for(_case_folder(data)) if p.per_case else p.train)
    settings |= {
        "kd_temperature": p.kd.temperature,
        "kd_alpha": p.kd.alpha,
        "kd_soft_on": p.kd.soft_on,
        "kd_weigh_soft": p.kd.weigh_soft,
        "aml": p.aml,
    }
    if epochs is not None:
        settings["epochs"] = epochs
    if workers is not None:
        settings["workers"] = workers
    settings.update(options)
    return FitConfig(
        data=str(data),
        out=str(out),
        preset=str(preset),
        model=dict(p.model),
        preset_set=tuple(preset_set),
        **settings,
    )


def _case_folder(data: str) -> str:
    """The case folder name (`C`, `C-solo`, ...) of the folder `data`, which the preset's
    [train.per_case.X] tables are chosen by; an s3:// case folder is read from its local copy
    (`Path` would make s3://b/p the local s3:/b/p)."""
    return read_case(case_root(object_store.readable_folder(data))[0]).folder


def model_config(cfg: FitConfig, case: schema.Case) -> ModelConfig:
    sizes = sizes_of(cfg.model) | ABLATIONS.get(cfg.ablation, {})
    try:
        return ModelConfig.for_case(case, "test", **sizes)
    except TypeError as e:
        raise UserError(f"preset {cfg.preset}: bad [model] table ({e})") from None


def saved_setting(saved: dict, key: str):
    """A setting as a run's checkpoint saved it, in the form asdict(FitConfig) has today: a key
    added since the run has its default, and a nested table of an earlier version (only the keys
    it set) gets the other fields' defaults."""
    field_of = {f.name: f for f in fields(FitConfig)}
    if key not in saved:
        f = field_of[key]
        value = f.default_factory() if callable(f.default_factory) else f.default
        return asdict(value) if key in NESTED else value
    value = saved[key]
    if key in NESTED and isinstance(value, Mapping):
        try:
            return asdict(NESTED[key](**value))
        except (TypeError, ValueError):
            return value  # not one this version can read: it differs
    return value
