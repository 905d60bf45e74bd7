"""The settings of one `mmcd-model fit` run as one tree of frozen dataclasses, and from it and
the case the run's `ModelConfig`.

`FitConfig` holds the run's own settings (data, out, seed, ...) and a preset's tables, each as
its dataclass: `train` (`[train]`, with its `augment` and `aux` tables), `kd`, `aml`, and
`model` (the ModelConfig sizes the preset sets). A preset (mmcd_model.training.presets) loads
straight into these dataclasses, their field types deciding what each key accepts;
`fit --set kd.alpha=0.25` reaches `FitConfig.kd.alpha`; the Trainer takes `train` and `kd`.

Every default is written once, as its field's default here: the command line reads them
(cli/defaults.py), and a preset leaves out what it does not change. A field whose value does not
change a run's result carries `ANY_ON_RESUME`; `--resume` compares all the others
(`RESUME_KEYS`). A run saves the tree as one flat table (`fit_record`, config.json's "fit"): the
`[train]` settings at its top, the `[kd]` ones prefixed `kd_`, the others under their names, the
layout every earlier run saved, so a run folder of any version resumes and evaluates.
"""

from __future__ import annotations

import copy
import functools
import typing
from collections.abc import Mapping
from dataclasses import MISSING, Field, asdict, dataclass, field, fields, is_dataclass

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_model.data.augment import Augment
from mmcd_model.nets.auxiliary import AuxWeights
from mmcd_model.nets.config import ModelConfig
from mmcd_model.nets.kd import SOFT_ON

ABLATIONS = {"no_self_attention": {"self_attention": False}, "concat": {"aggregator": "concat"}}
# The model families (docs/model.md "Model families"): `mmcd` is trained by
# mmcd_model.training.train; the others by their own procedure (mmcd_model.families.dispatch).
FAMILIES = ("mmcd", "aml", "stg")
SCHEDULES = ("constant", "cosine")
# brake_weight settings counted on the training samples (mmcd_model.training.prepare)
BALANCED = ("balanced", "balanced_per_scenario")
DEFAULT_PRESET = "cpu"  # `fit` and `reproduce` without --preset

# Field metadata. `RESUMED`: whether a resumed run must have the value it was trained with (True
# when absent). ANY_ON_RESUME marks a setting that does not change the run's result (where it is
# written, how fast it runs), which `--resume` may give another value.
RESUMED = "resumed"
ANY_ON_RESUME = {RESUMED: False}
# A table whose settings the saved record holds at its top level, each name with this prefix
SAVED_AT_TOP = "saved_at_top"


@dataclass(frozen=True)
class TrainSettings:
    """A preset's `[train]` table (with `[train.per_case.X]` over it for case folder X)."""

    # resumed with the same epochs only under a schedule, whose rate depends on the step count
    epochs: int = field(default=200, metadata=ANY_ON_RESUME)
    batch_size: int = 32
    lr: float = 1e-3
    # The RGB model's (encoder and aggregator) rate is lr × this; 1 = one rate for all (paper).
    rgb_lr_scale: float = 1.0
    # or "cosine": warm-up then half-cosine (mmcd_model.training.train_order.learning_rate)
    lr_schedule: str = "constant"
    warmup: float = 0.0  # fraction of all steps spent warming up (cosine)
    grad_clip: float = 0.0  # clip the gradient's global norm to this; 0 = off
    # eval loader workers (training reads the memory-mapped cache in-process)
    workers: int = field(default=0, metadata=ANY_ON_RESUME)
    chunks: int = 1  # forward / backward chunks per rank and step (gradient accumulation)
    frame_stride: int = 1
    # Weight of brake frames in the loss: a number; "balanced" = drive frames / brake frames of
    # the training samples; "balanced_per_scenario" = that ratio within each scenario, for the
    # brake frames of that scenario. The paper's plain BCE is 1.0 (preset `paper`).
    brake_weight: float | str = 1.0
    val_trials: int = 0  # train trials per scenario held out for validation; 0 = none
    val_seed: int = 0
    val_pin: str | None = None  # a validation pin file to reuse (mmcd_model.training.validation)
    augment: Augment = field(default_factory=Augment)  # the default: no augmentation
    aux: AuxWeights = field(default_factory=AuxWeights)  # training-only heads; default none
    family: str = "mmcd"  # FAMILIES: the model and training procedure

    def __post_init__(self) -> None:
        tables_to_dataclasses(self)
        if self.family not in FAMILIES:
            raise UserError(f"family must be one of {', '.join(FAMILIES)}, not {self.family!r}")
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


