"""Trainer presets: committed TOML files in `manifests/presets/` (docs/model.md §5).

A preset has up to four tables: `[train]` (FitConfig settings: epochs, batch_size, lr, ...,
with `[train.per_case.X]` for case folder X only), `[kd]` (temperature, alpha, soft_on,
weigh_soft), `[model]` (ModelConfig sizes) and `[aml]` (the AML baseline's rounds and
feature-matching weight, mmcd_model.families.aml). `paper` is the paper's setting (§IV-A); `cpu`
is the smaller one that runs the main job on two cores.

`load_preset` reads a file in one step into a typed `Preset`: every key of every table is checked
against the setting it sets, the nested tables (`augment`, `aux`) and `[kd]` / `[aml]` become
their dataclasses, the `[model]` sizes are checked by building a ModelConfig from them, and a
wrong key, type or value is an error that names the key and the file.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import MappingProxyType

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_model.data.augment import Augment
from mmcd_model.nets.auxiliary import AuxWeights
from mmcd_model.nets.config import ModelConfig
from mmcd_model.nets.kd import SOFT_ON

PRESETS_DIR = Path(__file__).resolve().parents[2] / "manifests" / "presets"
TABLES = ("train", "kd", "model", "aml")
PER_CASE = "per_case"  # [train.per_case.X]: settings for case folder X only, over [train]

_NUMBER = (int, float)
# [train] keys and the TOML types each accepts; the values land in FitConfig fields of the
# same name (mmcd_model.training.config), which check their ranges.
TRAIN_TYPES: dict[str, tuple[type, ...]] = {
    "epochs": (int,),
    "batch_size": (int,),
    "lr": _NUMBER,
    "rgb_lr_scale": _NUMBER,
    "lr_schedule": (str,),
    "warmup": _NUMBER,
    "grad_clip": _NUMBER,
    "workers": (int,),
    "chunks": (int,),
    "frame_stride": (int,),
    "brake_weight": (*_NUMBER, str),
    "val_trials": (int,),
    "val_seed": (int,),
    "val_pin": (str,),
    "augment": (dict,),
    "aux": (dict,),
    "family": (str,),
}
# Tables inside [train] that become dataclasses
NESTED = {"augment": Augment, "aux": AuxWeights}
# ModelConfig fields a preset may not set: the case folder decides them (ModelConfig.for_case)
CASE_DECIDED = ("use_rgb", "use_lidar", "collaborative")


@dataclass(frozen=True)
class KDSettings:
    """The preset's `[kd]` table (paper §III-C: t = 3, α = 0.5, the soft term on every frame)."""

    temperature: float = 3.0
    alpha: float = 0.5  # weight of the soft (teacher) term; 1 − α on the hard label
    soft_on: str = "all"  # or "agree": only where the teacher's decision is the label's (nets.kd)
    weigh_soft: bool = False  # a brake frame's soft term weighted as its hard term (nets.kd)

    def __post_init__(self) -> None:
        if self.temperature <= 0 or not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"temperature must be > 0 and alpha in [0, 1], got {self}")
        if self.soft_on not in SOFT_ON:
            raise ValueError(f"soft_on must be one of {', '.join(SOFT_ON)}, got {self.soft_on!r}")


@dataclass(frozen=True)
class AMLSettings:
    """The preset's `[aml]` table (mmcd_model.families.aml)."""

    rounds: int = 2  # reset → teacher → copy → student, this many times
    match_weight: float = 1.0  # β of the student's feature-matching term

    def __post_init__(self) -> None:
        if self.rounds < 1 or self.match_weight < 0:
            raise ValueError(f"rounds must be ≥ 1 and match_weight ≥ 0, got {self}")


@dataclass(frozen=True)
class Preset:
    path: Path
    # [train]: FitConfig settings (augment and aux as their dataclasses); only the keys it sets
    train: Mapping[str, object] = field(default_factory=dict)
    per_case: Mapping[str, Mapping[str, object]] = field(default_factory=dict)  # folder → [train]
    kd: KDSettings = field(default_factory=KDSettings)
    model: Mapping[str, object] = field(default_factory=dict)  # ModelConfig sizes it sets
    aml: AMLSettings = field(default_factory=AMLSettings)

    def train_for(self, case_folder: str) -> dict[str, object]:
        """The [train] settings for one case folder: [train] with its per-case table over it."""
        return dict(self.train) | dict(self.per_case.get(case_folder, {}))


