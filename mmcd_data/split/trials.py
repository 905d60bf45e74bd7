"""Trial-level train/test split, per scenario, seeded, stratified by braking, pinned
(docs/data-contract.md §4.2).

The paper collects 24 trials per scenario, "12 used for training and 12 for testing" (§IV-A).
Splitting by trial, never by frame, keeps the near-duplicate neighbouring frames of one trial on
one side. Stratifying by "the trial contains braking" keeps the accident-prone trials (about 3 in
12 in COOPERNAUT's data) from all landing on one side by chance.

The chosen lists are pinned in a JSON file (`DATASET/manifests/split.json` by default) and reused
on every later run, so a split never changes silently: if the dataset's trials no longer match
the pin, or a seed / size that differs from the pinned one is asked for, `run` fails with an
error that says so, unless `repin` is set.

Fewer trials than `train + test` in a scenario is an error that names the scenario and the
counts: silently training on fewer trials than the paper would skew every comparison. Pass
smaller `train` / `test` to split a small dataset (a 2-trial scenario splits 1/1), or a
`test_share` for scenarios of different sizes (`--test-share 0.5`: half of each scenario's trials,
rounded half up, at least one on each side, so every scenario needs two). Trials beyond
`train + test` are listed as `unused` in the pin.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from mmcd_data import schema
from mmcd_data.dataset import manifest
from mmcd_data.errors import UserError
from mmcd_data.io import object_store, writer_lock
from mmcd_data.io.text_seed import seed_from_text
from mmcd_data.probe import learnability
from mmcd_data.split import cases, pins

DEFAULT_SEED = 0
DEFAULT_TRAIN = 12  # paper §IV-A
DEFAULT_TEST = 12
BINS = pins.SPLIT_BINS


@dataclass(frozen=True)
class SplitConfig:
    """`mmcd-data split`. `seed`, `train`, `test` left None follow the pin (or the defaults)."""

    dataset: Path | str  # a folder, or an s3:// URL (docs/data-contract.md §5)
    cases: tuple[str, ...] = ()  # case folders to build, e.g. ("D", "D-solo"); () pins only
    seed: int | None = None
    train: int | None = None
    test: int | None = None
    # instead of train / test: this share of each scenario's trials tested, the rest trained
    test_share: float | None = None
    pin: Path | None = None  # default: dataset / pins.SPLIT_PIN_FILE
    repin: bool = False
    samples_per_shard: int | None = (
        None  # case shard cap; None: the dataset's (ingest config), else 100
    )
    min_shards: int | None = None  # per split and scenario; None: the dataset's, else 8
    # after building case C: the learnability probe (mmcd_data.probe.learnability) and its
    # card section
    probe: bool = True
    # derive the training targets from each sample's LiDAR into the train split of every case
    # that trains an RGB model (mmcd_data.dataset.lidar_targets, docs/data-contract.md §4.3)
    lidar_targets: bool = True

    def __post_init__(self) -> None:
        if self.test_share is not None:
            if not 0.0 < self.test_share < 1.0:
                raise UserError(f"--test-share must be between 0 and 1, not {self.test_share}")
            if self.train is not None or self.test is not None:
                raise UserError("--test-share sizes both sides: pass it or --train/--test")

    @property
    def probe_case(self) -> str | None:
        """The case the probe runs on: C (both modalities, collaborators) when it is built here."""
        return (
            learnability.DEFAULT_CASE
            if self.probe and learnability.DEFAULT_CASE in self.cases
            else None
        )

    @property
    def pin_path(self) -> Path:
        return Path(self.pin) if self.pin is not None else Path(self.dataset) / pins.SPLIT_PIN_FILE

    def as_record(self) -> dict:
        """JSON-ready, for the resolved config saved with each case folder."""
        record = {
            k: str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v
            for k, v in asdict(self).items()
        }
        if self.test_share is None:  # only when given: a case made without it keeps its config
            del record["test_share"]
        return record


# --- Pure logic over manifest rows ---------------------------------------------------------------
def trials_by_scenario(rows: Iterable[Mapping]) -> dict[str, dict[str, bool]]:
    """scenario → trial_id → whether any of its frames has brake = 1."""
    out: dict[str, dict[str, bool]] = {}
    for r in rows:
        trials = out.setdefault(str(r["scenario"]), {})
        tid = str(r["trial_id"])
        trials[tid] = trials.get(tid, False) or int(r["brake"]) == 1
    return {s: dict(sorted(t.items())) for s, t in sorted(out.items())}


def _rng(seed: int, scenario: str, stratum: str) -> random.Random:
    # A digest, not hash(): Python's str hash is salted per process and would break reproducibility.
    return random.Random(seed_from_text(seed, scenario, stratum))


def _largest_remainder(count: int, capacities: list[int], rng: random.Random) -> list[int]:
    """Share `count` items among bins in proportion to their capacities (Hamilton's method).

    Each share is ≤ its bin's capacity because count ≤ sum(capacities). Ties are broken in a
    seeded order, not always towards train, so over many scenarios neither side is favoured.
    """
    total = sum(capacities)
    quotas = [count * c / total if total else 0.0 for c in capacities]
    shares = [int(q) for q in quotas]
    tie = rng.sample(range(len(capacities)), len(capacities))
    order = sorted(range(len(capacities)), key=lambda i: (-(quotas[i] - shares[i]), tie.index(i)))
    for i in order[: count - sum(shares)]:
        shares[i] += 1
    return shares


def _both_sides_brake(shares: list[int], capacities: list[int]) -> list[int]:
    """With two or more braking trials, train and test each get one: a test side without brake
    frames cannot measure ADR (recall of brake frames, paper §IV), a train side cannot learn it.
    The trial is taken from the unused bin first, else from the other side's surplus."""
    shares = list(shares)
    if sum(shares) < 2:
        return shares
    for side, other in ((0, 1), (1, 0)):
        if shares[side] == 0 and capacities[side] > 0:
            donor = 2 if shares[2] > 0 else other if shares[other] > 1 else None
            if donor is not None:
                shares[donor] -= 1
                shares[side] += 1
    return shares


def split_scenario(
    scenario: str, trials: Mapping[str, bool], n_train: int, n_test: int, seed: int
) -> dict[str, list[str]]:
    """Seeded, braking-stratified choice of train / test / unused trial ids for one scenario."""
    if n_train < 1 or n_test < 1:
        raise UserError(f"train and test must each be at least 1 trial, got {n_train} / {n_test}")
    if len(trials) < n_train + n_test:
        raise UserError(
            f"scenario {scenario!r} has {len(trials)} trials, fewer than the {n_train} train + "
            f"{n_test} test asked for; pass --train/--test that fit "
            f"(e.g. --train {max(1, len(trials) // 2)} "
            f"--test {max(1, len(trials) - len(trials) // 2)}), or --test-share 0.5 for "
            "scenarios of different sizes"
        )
    capacities = [n_train, n_test, len(trials) - n_train - n_test]
    braking = [t for t, b in trials.items() if b]
    steady = [t for t, b in trials.items() if not b]
    proportional = _largest_remainder(len(braking), capacities, _rng(seed, scenario, "ties"))
    shares_braking = _both_sides_brake(proportional, capacities)
    shares_steady = [c - s for c, s in zip(capacities, shares_braking)]
    chosen: dict[str, list[str]] = {b: [] for b in BINS}
    for name, stratum, shares in (
        ("braking", braking, shares_braking),
        ("steady", steady, shares_steady),
    ):
        pool = sorted(stratum)
        _rng(seed, scenario, name).shuffle(pool)
        start = 0
        for bin_name, n in zip(BINS, shares):
            chosen[bin_name] += pool[start : start + n]
            start += n
    return {b: sorted(v) for b, v in chosen.items()}


def shared_sizes(scenario: str, n: int, test_share: float) -> tuple[int, int]:
    """(train, test) for `n` trials with `test_share` of them tested: rounded half up (not to
    even, so 0.5 of 5 tests 3 as 0.5 of 3 tests 2), at least one on each side."""
    if n < 2:
        raise UserError(
            f"scenario {scenario!r} has {n} trial(s); --test-share needs at least 2 per "
            "scenario (one to train on, one to test)"
        )
    n_test = min(n - 1, max(1, math.floor(test_share * n + 0.5)))
    return n - n_test, n_test


def make_pin(
    trials: Mapping[str, Mapping[str, bool]],
    n_train: int,
    n_test: int,
    seed: int,
    test_share: float | None = None,
) -> dict:
    """The pin of a fresh split: `n_train` / `n_test` trials per scenario, or with `test_share`
    that share of each scenario tested (the pin then records the share, not the sizes)."""
    scenarios = {}
    for scenario, flags in trials.items():
        sizes = (
            (n_train, n_test)
            if test_share is None
            else shared_sizes(scenario, len(flags), test_share)
        )
        lists = split_scenario(scenario, flags, *sizes, seed)
        scenarios[scenario] = {**lists, "braking": sorted(t for t, b in flags.items() if b)}
    sizes_pinned = (
        {"train": n_train, "test": n_test}
        if test_share is None
        else {"train": None, "test": None, "test_share": test_share}
    )
    return {"format": pins.SPLIT_FORMAT, "seed": seed, **sizes_pinned, "scenarios": scenarios}


def resolve_pin(cfg: SplitConfig, rows: Iterable[Mapping]) -> dict:
    """Reuse the pin when there is one and it matches; else make and write it. Never re-split
    silently."""
    trials = trials_by_scenario(rows)
    if not trials:
        raise UserError(f"{cfg.dataset}: the manifest holds no samples to split")
    path = cfg.pin_path
    if path.exists() and not cfg.repin:
        pin = pins.read(path, pins.SPLIT_FORMAT)
        if conflicts := pins.parameter_conflicts(
            pin,
            {"seed": cfg.seed, "train": cfg.train, "test": cfg.test, "test_share": cfg.test_share},
        ):
            raise UserError(
                f"{path} pins a different split than asked: {'; '.join(conflicts)}; "
                "pass --repin to replace it"
            )
        if problems := pins.split_mismatch(pin, trials):
            raise UserError(
                f"{path} no longer matches the dataset: {'; '.join(problems)}; "
                "pass --repin to re-split"
            )
        return pin
    seed = DEFAULT_SEED if cfg.seed is None else cfg.seed
    n_train = DEFAULT_TRAIN if cfg.train is None else cfg.train
    n_test = DEFAULT_TEST if cfg.test is None else cfg.test
    pin = make_pin(trials, n_train, n_test, seed, cfg.test_share)
    pins.write(path, pin)
    return pin


def run(cfg: SplitConfig) -> dict:
    """Resolve the pin, build every asked case folder, probe case C if built; returns the pin."""
    if object_store.is_url(
        cfg.dataset
    ):  # staged locally, then published (docs/data-contract.md §5)
        if cfg.pin is not None and object_store.is_url(cfg.pin):
            raise UserError(
                f"{cfg.pin}: --pin names a local file; the dataset's own pin is kept in the dataset"
            )
        record = (
            cfg.as_record()
        )  # the case configs name the dataset as given, not the staging folder
        return object_store.staged(
            cfg.dataset,
            lambda staging: run_in(replace(cfg, dataset=staging), record),
            need_complete=True,
            command="mmcd-data split",
        )
    return run_in(cfg, cfg.as_record())


def run_in(cfg: SplitConfig, record: dict) -> dict:
    """`run` on the local dataset folder cfg.dataset; `record` goes into each case's config.json."""
    manifest_path = Path(cfg.dataset) / schema.MANIFEST
    if not manifest_path.exists():
        raise UserError(f"{manifest_path}: no manifest; run `mmcd-data ingest` first")
    # The dataset folder's lock, the one ingest takes (docs/reliability.md §7): split reads the
    # manifest and shards ingest rewrites, and writes the pin into the dataset.
    with writer_lock.held(cfg.dataset, "mmcd-data split"):
        rows = manifest.read_manifest(manifest_path)
        pin = resolve_pin(cfg, rows)
        layout = cases.ShardLayout.of_dataset(
            Path(cfg.dataset), cfg.samples_per_shard, cfg.min_shards
        )
        for name in cfg.cases:
            cases.build_case(
                cfg.dataset,
                schema.case(name),
                rows,
                pin,
                layout,
                config=record,
                targets=cfg.lidar_targets,
            )
        if cfg.probe_case:
            learnability.run(
                learnability.ProbeConfig(
                    dataset=Path(cfg.dataset), case=cfg.probe_case, seed=pin["seed"]
                )
            )
    return pin