@dataclass(frozen=True)
class KDSettings:
    """A preset's `[kd]` table (paper §III-C: t = 3, α = 0.5, the soft term on every frame)."""

    temperature: float = 3.0
    alpha: float = 0.5  # weight of the soft (teacher) term; 1 − α on the hard label
    soft_on: str = "all"  # or "agree": only where the teacher's decision is the label's (nets.kd)
    weigh_soft: bool = False  # a brake frame's soft term weighted as its hard term (nets.kd)

    def __post_init__(self) -> None:
        if self.temperature <= 0 or not 0.0 <= self.alpha <= 1.0:
            raise UserError(f"temperature must be > 0 and alpha in [0, 1], got {self}")
        if self.soft_on not in SOFT_ON:
            raise UserError(f"soft_on must be one of {', '.join(SOFT_ON)}, got {self.soft_on!r}")


@dataclass(frozen=True)
class AMLSettings:
    """A preset's `[aml]` table (mmcd_model.families.aml)."""

    rounds: int = 2  # reset → teacher → copy → student, this many times
    match_weight: float = 1.0  # β of the student's feature-matching term

    def __post_init__(self) -> None:
        if self.rounds < 1 or self.match_weight < 0:
            raise UserError(f"rounds must be ≥ 1 and match_weight ≥ 0, got {self}")


@dataclass(frozen=True)
class FitConfig:
    data: str  # a case folder, DATASET/cases/X
    out: str = field(metadata=ANY_ON_RESUME)
    preset: str = field(default=DEFAULT_PRESET, metadata=ANY_ON_RESUME)
    teacher: str | None = None  # a teacher's best.pt: train a student by distillation (Case D)
    resume: bool = field(default=False, metadata=ANY_ON_RESUME)
    ablation: str | None = None  # "no_self_attention" or "concat" (paper Tables IV, V)
    rgb_weights: str | None = None  # a torchvision resnet18 state dict file for the RGB trunk
    seed: int = 0
    device: str = field(default="auto", metadata=ANY_ON_RESUME)
    # decoded-cache folder; default OUT/cache
    cache: str | None = field(default=None, metadata=ANY_ON_RESUME)
    train: TrainSettings = field(default_factory=TrainSettings, metadata={SAVED_AT_TOP: ""})
    kd: KDSettings = field(default_factory=KDSettings, metadata={SAVED_AT_TOP: "kd_"})
    # ModelConfig sizes the preset's [model] sets, as the file gives them (arrays as lists); the
    # case and ModelConfig's defaults decide the others (model_config)
    model: dict = field(default_factory=dict)
    # the AML baseline's rounds and weight; an AML run resumes with the same (families.aml)
    aml: AMLSettings = field(default_factory=AMLSettings, metadata=ANY_ON_RESUME)
    # `fit --set KEY=VALUE` settings over the preset, as given: their values are in the fields
    # above (so --resume compares those); kept to say how the run was asked for
    preset_set: tuple[str, ...] = field(default=(), metadata=ANY_ON_RESUME)

    def __post_init__(self) -> None:
        tables_to_dataclasses(self)
        if self.ablation is not None and self.ablation not in ABLATIONS:
            raise UserError(
                f"ablation must be one of {', '.join(ABLATIONS)}, not {self.ablation!r}"
            )

    @property
    def family(self) -> str:
        """The run's model family, `[train] family`: what mmcd_model.families.dispatch picks the
        model and the training procedure by."""
        return self.train.family


# --- the tree's tables --------------------------------------------------------------------------
@functools.cache
def field_types(cls: type) -> dict[str, object]:
    """The type of each field of the dataclass `cls`, resolved from its annotations."""
    return typing.get_type_hints(cls)


