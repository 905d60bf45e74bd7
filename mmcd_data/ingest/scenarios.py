"""Which scenario each source of an ingest belongs to (docs/data-contract.md §3.1).

A recording of the user's own (a carla-ros-bridge bag, an AutoCast trace) does not say which
scenario it is; the user does: `ingest --scenario NAME` for every source of the call, or
`--scenario-map FILE`, a TOML table from a source path (a recording or a folder of them) to a
name, for many at once:

    [scenarios]
    "bags/overtaking" = "overtaking"     # every recording under bags/overtaking
    "bags/turns/left-07" = "left_turn"   # one recording

Paths are relative to the file's own folder (or absolute); a recording takes the entry of the
longest path that holds it, then `--scenario`, then what the source itself says (a topic map's
`scenario`, AutoCast's scenario number, our own trials' recorded name), then `unknown`.

A scenario is a label of the trial, not a way of reading it: it is not part of the sync digest
(mmcd_data/ingest/dataset.py), so ingests of several folders under several names build one
dataset, and a source ingested again under another name is renamed, not duplicated.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from mmcd_data import schema
from mmcd_data.errors import UserError

TABLE = "scenarios"


def check_name(name: str, where: str) -> str:
    """A scenario name is part of trial ids and shard names: letters, digits, '-' and '_'."""
    if not isinstance(name, str) or not schema.TRIAL_ID_RE.match(name):
        raise UserError(
            f"{where}: scenario {name!r} must be letters, digits, '-' and '_' only "
            "(it names trials and shards)"
        )
    return name


@dataclass(frozen=True)
class ScenarioNames:
    """The scenario names an ingest call gives: one for all its sources, and per path."""

    default: str | None = None  # --scenario
    by_path: tuple[tuple[str, str], ...] = ()  # (resolved path, name), from --scenario-map
    map_file: str | None = None

    def of(self, source: str) -> str | None:
        """The name for one source path: its longest mapped ancestor's, else the default."""
        p = Path(source).resolve()
        held = [(len(Path(k).parts), name) for k, name in self.by_path if _holds(Path(k), p)]
        return max(held)[1] if held else self.default

    def unused(self, sources: list[str]) -> list[str]:
        """Map entries that hold none of `sources` (a typo, or a folder not passed)."""
        resolved = [Path(s).resolve() for s in sources]
        return [k for k, _ in self.by_path if not any(_holds(Path(k), p) for p in resolved)]


def _holds(folder: Path, path: Path) -> bool:
    return path == folder or path.is_relative_to(folder)


def scenario_names(default: str | None, map_file: str | None) -> ScenarioNames:
    """`--scenario` and `--scenario-map` read and checked: a bad name, a file that is not such a
    table, a path listed twice are errors that name the file and the entry."""
    if default is not None:
        check_name(default, "--scenario")
    if map_file is None:
        return ScenarioNames(default)
    path = Path(map_file)
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: not valid TOML ({e})") from None
    if set(table) != {TABLE} or not isinstance(table[TABLE], dict):
        raise UserError(f'{path}: expected one table [{TABLE}] of "source path" = "scenario"')
    by_path: dict[str, str] = {}
    for key, name in table[TABLE].items():
        check_name(name, f"{path}: [{TABLE}] {key!r}")
        source = str((path.parent / key).resolve())
        if source in by_path:
            raise UserError(f"{path}: [{TABLE}] names {source} twice")
        by_path[source] = name
    return ScenarioNames(default, tuple(sorted(by_path.items())), str(path))
