"""`mmcd-data split`: thin wrapper over mmcd_data.split.trials."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.command import progress_option
from cli.dataset_paths import dataset_argument
from cli.defaults import declared
from cli.errors import UserError
from mmcd_data import schema

SPLIT = "mmcd_data.split.trials"  # read from their sources: importing split loads scikit-learn
CASES = "mmcd_data.split.cases"
PINNED = "the pinned one, else {}"  # a pin, when the dataset has one, decides
DATASETS = "the dataset's, else {}"  # the dataset's own (its ingest config) decides


# One docstring line: typer's command list shows its line breaks as they are.
def split(
    dataset: str = dataset_argument("dataset made by `mmcd-data ingest`"),
    case: list[str] = typer.Option([], "--case", help="case to build: A, B, C or D (repeatable)"),
    solo: bool = typer.Option(
        False, "--solo", help="build the non-collaborative -solo variant (ego members only)"
    ),
    all_cases: bool = typer.Option(
        False, "--all", help="build all eight cases: A-D, collaborative and solo"
    ),
    seed: int | None = typer.Option(
        None,
        "--seed",
        show_default=PINNED.format(declared(SPLIT, "DEFAULT_SEED")),
        help="split seed",
    ),
    train: int | None = typer.Option(
        None,
        "--train",
        show_default=PINNED.format(declared(SPLIT, "DEFAULT_TRAIN")),
        help="train trials per scenario",
    ),
    test: int | None = typer.Option(
        None,
        "--test",
        show_default=PINNED.format(declared(SPLIT, "DEFAULT_TEST")),
        help="test trials per scenario",
    ),
    test_share: float | None = typer.Option(
        declared(SPLIT, "SplitConfig.test_share"),
        "--test-share",
        help="instead of --train/--test: this share of each scenario's trials is test "
        "(rounded half up, one trial each side at least), for scenarios of different sizes",
    ),
    pin: Path | None = typer.Option(
        None,
        "--pin",
        show_default="DATASET/manifests/split.json",
        help="split pin to reuse or write (a local file)",
    ),
    repin: bool = typer.Option(False, "--repin", help="replace an existing pin with a fresh split"),
    samples_per_shard: int | None = typer.Option(
        None,
        "--samples-per-shard",
        show_default=DATASETS.format(declared(CASES, "ShardLayout.samples_per_shard")),
        help="most samples per case shard",
    ),
    min_shards: int | None = typer.Option(
        None,
        "--min-shards",
        show_default=DATASETS.format(declared(CASES, "ShardLayout.min_shards")),
        help="fewest shards per split and scenario",
    ),
    probe: bool = typer.Option(
        declared(SPLIT, "SplitConfig.probe"),
        "--probe/--no-probe",
        help="after building case C, run `mmcd-data probe` on it (probe.json, card section)",
    ),
    lidar_targets: bool = typer.Option(
        declared(SPLIT, "SplitConfig.lidar_targets"),
        "--lidar-targets/--no-lidar-targets",
        help="derive training targets from each sample's LiDAR (per-camera depth, a bird's-eye "
        "occupancy grid) into the train shards of every case with RGB",
    ),
    progress: bool | None = progress_option(),
) -> None:
    """Split by trial per scenario (seeded, stratified, pinned) and build the case folders."""
    from mmcd_data.io.object_store import join
    from mmcd_data.split.pins import SPLIT_PIN_FILE
    from mmcd_data.split.trials import SplitConfig, run

    if all_cases and (case or solo):
        raise UserError("--all builds every case, solo ones included; drop --case/--solo or --all")
    if solo and not case:
        raise UserError("--solo needs --case A|B|C|D")
    folders = (
        tuple(c.folder for c in schema.ALL_CASES)
        if all_cases
        else tuple(schema.case(name, solo).folder for name in case)
    )
    cfg = SplitConfig(
        dataset=dataset,
        cases=folders,
        seed=seed,
        train=train,
        test=test,
        test_share=test_share,
        pin=pin,
        repin=repin,
        samples_per_shard=samples_per_shard,
        min_shards=min_shards,
        probe=probe,
        lidar_targets=lidar_targets,
    )
    pinned = run(cfg)
    for scenario, lists in pinned["scenarios"].items():
        counts = ", ".join(f"{len(lists[side])} {side}" for side in ("train", "test", "unused"))
        print(f"{scenario}: {counts} trials")
    pin_shown = (
        cfg.pin_path if pin is not None else join(dataset, SPLIT_PIN_FILE)
    )  # a URL stays a URL
    print(f"split pinned in {pin_shown}" + (f"; built {', '.join(folders)}" if folders else ""))
    if cfg.probe_case:
        from mmcd_data.probe.learnability import PROBE_FILE

        probe_file = f"{schema.CASES_DIR}/{schema.case(cfg.probe_case).folder}/{PROBE_FILE}"
        print(f"probe of case {cfg.probe_case}: {join(dataset, probe_file)}")