def nested_dataclasses(cls: type) -> dict[str, type]:
    """The fields of `cls` that hold a dataclass (a table of the preset), and its class."""
    return {
        name: t for name, t in field_types(cls).items() if isinstance(t, type) and is_dataclass(t)
    }


def tables_to_dataclasses(settings) -> None:
    """A nested setting given as a table (a caller's dict) becomes its dataclass, so a run's
    settings have one shape wherever they come from; anything else is refused."""
    for name, cls in nested_dataclasses(type(settings)).items():
        value = getattr(settings, name)
        if isinstance(value, Mapping):
            try:
                value = cls(**value)
            except (TypeError, ValueError) as e:
                raise UserError(f"bad {name} table ({e})") from None
            object.__setattr__(settings, name, value)  # frozen: set once, while it is built
        elif not isinstance(value, cls):
            raise UserError(f"{name} must be a {cls.__name__} or a table, not {value!r}")


# --- the saved record ---------------------------------------------------------------------------
@dataclass(frozen=True)
class SavedSetting:
    """One key of the saved record: which field of the tree it holds."""

    key: str
    path: tuple[str, ...]  # attribute names from the FitConfig down to the field
    spec: Field  # the field itself (its default, its metadata)
    table: type | None  # the dataclass the field holds, if it holds one

    @property
    def resumed(self) -> bool:
        """Whether `--resume` needs the value the run was trained with."""
        return self.spec.metadata.get(RESUMED, True)

    def value(self, cfg: FitConfig):
        for name in self.path:
            cfg = getattr(cfg, name)
        return asdict(cfg) if is_dataclass(cfg) else copy.deepcopy(cfg)

    def default(self):
        f = self.spec
        value = f.default_factory() if f.default_factory is not MISSING else f.default
        return asdict(value) if self.table is not None else value


def _saved_settings() -> tuple[SavedSetting, ...]:
    def saved(key: str, path: tuple[str, ...], f: Field, owner: type) -> SavedSetting:
        return SavedSetting(key, path, f, nested_dataclasses(owner).get(f.name))

    out = []
    for f in fields(FitConfig):
        if SAVED_AT_TOP in f.metadata:
            table, prefix = field_types(FitConfig)[f.name], f.metadata[SAVED_AT_TOP]
            out += [saved(prefix + g.name, (f.name, g.name), g, table) for g in fields(table)]
        else:
            out.append(saved(f.name, (f.name,), f, FitConfig))
    return tuple(out)


SAVED = {s.key: s for s in _saved_settings()}
# The saved settings a resumed run must have as it was trained with (the others: ANY_ON_RESUME).
RESUME_KEYS = tuple(key for key, s in SAVED.items() if s.resumed)


def fit_record(cfg: FitConfig) -> dict:
    """The FitConfig as a run's config.json and checkpoints save it (the flat layout above):
    `preset_set` only when given, so a run without `--set` saves what runs saved before it."""
    record = {key: s.value(cfg) for key, s in SAVED.items()}
    if not cfg.preset_set:
        del record["preset_set"]
    return record


def saved_setting(saved: dict, key: str):
    """A setting as a run's saved record holds it, in the form `fit_record` gives today: a key
    added since the run has its default, and a table of an earlier version (only the keys it
    set) gets the other fields' defaults."""
    setting = SAVED[key]
    if key not in saved:
        return setting.default()
    value = saved[key]
    if setting.table is not None and isinstance(value, Mapping):
        try:
            return asdict(setting.table(**value))
        except (TypeError, ValueError, UserError):
            return value  # not one this version can read: it differs
    return value


# --- the model ----------------------------------------------------------------------------------
def sizes_of(model: Mapping[str, object]) -> dict[str, object]:
    """A preset's [model] sizes as ModelConfig takes them: arrays as tuples."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in model.items()}


def model_config(cfg: FitConfig, case: schema.Case) -> ModelConfig:
    sizes = sizes_of(cfg.model) | ABLATIONS.get(cfg.ablation, {})
    try:
        return ModelConfig.for_case(case, "test", **sizes)
    except TypeError as e:
        raise UserError(f"preset {cfg.preset}: bad [model] table ({e})") from None
