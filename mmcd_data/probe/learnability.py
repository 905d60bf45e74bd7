"""The learnability probe (`mmcd-data probe`): how predictable the brake label of a case folder is
from each input, and how much collaboration adds (README, "Learnability probe").

For each scenario, small standard classifiers are trained on the case's `train` split and scored
on its `test` split (the split is by trial, so no frame of a test trial is seen in training):

- `oracle`: the hazard actor's privileged state relative to the ego
  (`probe_features.ORACLE_FEATURES`) plus the ego's speed: how predictable the label is with perfect
  perception.
- `lidar_ego` / `lidar_collab`: a bird's-eye occupancy grid of above-ground LiDAR returns in the
  ego frame, of the ego alone / of the ego and every collaborator in the sample (moved into the
  ego frame with pose × lidar_mount, as paper §III-C does). The gap is what collaboration carries.
- `rgb_ego` / `rgb_collab`: the front camera image(s) averaged to a 16 × 12 colour grid, of the
  ego alone / of the ego and every collaborator slot seen in the train split, in a fixed order.
- `rgb_boxes`: ideal perception in those cameras — per slot, whether the hazard is in view and
  the centre of its projected box (the auxiliary targets, mmcd_data.dataset.view_targets), and the
  slot's pose in the ego frame: how learnable the label is from single RGB frames for a model
  that learns to see the hazard and knows where each view comes from (an upper bound: it is told
  which car is the hazard).

The perception probes get no ego speed: the MMCD decision model sees only sensor features
(paper §III-D), so neither does its probe. Every probe is reported with ADR (recall of brake
frames) and IR (accuracy) from `mmcd_data.report.metrics`, beside the test split's drive share (the
IR of never braking), and pooled over scenarios as `all`.

Classifiers (scikit-learn, a well-kept standard library; no tuning on the test split):
- oracle and rgb_boxes: `HistGradientBoostingClassifier` — the expert's rule (a predicted path
  conflict within a time-to-collision horizon) is a non-linear function of a few features, which
  shallow boosted trees fit without feature engineering; no early stopping, so no random validation
  split.
- LiDAR and RGB: L2 `LogisticRegression` (a linear probe, the usual measure of what a
  representation makes linearly decodable) on the raw features, which share one unit per probe
  (log counts, intensities): standardising would blow up rarely hit far cells into noise as
  loud as the hazard's. C is chosen from `C_GRID` by leave-trials-out cross-validation on the
  train split (`choose_c`), never on the test split; lbfgs is deterministic.
Class balance: brake frames are 5–40 % of a scenario, so every classifier weighs the classes
inversely to their train-split frequency (`class_weight="balanced"`); without it the probes
learn "never brake" and score the drive share as IR with ADR 0. The decision threshold is 0.5.

Deterministic: samples are read in key order, estimators get `random_state=seed`, and
`probe.json` (sorted keys, metrics rounded to 4 decimals, no timestamps) is written atomically.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.model_selection import GroupKFold
from threadpoolctl import threadpool_limits

from mmcd_data import schema
from mmcd_data.dataset import manifest, sample_meta, view_targets
from mmcd_data.errors import DataError, UserError
from mmcd_data.io import object_store, progress
from mmcd_data.io.atomic import write_json
from mmcd_data.probe import card_section
from mmcd_data.probe.features import (
    ORACLE_FEATURES,
    GridSpec,
    lidar_grids,
    oracle_features,
    rgb_box_slots,
    rgb_slots,
)
from mmcd_data.report.metrics import accident_detection_rate, balanced_accuracy, imitation_rate
from mmcd_data.report.missing import is_missing
from mmcd_data.split import cases

PROBE_FORMAT = "mmcd.probe/1"
PROBE_FILE = "probe.json"  # in the case folder by default
DEFAULT_CASE = "C"
PROBES = ("oracle", "lidar_ego", "lidar_collab", "rgb_ego", "rgb_collab", "rgb_boxes")
TREE_PROBES = ("oracle", "rgb_boxes")  # gradient-boosted trees; the others are linear
C_GRID = (0.001, 0.01, 0.1, 1.0)  # inverse L2 strengths the linear probes choose from, ascending
LINEAR_C = 0.01  # the choice where the train split is too small to cross-validate
CV_FOLDS = 3
DIGITS = 4


@dataclass(frozen=True)
class ProbeConfig:
    """`mmcd-data probe DATASET [--case C] [--seed S] [--out FILE]`."""

    dataset: Path | str  # a folder, or an s3:// URL (docs/data-contract.md §5)
    case: str = DEFAULT_CASE
    seed: int = 0
    out: Path | None = None  # default: DATASET/cases/CASE/probe.json
    write_cards: bool = True  # the "## Probe" section of the case card and of the dataset card
    grid: GridSpec = field(default_factory=GridSpec)

    @property
    def case_dir(self) -> Path:
        return Path(self.dataset) / schema.CASES_DIR / schema.case(self.case).folder

    @property
    def out_path(self) -> Path:
        return Path(self.out) if self.out is not None else self.case_dir / PROBE_FILE

    @property
    def out_named(self) -> str:
        """probe.json as messages name it: `out_path`, or its URL in an s3:// dataset."""
        if self.out is not None or not object_store.is_url(self.dataset):
            return str(self.out_path)
        folder = schema.case(self.case).folder
        return object_store.join(self.dataset, f"{schema.CASES_DIR}/{folder}/{PROBE_FILE}")

    @property
    def writes_dataset(self) -> bool:
        """Whether the run writes into the dataset: probe.json in the case folder, the cards."""
        return self.out is None or self.write_cards