def preset_path(name_or_path: str | Path) -> Path:
    """A preset name (`cpu`, `paper`) or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    return PRESETS_DIR / f"{name_or_path}.toml"


def load_preset(name_or_path: str | Path, settings: Sequence[str] = ()) -> Preset:
    """The preset, with `settings` ("KEY=VALUE", `fit --set`) over its file: each is checked
    like a line of the file, so a wrong key, type or value is an error that names it."""
    path = preset_path(name_or_path)
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in PRESETS_DIR.glob("*.toml")))
        raise UserError(f"{path}: no such preset (known: {known})")
    try:
        d = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: not valid TOML ({e})") from None
    for text in settings:
        keys, value = parse_setting(text)
        set_key(d, keys, value, f"--set {text}")
    # the errors below name the file, and the settings over it when there are some
    shown = f"{path} with --set {' '.join(settings)}" if settings else path
    return _typed(path, shown, d)


def _typed(file: Path, path: Path | str, d: dict) -> Preset:
    """The preset file `file`, parsed into `d`, as its typed `Preset`; errors name `path`."""
    _known_keys(path, "", d, TABLES)
    tables = {t: _table(path, t, d.get(t, {})) for t in TABLES}
    train = dict(tables["train"])
    per_case = train.pop(PER_CASE, {})
    return Preset(
        path=file,
        train=MappingProxyType(_train_table(path, "train", train)),
        per_case=MappingProxyType(_per_case(path, per_case)),
        kd=_dataclass(path, "kd", KDSettings, tables["kd"]),
        model=MappingProxyType(_model_table(path, tables["model"])),
        aml=_dataclass(path, "aml", AMLSettings, tables["aml"]),
    )


def parse_setting(text: str) -> tuple[tuple[str, ...], object]:
    """`KEY=VALUE` of `fit --set` → (the key's path in the preset's tables, the value). KEY is
    dotted as the TOML nests it (`train.aux.cell`, `kd.alpha`, `model.image_size`,
    `train.per_case.C.epochs`); a [train] key may leave out `train.` (`aux.cell`, `epochs`), as no
    [train] key is also a table's name. VALUE is a TOML value (`0`, `1e-3`, `true`, `[1, 2]`,
    `"cosine"`); a bare word that is not one is a string (`cosine`)."""
    key, sep, raw = text.partition("=")
    keys = tuple(k.strip() for k in key.split("."))
    if not sep or not all(keys) or not raw.strip():
        raise UserError(f"--set {text}: expected KEY=VALUE, e.g. train.aux.cell=0 or kd.alpha=0.25")
    if keys[0] not in TABLES:
        if keys[0] not in TRAIN_TYPES and keys[0] != PER_CASE:
            raise UserError(
                f"--set {text}: unknown key {keys[0]} (a table: {', '.join(TABLES)}; "
                f"or a [train] key: {', '.join(TRAIN_TYPES)})"
            )
        keys = ("train", *keys)
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return keys, value


def set_key(d: dict, keys: tuple[str, ...], value, shown: str) -> None:
    """d[k0][k1]... = value, making the tables on the way; a key on the way that holds a value,
    not a table, is an error naming `shown`."""
    for i, k in enumerate(keys[:-1]):
        table = d.setdefault(k, {})
        if not isinstance(table, dict):
            raise UserError(f"{shown}: {'.'.join(keys[: i + 1])} is a setting, not a table")
        d = table
    d[keys[-1]] = value


def _table(path: Path | str, name: str, value) -> dict:
    if not isinstance(value, dict):
        raise UserError(f"{path}: [{name}] must be a table, not {_kind(value)}")
    return value


def _known_keys(path: Path | str, where: str, table: dict, known, noun: str = "key") -> None:
    if unknown := sorted(set(table) - set(known)):
        place = f"[{where}] " if where else ""
        raise UserError(
            f"{path}: {place}unknown {noun} {', '.join(unknown)} (known: {', '.join(known)})"
        )


def _train_table(path: Path | str, where: str, table: dict) -> dict[str, object]:
    _known_keys(path, where, table, TRAIN_TYPES)
    out: dict[str, object] = {}
    for key, value in table.items():
        _check_type(path, f"[{where}] {key}", value, TRAIN_TYPES[key])
        out[key] = (
            _dataclass(path, f"{where}.{key}", NESTED[key], value) if key in NESTED else value
        )
    return out


def _per_case(path: Path | str, per_case: dict) -> dict[str, Mapping[str, object]]:
    where = f"train.{PER_CASE}"
    _table(path, where, per_case)
    _known_keys(path, where, per_case, [c.folder for c in schema.ALL_CASES], "case folders")
    return {
        folder: MappingProxyType(
            _train_table(path, f"{where}.{folder}", _table(path, f"{where}.{folder}", table))
        )
        for folder, table in per_case.items()
    }


def _model_table(path: Path | str, table: dict) -> dict[str, object]:
    """ModelConfig sizes as the file gives them (arrays stay lists, as a run's saved settings
    compare them on --resume), checked by building a ModelConfig from them."""
    settable = [f.name for f in fields(ModelConfig) if f.name not in CASE_DECIDED]
    _known_keys(path, "model", table, settable)
    defaults = ModelConfig()
    for key, value in table.items():
        default = getattr(defaults, key)
        _check_type(path, f"[model] {key}", value, _setting_types(default))
    try:
        ModelConfig(**sizes_of(table))
    except UserError as e:
        raise UserError(f"{path}: bad [model] table ({e})") from None
    return dict(table)


def sizes_of(model: Mapping[str, object]) -> dict[str, object]:
    """A preset's [model] sizes as ModelConfig takes them: arrays as tuples."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in model.items()}


def _setting_types(default) -> tuple[type, ...]:
    """The TOML types a setting with this default accepts: a float one takes integers too."""
    if isinstance(default, tuple):
        return (list,)
    return _NUMBER if type(default) is float else (type(default),)


def _dataclass(path: Path | str, where: str, cls, table: dict):
    _table(path, where, table)
    known = {f.name: f for f in fields(cls)}
    _known_keys(path, where, table, list(known))
    for key, value in table.items():
        _check_type(path, f"[{where}] {key}", value, _setting_types(known[key].default))
    try:
        return cls(**table)
    except (ValueError, UserError) as e:
        raise UserError(f"{path}: bad [{where}] table ({e})") from None


def _check_type(path: Path | str, key: str, value, types: tuple[type, ...]) -> None:
    # TOML's true / false are Python bools, which are also ints: an int setting refuses them
    ok = isinstance(value, types) and (bool in types or not isinstance(value, bool))
    if not ok:
        expected = " or ".join(_TYPE_NAMES.get(t, t.__name__) for t in types)
        raise UserError(f"{path}: {key} must be {expected}, not {_kind(value)} {value!r}")


_TYPE_NAMES = {
    int: "an integer",
    float: "a number",
    str: "a string",
    dict: "a table",
    list: "an array",
    bool: "true or false",
}


def _kind(value) -> str:
    return _TYPE_NAMES.get(type(value), type(value).__name__)
