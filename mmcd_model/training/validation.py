"""The validation trials: whole train trials held out of training to choose `best.pt`.

The paper has no validation split; choosing a checkpoint on the test split would leak, and
choosing it by training loss picks whichever epoch sat on the right side of the threshold by
chance. So `val_trials` train trials per scenario are held out, chosen like the train / test
split itself (`mmcd_data.split.trials.split_scenario`: seeded, by trial, stratified by "the trial
contains braking", so both sides see brake frames), and pinned: the chosen lists are written to
the run folder, and a pin file given with `val_pin` (the built-in set's is
`manifests/splits/builtin-seed0-val.json`) is reused and checked, so the validation set never
changes silently. Validation trials come from the train split only: the test split is read by
`mmcd-model eval` alone.
"""

from __future__ import annotations

from pathlib import Path

from mmcd_data.errors import UserError
from mmcd_data.split import pins
from mmcd_data.split.trials import split_scenario


def trial_flags(
    trials: tuple[str, ...], scenarios: tuple[str, ...], brake
) -> dict[str, dict[str, bool]]:
    """Per-sample trial ids, scenarios and brake labels → scenario → trial → has braking."""
    out: dict[str, dict[str, bool]] = {}
    for trial, scenario, b in zip(trials, scenarios, brake):
        flags = out.setdefault(scenario, {})
        flags[trial] = flags.get(trial, False) or bool(b > 0.5)
    return {s: dict(sorted(f.items())) for s, f in sorted(out.items())}


def make_pin(flags: dict[str, dict[str, bool]], per_scenario: int, seed: int) -> dict:
    scenarios = {}
    for scenario, trials in flags.items():
        if len(trials) <= per_scenario:
            raise UserError(
                f"scenario {scenario!r} has {len(trials)} train trials: too few to hold out "
                f"{per_scenario} for validation (pass a lower --val-trials, or 0 for none; in "
                "`mmcd-model reproduce`, `--set val_trials=0`)"
            )
        lists = split_scenario(scenario, trials, len(trials) - per_scenario, per_scenario, seed)
        scenarios[scenario] = lists["test"]
    return {
        "format": pins.VALIDATION_FORMAT,
        "seed": seed,
        "per_scenario": per_scenario,
        "scenarios": scenarios,
    }


def read_pin(path: Path) -> dict:
    return pins.read(path, pins.VALIDATION_FORMAT)


def resolve(
    flags: dict[str, dict[str, bool]], per_scenario: int, seed: int, pin_path: str | None
) -> dict:
    """The pinned lists when a pin is given (checked against the train trials), else a fresh
    choice."""
    if not pin_path:
        return make_pin(flags, per_scenario, seed)
    pin = read_pin(Path(pin_path))
    if conflicts := pins.parameter_conflicts(pin, {"seed": seed, "per_scenario": per_scenario}):
        raise UserError(
            f"{pin_path} pins other validation trials than the run asks for: "
            f"{'; '.join(conflicts)}; set the preset's val_seed and val_trials (or --val-trials) "
            "to the pin's, or leave val_pin out"
        )
    if problems := pins.validation_mismatch(pin, flags):
        raise UserError(f"{pin_path}: {'; '.join(problems)}")
    return pin


def held_out(pin: dict) -> frozenset[str]:
    return frozenset(t for trials in pin["scenarios"].values() for t in trials)
