"""Trainer presets: committed TOML files in `manifests/presets/` (docs/model.md §5), and a run's
FitConfig from a preset and the command line (`fit_config`).

A preset has up to four tables, each one of the settings tree's dataclasses
(mmcd_model.training.config): `[train]` (`TrainSettings`: epochs, batch_size, lr, ..., with
`[train.per_case.X]` over it for case folder X only), `[kd]` (`KDSettings`), `[model]`
(ModelConfig sizes) and `[aml]` (`AMLSettings`, the AML baseline, mmcd_model.families.aml).
`paper` is the paper's setting (§IV-A); `cpu` is the smaller one that runs the main job on two
cores.

`load_preset` reads a file in one step into a typed `Preset`: every key of every table is checked
against the field it sets, its TOML type against the field's type (a number field takes an
integer too; an array is a tuple field), a nested table (`augment`, `aux`) becomes its
dataclass, the `[model]` sizes are checked by building a ModelConfig from them, and a wrong key,
type or value is an error that names the key and the file.
"""

from __future__ import annotations

import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from types import MappingProxyType

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_data.io import object_store
from mmcd_model.data.case_folder import case_root, read_case
from mmcd_model.nets.config import ModelConfig
from mmcd_model.training.config import (
    DEFAULT_PRESET,
    AMLSettings,
    FitConfig,
    KDSettings,
    TrainSettings,
    field_types,
    nested_dataclasses,
    sizes_of,
)

PRESETS_DIR = Path(__file__).resolve().parents[2] / "manifests" / "presets"
# The preset's tables: the FitConfig fields of the same names
TABLES = ("train", "kd", "model", "aml")
PER_CASE = "per_case"  # [train.per_case.X]: settings for case folder X only, over [train]
# ModelConfig fields a preset may not set: the case folder decides them (ModelConfig.for_case)
CASE_DECIDED = ("use_rgb", "use_lidar", "collaborative")


@dataclass(frozen=True)
class Preset:
    path: Path
    train: TrainSettings = field(default_factory=TrainSettings)  # [train]
    # case folder → [train] with its [train.per_case.X] table over it
    per_case: Mapping[str, TrainSettings] = field(default_factory=dict)
    kd: KDSettings = field(default_factory=KDSettings)
    model: Mapping[str, object] = field(default_factory=dict)  # ModelConfig sizes it sets
    aml: AMLSettings = field(default_factory=AMLSettings)

    def train_for(self, case_folder: str) -> TrainSettings:
        """The [train] settings for one case folder: [train] with its per-case table over it."""
        return self.per_case.get(case_folder, self.train)


def fit_config(
    data: str,
    out: str,
    preset: str = DEFAULT_PRESET,
    epochs: int | None = None,
    workers: int | None = None,
    preset_set: tuple[str, ...] = (),
    **options,
) -> FitConfig:
    """A FitConfig from a preset, `preset_set` over it (`fit --set KEY=VALUE`, checked as the
    file is), plus the command line's options (which win where they are given): each a field of
    FitConfig or of its [train] settings, by name; `epochs` and `workers` None = the preset's."""
    p = load_preset(preset, preset_set)
    options |= {k: v for k, v in (("epochs", epochs), ("workers", workers)) if v is not None}
    trained = {f.name for f in fields(TrainSettings)}
    own = {f.name for f in fields(FitConfig)} - set(TABLES) - {"data", "out", "preset_set"}
    if unknown := sorted(set(options) - trained - own):
        raise TypeError(f"fit_config() got unexpected settings {', '.join(unknown)}")
    train = p.train_for(_case_folder(data)) if p.per_case else p.train
    return FitConfig(
        data=str(data),
        out=str(out),
        preset=str(preset),
        train=replace(train, **{k: v for k, v in options.items() if k in trained}),
        kd=p.kd,
        model=dict(p.model),
        aml=p.aml,
        preset_set=tuple(preset_set),
        **{k: v for k, v in options.items() if k in own},
    )