# --- Reading: one pass over the case's shards, every probe's features at once ------------------
@dataclass
class Table:
    """Per-frame features and labels of one split of one scenario, in key order."""

    keys: list[str] = field(default_factory=list)
    brake: list[int] = field(default_factory=list)
    trial_ids: list[str] = field(
        default_factory=list
    )  # per frame, the groups of the cross-validation
    hazard: list[bool] = field(default_factory=list)
    features: dict[str, list[np.ndarray]] = field(default_factory=lambda: defaultdict(list))

    def matrix(self, probe: str) -> np.ndarray:
        return np.stack(self.features[probe]) if self.features[probe] else np.zeros((0, 0))


def read_case(case_dir: Path) -> list[dict]:
    """The case folder's manifest rows; a one-line error if there is no case folder."""
    manifest_path = case_dir / schema.MANIFEST
    if not manifest_path.exists():
        raise UserError(
            f"{case_dir}: no case folder (no {schema.MANIFEST}); "
            "run `mmcd-data split DATASET --case ...` first"
        )
    return manifest.read_manifest(manifest_path)


def frame_meta(sample: Mapping, where: str) -> dict:
    """meta.json of a sample, checked for the fields every probe needs."""
    meta = sample_meta.decode(sample.get(schema.MEMBER_META), where)
    try:
        (
            int(meta[schema.META_BRAKE]),
            str(meta[schema.META_SCENARIO]),
            str(meta[schema.META_TRIAL_ID]),
        )
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(
            where, f"{schema.MEMBER_META} lacks brake / scenario / trial_id ({e})"
        ) from None
    return meta


def rgb_agent_slots(rows: list[Mapping]) -> list[str]:
    """Ego first, then every collaborator seen in the train split, in schema order."""
    seen = {a for r in rows if str(r["shard"]).startswith("train/") for a in r["agents"]}
    return sorted(seen | {schema.EGO}, key=schema.agent_sort_key)


def collect(
    case_dir: Path, rows: list[Mapping], wanted: frozenset[str], grid: GridSpec
) -> dict[tuple[str, str], Table]:
    """(split, scenario) → Table of every wanted probe's features, from one pass over the shards."""
    slots = rgb_agent_slots(rows)
    split_of = {r["key"]: row_split(r) for r in rows}
    tables: dict[tuple[str, str], Table] = defaultdict(Table)
    samples = progress.bar(
        cases.read_samples(case_dir, rows),
        total=len(rows),
        desc=f"probe {case_dir.name}",
        unit="sample",
    )
    for sample in samples:
        where = f"{case_dir}/{sample['__key__']}"
        meta = frame_meta(sample, where)
        table = tables[(split_of[sample["__key__"]], str(meta[schema.META_SCENARIO]))]
        table.keys.append(sample["__key__"])
        table.brake.append(int(meta[schema.META_BRAKE]))
        table.trial_ids.append(str(meta[schema.META_TRIAL_ID]))
        table.hazard.append(bool(meta.get(schema.META_HAZARD_ACTOR)))
        add_features(table, sample, meta, wanted, slots, grid, where)
    return dict(tables)


