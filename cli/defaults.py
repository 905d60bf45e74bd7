"""Defaults written once: a command's options default to its config dataclass's fields
(docs/architecture.md §3.3, docs/cli.md §3).

- `field_default` reads a field's default from a dataclass the CLI has already imported.
- `declared` reads it from the *source* of a module the CLI must not import before the command
  runs (Open3D, scikit-learn, torch: `--help` should not wait seconds for them): the default's
  expression is evaluated from the module's syntax tree, following module constants
  (`DEFAULT_CASE`), names imported from other modules (`schema.DEFAULT_RATE_HZ`) and a
  `default_factory` that builds a dataclass (`lambda: LidarSpec(azimuths=256)`). Anything else
  is refused with the expression named, never guessed. Every value read is kept in `DECLARED`,
  and tests/commands/test_cli_conventions.py compares each with the imported dataclass's own
  default, so the two cannot drift apart.
- `given` keeps only the options the user set, where leaving one out means "the preset's" or
  "the pin's" rather than a dataclass default.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import importlib.util
import os
from dataclasses import dataclass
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


# --- defaults read from a module's source --------------------------------------------------------
DECLARED: dict[tuple[str, str], Any] = {}  # (module, "Class.field" or "CONSTANT") → value read


def declared(module: str, path: str) -> Any:
    """The default at `path` in `module`, read from its source without importing it: a module
    constant (`"DEFAULT_TRAIN"`), a dataclass field (`"EvalConfig.batch_size"`), or a field of
    the dataclass a field's default builds (`"GenerateConfig.lidar.azimuths"`)."""
    first, *rest = path.split(".")
    value = _name(module, first)
    for part in rest:
        value = _member(value, part, f"{module}.{path}")
    if isinstance(value, (_Module, _Class, _Built)):
        raise ValueError(f"{module}.{path} is not a plain value")
    DECLARED[(module, path)] = value
    return value


def actual(module: str, path: str) -> Any:
    """The same default read from the imported module (for the test that checks `declared`)."""
    first, *rest = path.split(".")
    value = getattr(importlib.import_module(module), first)
    for part in rest:
        value = field_default(value, part) if isinstance(value, type) else getattr(value, part)
    return value


@dataclass(frozen=True)
class _Module:
    name: str


@dataclass(frozen=True)
class _Class:
    module: str
    name: str


@dataclass(frozen=True)
class _Built:
    """What a default_factory returns: the dataclass `cls` with these keyword arguments."""

    cls: _Class
    kwargs: tuple[tuple[str, Any], ...]


@dataclass(frozen=True)
class _Source:
    assigns: dict[str, ast.expr]  # module-level NAME = expr
    classes: dict[str, ast.ClassDef]
    imports: dict[str, tuple[str, str | None]]  # local name → (module, name in it or None)


def _located(name: str) -> tuple[str, bool] | None:
    """(source file, whether it is a package) of the module `name`, importing nothing: the top
    package's spec gives its folder, and the rest of the name is a path below it. `find_spec`
    of a dotted name would import its parent packages, and a package's `__init__` may import
    what `--help` must not load (e.g. `mmcd_data.sources`, its adapters)."""
    top, *rest = name.split(".")
    spec = importlib.util.find_spec(top)
    if spec is None:
        return None
    if not rest:
        return (spec.origin, spec.submodule_search_locations is not None) if spec.origin else None
    for folder in spec.submodule_search_locations or ():
        path = os.path.join(folder, *rest)
        if os.path.isfile(os.path.join(path, "__init__.py")):
            return os.path.join(path, "__init__.py"), True
        if os.path.isfile(path + ".py"):
            return path + ".py", False
    return None


