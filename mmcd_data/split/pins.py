"""Pin files: chosen trial lists written once and then reused and checked, so a split or a set of
validation trials never changes silently (docs/data-contract.md §4.2).

Two kinds, both JSON through the one encoder (`atomic.write_json`), told apart by `format`:

- the split pin (`SPLIT_FORMAT`, `DATASET/manifests/split.json` by default;
`mmcd_data.split.trials`):
  `{"format", "seed", "train", "test", "scenarios": {scenario: {"train", "test", "unused",
  "braking": [trial ids]}}}`;
- the validation pin (`VALIDATION_FORMAT`, `OUT/validation.json` of a fit;
  `mmcd_model.training.validation`): `{"format", "seed", "per_scenario", "scenarios": {scenario:
  [trial ids]}}`.

Every problem is a `UserError` of one line that names the file.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from mmcd_data.errors import UserError
from mmcd_data.io.atomic import write_json

SPLIT_FORMAT = "mmcd.split/1"
VALIDATION_FORMAT = "mmcd.validation/1"
SPLIT_PIN_FILE = "manifests/split.json"  # relative to the dataset
SPLIT_BINS = ("train", "test", "unused")  # a split pin's lists of each scenario, besides "braking"
KINDS = {SPLIT_FORMAT: "split pin", VALIDATION_FORMAT: "validation pin"}


def read(path: str | Path, fmt: str) -> dict:
    """The pin in `path`, which must be JSON of format `fmt` with a `scenarios` table."""
    what = KINDS[fmt]
    try:
        pin = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: not a valid {what}: {e}") from None
    if (
        not isinstance(pin, dict)
        or pin.get("format") != fmt
        or not isinstance(pin.get("scenarios"), dict)
    ):
        raise UserError(f"{path}: not a {what} (expected format {fmt!r})")
    return pin


def write(path: str | Path, pin: Mapping) -> None:
    """Write-then-rename, so an interrupted run leaves the earlier pin or none."""
    if pin.get("format") not in KINDS:
        raise ValueError(f"not a pin: format {pin.get('format')!r}")  # a bug, not bad input
    write_json(Path(path), dict(pin))


def parameter_conflicts(pin: Mapping, asked: Mapping[str, object]) -> list[str]:
    """'seed 9 (pinned 0)' for each parameter asked for (not None) that differs from the pin's."""
    return [
        f"{k} {v} (pinned {pin.get(k)})"
        for k, v in asked.items()
        if v is not None and v != pin.get(k)
    ]


def split_mismatch(pin: Mapping, trials: Mapping[str, Mapping[str, bool]]) -> list[str]:
    """How a dataset's trials (scenario → trial → has braking) differ from a split pin's; [] when
    they agree."""
    problems = []
    pinned = pin["scenarios"]
    for scenario in sorted(set(pinned) | set(trials)):
        have = trials.get(scenario, {})
        lists = pinned.get(scenario, {})
        listed = {t for b in SPLIT_BINS for t in lists.get(b, [])}
        if missing := sorted(listed - set(have)):
            problems.append(f"{scenario}: pinned trials not in the dataset: {', '.join(missing)}")
        if new := sorted(set(have) - listed):
            problems.append(f"{scenario}: trials not in the pin: {', '.join(new)}")
        flipped = sorted(
            t for t in listed & set(have) if have[t] != (t in set(lists.get("braking", [])))
        )
        if flipped:
            problems.append(f"{scenario}: braking changed since pinning for {', '.join(flipped)}")
    return problems


def validation_mismatch(pin: Mapping, trials: Mapping[str, Mapping[str, bool]]) -> list[str]:
    """How a validation pin fails a train split (scenario → trial → has braking): a scenario it
    does not pin, or pinned trials the train split lacks; [] when it fits."""
    problems = []
    pinned = pin["scenarios"]
    for scenario in sorted(set(trials) | set(pinned)):
        if scenario not in pinned:
            problems.append(f"scenario {scenario}: not pinned")
        elif missing := sorted(set(pinned[scenario]) - set(trials.get(scenario, {}))):
            problems.append(
                f"scenario {scenario}: pinned trials not in the train split: {', '.join(missing)}"
            )
    return problems