def row_split(row: Mapping) -> str:
    return str(row["shard"]).split("/", 1)[0]


def add_features(
    table: Table,
    sample: Mapping,
    meta: Mapping,
    wanted: frozenset[str],
    slots: list[str],
    grid: GridSpec,
    where: str,
) -> None:
    if "oracle" in wanted:
        table.features["oracle"].append(oracle_features(meta, where))
    if wanted & {"lidar_ego", "lidar_collab"}:
        ego, collab = lidar_grids(sample, meta, grid, where)
        table.features["lidar_ego"].append(ego)
        table.features["lidar_collab"].append(collab)
    if "rgb_ego" in wanted:
        table.features["rgb_ego"].append(rgb_slots(sample, [schema.EGO], grid, where))
    if "rgb_collab" in wanted:
        table.features["rgb_collab"].append(rgb_slots(sample, slots, grid, where))
    if "rgb_boxes" in wanted:
        table.features["rgb_boxes"].append(rgb_box_slots(sample, meta, slots, where))


# --- Which probes a case allows ----------------------------------------------------------------
def skipped_by_case(case: schema.Case) -> dict[str, str]:
    """probe → why the case cannot run it (a modality masked in train or test, or no
    collaborators)."""
    out = {}
    for modality, names in (
        (schema.MODALITY_LIDAR, ("lidar_ego", "lidar_collab")),
        (schema.MODALITY_RGB, ("rgb_ego", "rgb_collab", "rgb_boxes")),
    ):
        for split in schema.SPLITS:
            if modality not in case.modalities(split):
                out.update(
                    dict.fromkeys(
                        names, f"case {case.folder} has no {modality} in its {split} split"
                    )
                )
    if case.solo:
        out.setdefault("lidar_collab", f"case {case.folder} keeps the ego only")
        out.setdefault("rgb_collab", f"case {case.folder} keeps the ego only")
    return out


# --- Fitting and scoring -----------------------------------------------------------------------
def oracle_classifier(seed: int) -> HistGradientBoostingClassifier:
    return HistGradientBoostingClassifier(
        max_iter=200,
        learning_rate=0.1,
        max_leaf_nodes=15,
        early_stopping=False,
        class_weight="balanced",
        random_state=seed,
    )


def linear_classifier(c: float, seed: int) -> LogisticRegression:
    return LogisticRegression(C=c, class_weight="balanced", max_iter=3000, random_state=seed)


def choose_c(x: np.ndarray, brake: np.ndarray, groups: np.ndarray, seed: int) -> float:
    """The L2 strength of a linear probe, by leave-trials-out cross-validation on the train split
    (GroupKFold by trial, so no trial is on both sides of a fold); LINEAR_C when the train split
    has too few trials, or a fold whose training part has one class."""
    n_folds = min(CV_FOLDS, len(set(groups)))
    if n_folds < 2:
        return LINEAR_C
    folds = list(GroupKFold(n_splits=n_folds).split(x, brake, groups))
    if any(len(set(brake[fit])) < 2 for fit, _ in folds):
        return LINEAR_C
    scores = []
    for c in C_GRID:
        predicted = np.zeros(len(brake), dtype=bool)
        for fit, held in folds:
            predicted[held] = (
                linear_classifier(c, seed).fit(x[fit], brake[fit]).predict_proba(x[held])[:, 1]
                >= 0.5
            )
        scores.append(balanced_accuracy(predicted, brake))
    return C_GRID[
        int(np.argmax(scores))
    ]  # ties: the strongest regularisation (C_GRID is ascending)