@functools.cache
def _source(module: str) -> _Source:
    found = _located(module)
    if found is None or not found[0].endswith(".py"):
        raise ValueError(f"{module}: no Python source to read defaults from")
    origin = found[0]
    with open(origin, encoding="utf-8") as f:
        tree = ast.parse(f.read(), origin)
    assigns: dict[str, ast.expr] = {}
    classes: dict[str, ast.ClassDef] = {}
    imports: dict[str, tuple[str, str | None]] = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1:
            if isinstance(node.targets[0], ast.Name):
                assigns[node.targets[0].id] = node.value
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.value:
            assigns[node.target.id] = node.value
        elif isinstance(node, ast.ClassDef):
            classes[node.name] = node
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for alias in node.names:
                imports[alias.asname or alias.name] = (node.module, alias.name)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.asname:
                    imports[alias.asname] = (alias.name, None)
    return _Source(assigns, classes, imports)


def _is_module(name: str) -> bool:
    """Whether `name` is a module (`a.b.C`, a class in module `a.b`, is not), importing none."""
    return _located(name) is not None


def _name(module: str, name: str) -> Any:
    src = _source(module)
    if name in src.assigns:
        return _evaluate(module, src.assigns[name])
    if name in src.classes:
        return _Class(module, name)
    if name in src.imports:
        origin, attr = src.imports[name]
        if attr is None:
            return _Module(origin)
        if _is_module(f"{origin}.{attr}"):
            return _Module(f"{origin}.{attr}")
        return _name(origin, attr)
    raise ValueError(f"{module}: no module-level name {name!r}")


def _member(value: Any, part: str, where: str) -> Any:
    if isinstance(value, _Module):
        return _name(value.name, part)
    if isinstance(value, _Built):
        kwargs = dict(value.kwargs)
        return kwargs[part] if part in kwargs else _field(value.cls, part, where)
    if isinstance(value, _Class):
        return _field(value, part, where)
    raise ValueError(f"{where}: {part!r} of a plain value")


def _field(cls: _Class, name: str, where: str) -> Any:
    for node in _source(cls.module).classes[cls.name].body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            if node.target.id == name:
                if node.value is None:
                    raise ValueError(f"{where}: {cls.name}.{name} has no default")
                value = _evaluate(cls.module, node.value)
                return _Built(value, ()) if isinstance(value, _Class) else value
    raise ValueError(f"{where}: {cls.name} has no field {name!r}")


def _evaluate(module: str, node: ast.expr) -> Any:
    try:
        return ast.literal_eval(node)
    except (ValueError, TypeError, SyntaxError):
        pass
    if isinstance(node, ast.Name):
        return _name(module, node.id)
    if isinstance(node, ast.Attribute):
        return _member(_evaluate(module, node.value), node.attr, f"{module}: {ast.unparse(node)}")
    if isinstance(node, (ast.Tuple, ast.List)):
        return tuple(_evaluate(module, e) for e in node.elts)
    if isinstance(node, ast.Lambda) and not node.args.args:
        return _evaluate(module, node.body)
    if isinstance(node, ast.Call):
        try:
            func = None if _is_field(node.func) else _evaluate(module, node.func)
        except ValueError:  # a builtin or a function: said below, with the whole expression
            func = ...
        kwargs = {k.arg: k.value for k in node.keywords if k.arg}
        if func is None and "default" in kwargs:  # dataclasses.field(default=...)
            return _evaluate(module, kwargs["default"])
        if func is None and "default_factory" in kwargs:  # dataclasses.field(default_factory=...)
            made = _evaluate(module, kwargs["default_factory"])
            return _Built(made, ()) if isinstance(made, _Class) else made
        if isinstance(func, _Class) and not node.args:
            return _Built(func, tuple((k, _evaluate(module, v)) for k, v in kwargs.items()))
    raise ValueError(f"{module}: cannot read the default `{ast.unparse(node)}` from the source")


def _is_field(node: ast.expr) -> bool:
    return (isinstance(node, ast.Name) and node.id == "field") or (
        isinstance(node, ast.Attribute) and node.attr == "field"
    )
