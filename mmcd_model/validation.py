"""The validation trials: whole train trials held out of training to choose `best.pt`.

The paper has no validation split; choosing a checkpoint on the test split would leak, and
choosing it by training loss picks whichever epoch sat on the right side of the threshold by
chance. So `val_trials` train trials per scenario are held out, chosen like the train / test
split itself (`mmcd_data.split.split_scenario`: seeded, by trial, stratified by "the trial
contains braking", so both sides see brake frames), and pinned: the chosen lists are written to
the run folder, and a pin file given with `val_pin` (the built-in set's is
`manifests/splits/builtin-seed0-val.json`) is reused and checked, so the validation set never
changes silently. Validation trials come from the train split only: the test split is read by
`mmcd-model eval` alone.
"""

from __future__ import annotations

from pathlib import Path

from mmcd_data.errors import UserError
from mmcd_data.split import SplitError, read_pin_file, split_scenario

PIN_FORMAT = "mmcd.validation/1"


def trial_flags(trials: tuple[str, ...], scenarios: tuple[str, ...], brake) -> dict[str, dict[str, bool]]:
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
            raise UserError(f"scenario {scenario!r} has {len(trials)} train trials: too few to hold out "
                            f"{per_scenario} for validation (pass a lower --val-trials, or 0 for none)")
        try:
            lists = split_scenario(scenario, trials, len(trials) - per_scenario, per_scenario, seed)
        except SplitError as e:
            raise UserError(str(e)) from None
        scenarios[scenario] = lists["test"]
    return {"format": PIN_FORMAT, "seed": seed, "per_scenario": per_scenario, "scenarios": scenarios}


def read_pin(path: Path) -> dict:
    try:
        return read_pin_file(path, PIN_FORMAT, "validation pin")
    except SplitError as e:
        raise UserError(str(e)) from None


def resolve(flags: dict[str, dict[str, bool]], per_scenario: int, seed: int, pin_path: str | None) -> dict:
    """The pinned lists when a pin is given (checked against the train trials), else a fresh choice."""
    if not pin_path:
        return make_pin(flags, per_scenario, seed)
    pin = read_pin(Path(pin_path))
    if (pin.get("seed"), pin.get("per_scenario")) != (seed, per_scenario):
        raise UserError(f"{pin_path}: pins seed {pin.get('seed')}, {pin.get('per_scenario')} trials per scenario, "
                        f"but the run asks for seed {seed}, {per_scenario}")
    for scenario in sorted(set(flags) | set(pin["scenarios"])):
        missing = sorted(set(pin["scenarios"].get(scenario, [])) - set(flags.get(scenario, {})))
        if missing or scenario not in pin["scenarios"]:
            what = f"pinned trials not in the train split: {', '.join(missing)}" if missing else "not pinned"
            raise UserError(f"{pin_path}: scenario {scenario}: {what}")
    return pin


def held_out(pin: dict) -> frozenset[str]:
    return frozenset(t for trials in pin["scenarios"].values() for t in trials)