def skip_reason(probe: str, train: Table, test: Table) -> str | None:
    if not train.keys or not test.keys:
        return f"the {'train' if not train.keys else 'test'} split has no frames of this scenario"
    if probe in TREE_PROBES and not any(train.hazard):
        return f"no {schema.META_HAZARD_ACTOR!r} ground truth in the train split's meta.json"
    if len(set(train.brake)) < 2:
        return "the train split has a single class (all frames brake or none does)"
    return None


def fit_predict(probe: str, train: Table, test: Table, seed: int) -> tuple[np.ndarray, dict]:
    """Test predictions of `probe` trained on `train`, and the settings chosen on the train
    split."""
    x, brake = train.matrix(probe), np.asarray(train.brake)
    if probe in TREE_PROBES:
        model, chosen = oracle_classifier(seed), {}
    else:
        c = choose_c(x, brake, np.asarray(train.trial_ids), seed)
        model, chosen = linear_classifier(c, seed), {"C": c}
    model.fit(x, brake)
    return model.predict_proba(test.matrix(probe))[:, 1] >= 0.5, chosen


def score(predicted: np.ndarray, brake: list[int]) -> dict:
    return {
        "adr": rounded(accident_detection_rate(predicted, brake)),
        "ir": rounded(imitation_rate(predicted, brake)),
    }


def rounded(x: float) -> float | None:
    return None if is_missing(x) else round(float(x), DIGITS)


def split_summary(table: Table) -> dict:
    n = len(table.brake)
    return {
        "frames": n,
        "brake_frames": int(sum(table.brake)),
        "trials": len(set(table.trial_ids)),
        "frames_with_hazard_actor": int(sum(table.hazard)),
        "drive_share": rounded(1 - sum(table.brake) / n) if n else None,
    }


def probe_scenario(
    train: Table, test: Table, skipped: Mapping[str, str], seed: int
) -> tuple[dict, dict]:
    """(result entry of the scenario, probe → test predictions of the probes that ran)."""
    results, predictions = {}, {}
    for probe in PROBES:
        reason = skipped.get(probe) or skip_reason(probe, train, test)
        if reason:
            results[probe] = {"adr": None, "ir": None, "skipped": reason}
            continue
        predictions[probe], chosen = fit_predict(probe, train, test, seed)
        results[probe] = {**score(predictions[probe], test.brake), **chosen}
    entry = {"train": split_summary(train), "test": split_summary(test), "probes": results}
    return entry, predictions


def pooled(
    entries: Mapping[str, dict], predictions: Mapping[str, dict], tests: Mapping[str, Table]
) -> dict:
    """The `all` row: every scenario's test predictions together (probes that ran everywhere)."""
    brake = [b for sc in entries for b in tests[sc].brake]
    out = {}
    for probe in PROBES:
        if all(probe in predictions[sc] for sc in entries) and entries:
            out[probe] = score(np.concatenate([predictions[sc][probe] for sc in entries]), brake)
        else:
            out[probe] = {"adr": None, "ir": None, "skipped": "not run in every scenario"}
    summary = {
        "frames": len(brake),
        "brake_frames": int(sum(brake)),
        "drive_share": rounded(1 - sum(brake) / len(brake)) if brake else None,
    }
    return {"test": summary, "probes": out}


def probe_tables(tables: Mapping[tuple[str, str], Table], case: schema.Case, seed: int) -> dict:
    skipped = skipped_by_case(case)
    scenarios = sorted({sc for _, sc in tables})
    entries, predictions, tests = {}, {}, {}
    for sc in scenarios:
        train, test = tables.get(("train", sc), Table()), tables.get(("test", sc), Table())
        entries[sc], predictions[sc] = probe_scenario(train, test, skipped, seed)
        tests[sc] = test
    return {"scenarios": entries, "all": pooled(entries, predictions, tests)}


LINEAR_DESCRIPTION = (
    f"sklearn LogisticRegression(class_weight=balanced), C in {list(C_GRID)} chosen by "
    f"{CV_FOLDS}-fold leave-trials-out cross-validation on the train split (balanced accuracy)"
)


