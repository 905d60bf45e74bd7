"""A `config.json` kind: its declared keys and their types, one writer and one reader.

Every command saves its resolved settings as `config.json` beside what it wrote (docs/reliability.md
§1). A `ConfigKind` declares one kind of it (a dataset's, a case folder's, a run's…): each key and
the type of its value, which keys every file of the kind holds, and whether other keys may appear
(an object whose keys another declaration owns, e.g. a command's own settings). `write` checks a
record against its kind before it writes it, with the one JSON writer (`atomic.write_json`, so
the bytes are those every JSON of the project has); `read` refuses a file that is not JSON, not an
object, or breaks its kind, with a `DataError` of one line naming the file and the key at fault:
a reader never falls back to defaults on a bad file.

A value's declared type is a Python type or a tuple of them (`int` does not take `True`; `float`
takes an `int`, as JSON writes 2.0 as 2.0 but a hand-written file may say 2), a `ConfigKind` for
an object with keys of its own, or `DictOf(type)` for an object whose keys are names (scenarios,
heads) and whose values all have one type.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mmcd_data import schema
from mmcd_data.errors import DataError
from mmcd_data.io.atomic import write_json


@dataclass(frozen=True)
class DictOf:
    """An object whose keys are names and whose values all have the type `values`."""

    values: Any


@dataclass(frozen=True)
class ConfigKind:
    what: str  # the kind, as an error names it: "case folder config"
    keys: Mapping[str, Any]  # key → its value's type
    required: frozenset[str] = field(default_factory=frozenset)  # in every file its writer writes
    # what a reader asks of any file (None: `required`): less for a kind a user may write by hand,
    # e.g. a case folder's, which names its case and may say nothing more
    minimal: frozenset[str] | None = None
    open: bool = False  # keys besides `keys` allowed, unchecked

    def problem(
        self, record: object, need: Iterable[str] = (), at: str = "", written: bool = False
    ) -> str | None:
        """What breaks this kind in `record`, or None: a key missing (of `minimal`, or `required`
        when the record is being `written`, and of `need`), unknown, or of another type."""
        if not isinstance(record, dict):
            where = repr(at.removesuffix(".")) if at else "the file"
            return f"{where} is {_kind_of(record)}, not an object"
        base = self.required if written or self.minimal is None else self.minimal
        for key in sorted(base | set(need)):
            if key not in record:
                return f"no {at + key!r} ({self.what})"
        for key in sorted(record):
            if key not in self.keys:
                if self.open:
                    continue
                return f"unknown key {at + key!r} ({self.what}: {', '.join(sorted(self.keys))})"
            if found := _type_problem(record[key], self.keys[key], f"{at}{key}", written):
                return found
        return None

    def write(self, folder: str | os.PathLike, record: Mapping) -> Path:
        """`record` as `folder/config.json`. A record that breaks its kind is a bug of its writer
        (ValueError), checked on its JSON form, the one a reader gets back."""
        path = Path(folder) / schema.RESOLVED_CONFIG
        if found := self.problem(json.loads(json.dumps(record)), written=True):
            raise ValueError(f"{path}: {self.what} not written: {found}")
        write_json(path, record)
        return path

    def read(
        self, folder: str | os.PathLike, need: Iterable[str] = (), missing_ok: bool = False
    ) -> dict | None:
        """`folder/config.json`, checked against this kind (and holding the keys `need`); None when
        there is no such file and `missing_ok`."""
        path = Path(folder) / schema.RESOLVED_CONFIG
        if missing_ok and not path.is_file():
            return None
        try:
            record = json.loads(path.read_text(encoding="utf-8"))
        except OSError as e:
            raise DataError(path, f"unreadable {self.what} ({e.strerror or e})") from None
        except ValueError as e:  # not UTF-8, not JSON
            raise DataError(path, f"not a JSON {self.what} ({e})") from None
        if found := self.problem(record, need):
            raise DataError(path, found)
        return record


def _type_problem(value: object, declared: Any, at: str, written: bool) -> str | None:
    if isinstance(declared, ConfigKind):
        return declared.problem(value, at=f"{at}.", written=written)
    if isinstance(declared, DictOf):
        if not isinstance(value, dict):
            return f"{at!r} is {_kind_of(value)}, not an object"
        for name, inner in sorted(value.items()):
            if found := _type_problem(inner, declared.values, f"{at}.{name}", written):
                return found
        return None
    types = declared if isinstance(declared, tuple) else (declared,)
    if isinstance(value, bool) and bool not in types:
        ok = False  # JSON's true is no count
    else:
        ok = isinstance(value, types) or (float in types and isinstance(value, int))
    if ok:
        return None
    wanted = " or ".join(_name_of(t) for t in types)
    return f"{at!r} is {_kind_of(value)}, not {wanted}"


_JSON_NAMES = {
    dict: "an object",
    list: "a list",
    str: "a string",
    int: "an integer",
    float: "a number",
    bool: "true or false",
    type(None): "null",
}


def _name_of(t: type) -> str:
    return _JSON_NAMES.get(t, t.__name__)


def _kind_of(value: object) -> str:
    return _name_of(type(value))
