"""Defaults written once: a command's options default to its config dataclass's fields.

`field_default` reads a field's default for an option of a module the CLI already imports;
`given` keeps only the options the user set, for a config whose module loads only when its
command runs (Open3D, scikit-learn), so the dataclass fills in the rest and `--help` stays fast.
"""

from __future__ import annotations

import dataclasses
from typing import Any


def field_default(cls: type, name: str) -> Any:
    """The default of field `name` of dataclass `cls` (a default_factory is called)."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    raise ValueError(f"{cls.__name__}.{name} has no default")


def given(**options: Any) -> dict[str, Any]:
    """The options that were given on the command line (typer leaves the others None)."""
    return {k: v for k, v in options.items() if v is not None}