def describe(cfg: ProbeConfig) -> dict:
    g = cfg.grid
    return {
        "oracle": {
            "classifier": "sklearn HistGradientBoostingClassifier(max_iter=200, max_leaf_nodes=15, "
            "class_weight=balanced)",
            "features": list(ORACLE_FEATURES),
        },
        "lidar": {
            "classifier": LINEAR_DESCRIPTION,
            "features": f"log(1 + above-ground returns) per {g.cell_m:g} m cell, ego base_link, "
            f"x {g.x_min:g}…{g.x_max:g} m, y {g.y_min:g}…{g.y_max:g} m, "
            f"z {g.z_min:g}…{g.z_max:g} m",
            "agents": {
                "lidar_ego": "ego",
                "lidar_collab": "ego + every collaborator in the sample",
            },
        },
        "rgb": {
            "classifier": LINEAR_DESCRIPTION,
            "features": f"front camera area-averaged to {g.image_w}×{g.image_h}×3 in [0, 1], "
            "+ a presence flag",
            "agents": {
                "rgb_ego": "ego",
                "rgb_collab": "ego + each collaborator slot seen in train, fixed order",
            },
        },
        "rgb_boxes": {
            "classifier": "as oracle",
            "features": "per RGB slot: present, hazard in view (≥ "
            f"{view_targets.MIN_PIXELS} px), its projected box centre (u, v) in [0, 1], "
            "the slot's x, y, cos yaw, sin yaw in the ego frame",
        },
        "threshold": 0.5,
    }


def run(cfg: ProbeConfig) -> dict:
    """Probe the case folder, write probe.json (atomically) and the cards' Probe section. An
    s3:// dataset is probed in a local copy: staged and published under the prefix's writer
    lease when the run writes into it (probe.json, the cards), else read from the cache."""
    if not object_store.is_url(cfg.dataset):
        return run_local(cfg)
    if cfg.out is not None and object_store.is_url(cfg.out):
        raise UserError(
            f"{cfg.out}: --out names a local file; without it probe.json goes into the dataset"
        )
    if not cfg.writes_dataset:
        return run_local(replace(cfg, dataset=object_store.readable_folder(cfg.dataset)))
    return object_store.staged(
        cfg.dataset,
        lambda staging: run_local(replace(cfg, dataset=staging)),
        need_complete=True,
        command="mmcd-data probe",
    )


def run_local(cfg: ProbeConfig) -> dict:
    """`run` on the local dataset folder cfg.dataset."""
    if not Path(cfg.dataset).is_dir():
        raise UserError(f"{cfg.dataset}: not a dataset folder")
    case = schema.case(cfg.case)
    rows = read_case(cfg.case_dir)
    skipped = skipped_by_case(case)
    wanted = frozenset(p for p in PROBES if p not in skipped)
    tables = collect(cfg.case_dir, rows, wanted, cfg.grid)
    # One BLAS / OpenMP thread: the fits are small, and many threads on a shared 2-core machine
    # were measured 10× slower than one (BENCHMARKS.md); one thread also fixes the summation order.
    with threadpool_limits(limits=1):
        measured = probe_tables(tables, case, cfg.seed)
    result = {
        "format": PROBE_FORMAT,
        "case": case.folder,
        "seed": cfg.seed,
        "probes": describe(cfg),
        **measured,
    }
    write_json(cfg.out_path, result)
    if cfg.write_cards:
        for folder in (cfg.case_dir, Path(cfg.dataset)):
            card_section.write_probe_section(folder / schema.DATASET_CARD, result)
    return result


def format_result(result: Mapping) -> str:
    """A terminal table: one line per scenario, ADR / IR of every probe."""
    header = f"{'scenario':<20} {'test':>5} {'drive':>6}  " + "  ".join(f"{p:>13}" for p in PROBES)
    lines = [f"case {result['case']}, seed {result['seed']}: ADR / IR on the test split", header]
    for name, entry in [*result["scenarios"].items(), ("all", result["all"])]:
        share = entry["test"]["drive_share"]
        cells = "  ".join(f"{card_section.cell(entry['probes'][p]):>13}" for p in PROBES)
        lines.append(
            f"{name:<20} {entry['test']['frames']:>5} "
            f"{'—' if share is None else f'{share:.3f}':>6}  {cells}"
        )
    return "\n".join(lines)