def _case_folder(data: str) -> str:
    """The case folder name (`C`, `C-solo`, ...) of the folder `data`, which the preset's
    [train.per_case.X] tables are chosen by; an s3:// case folder is read from its local copy
    (`Path` would make s3://b/p the local s3:/b/p)."""
    return read_case(case_root(object_store.readable_folder(data))[0]).folder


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
    per_case = _table(path, f"train.{PER_CASE}", train.pop(PER_CASE, {}))
    _known_keys(
        path, f"train.{PER_CASE}", per_case, [c.folder for c in schema.ALL_CASES], "case folders"
    )
    given = _settings(path, "train", TrainSettings, train)
    by_case = {}
    for folder, table in per_case.items():
        where = f"train.{PER_CASE}.{folder}"
        over = _settings(path, where, TrainSettings, _table(path, where, table))
        by_case[folder] = given | over
    return Preset(
        path=file,
        train=_build(path, "train", TrainSettings, given),
        per_case=MappingProxyType(
            {
                folder: _build(path, f"train.{PER_CASE}.{folder}", TrainSettings, settings)
                for folder, settings in by_case.items()
            }
        ),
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
        train_keys = [f.name for f in fields(TrainSettings)]
        if keys[0] not in train_keys and keys[0] != PER_CASE:
            raise UserError(
                f"--set {text}: unknown key {keys[0]} (a table: {', '.join(TABLES)}; "
                f"or a [train] key: {', '.join(train_keys)})"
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


def _settings(path: Path | str, where: str, cls: type, table: dict) -> dict[str, object]:
    """The table [where] as keyword arguments of the dataclass `cls`: each key a field of it, of
    the field's TOML type, a nested table built into its dataclass."""
    accepted = {name: toml_types(t) for name, t in field_types(cls).items()}
    _known_keys(path, where, table, list(accepted))
    nested = nested_dataclasses(cls)
    out: dict[str, object] = {}
    for key, value in table.items():
        _check_type(path, f"[{where}] {key}", value, accepted[key])
        out[key] = (
            _dataclass(path, f"{where}.{key}", nested[key], value) if key in nested else value
        )
    return out


def _build(path: Path | str, where: str, cls: type, settings: dict[str, object]):
    """cls(**settings); a value it refuses is an error naming the table and the file."""
    try:
        return cls(**settings)
    except (ValueError, UserError) as e:
        raise UserError(f"{path}: bad [{where}] table ({e})") from None


def _dataclass(path: Path | str, where: str, cls: type, table):
    return _build(path, where, cls, _settings(path, where, cls, _table(path, where, table)))


def _model_table(path: Path | str, table: dict) -> dict[str, object]:
    """ModelConfig sizes as the file gives them (arrays stay lists, as a run's saved settings
    compare them on --resume), checked by building a ModelConfig from them."""
    settable = [f.name for f in fields(ModelConfig) if f.name not in CASE_DECIDED]
    _known_keys(path, "model", table, settable)
    for key, value in table.items():
        _check_type(path, f"[model] {key}", value, toml_types(field_types(ModelConfig)[key]))
    try:
        ModelConfig(**sizes_of(table))
    except UserError as e:
        raise UserError(f"{path}: bad [model] table ({e})") from None
    return dict(table)


_NUMBER = (int, float)


def toml_types(annotation) -> tuple[type, ...]:
    """The TOML value types a field of this type accepts: a float one takes an integer too, a
    tuple one an array, a dataclass one a table; TOML has no null, so `X | None` takes X's."""
    if isinstance(annotation, types.UnionType):
        members = [toml_types(a) for a in typing.get_args(annotation) if a is not type(None)]
        return tuple(t for ts in members for t in ts)
    if annotation is float:
        return _NUMBER
    if annotation in (int, str, bool):
        return (annotation,)
    if typing.get_origin(annotation) is tuple:
        return (list,)
    if isinstance(annotation, type) and is_dataclass(annotation):
        return (dict,)
    raise TypeError(f"no TOML type for a setting of type {annotation!r}")


def _check_type(path: Path | str, key: str, value, accepted: tuple[type, ...]) -> None:
    # TOML's true / false are Python bools, which are also ints: an int setting refuses them
    ok = isinstance(value, accepted) and (bool in accepted or not isinstance(value, bool))
    if not ok:
        expected = " or ".join(_TYPE_NAMES.get(t, t.__name__) for t in accepted)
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
