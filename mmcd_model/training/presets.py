"""Trainer presets: committed TOML files in `manifests/presets/` (docs/model.md §5).

A preset has up to four tables: `[train]` (epochs, batch_size, lr, workers, shuffle_buffer,
frame_stride), `[kd]` (temperature, alpha), `[model]` (ModelConfig sizes) and `[aml]` (the AML
baseline's rounds and feature-matching weight, mmcd_model.families.aml). `paper` is the
paper's setting (§IV-A); `cpu` is the smaller one that runs the main job on two cores.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from mmcd_data.errors import UserError

PRESETS_DIR = Path(__file__).resolve().parents[2] / "manifests" / "presets"
TABLES = ("train", "kd", "model", "aml")  # [aml]: the AML baseline (mmcd_model.families.aml)


def preset_path(name_or_path: str | Path) -> Path:
    """A preset name (`cpu`, `paper`) or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    return PRESETS_DIR / f"{name_or_path}.toml"


def load_preset(name_or_path: str | Path) -> dict:
    path = preset_path(name_or_path)
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in PRESETS_DIR.glob("*.toml")))
        raise UserError(f"{path}: no such preset (known: {known})")
    try:
        d = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: not valid TOML ({e})") from None
    unknown = set(d) - set(TABLES)
    if unknown:
        raise UserError(
            f"{path}: unknown preset tables {', '.join(sorted(unknown))} (expected {', '.join(TABLES)})"
        )
    return {t: dict(d.get(t, {})) for t in TABLES}
