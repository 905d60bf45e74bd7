"""`mmcd-data split`: thin wrapper over mmcd_data.split."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.errors import UserError, one_line_errors
from mmcd_data import schema


# One docstring line: typer's command list shows its line breaks as they are.
def split(
    dataset: str = typer.Argument(
        ..., help="dataset folder or s3://bucket/prefix made by `mmcd-data ingest`"
    ),
    case: list[str] = typer.Option([], "--case", help="case to build: A, B, C or D (repeatable)"),
    solo: bool = typer.Option(
        False, "--solo", help="build the non-collaborative -solo variant (ego members only)"
    ),
    all_cases: bool = typer.Option(
        False, "--all", help="build all eight cases: A-D, collaborative and solo"
    ),
    seed: int = typer.Option(None, "--seed", help="split seed (default: the pinned one, or 0)"),
    train: int = typer.Option(
        None, "--train", help="train trials per scenario (default: pinned, or 12)"
    ),
    test: int = typer.Option(
        None, "--test", help="test trials per scenario (default: pinned, or 12)"
    ),
    pin: Path = typer.Option(
        None, "--pin", help="split pin to reuse or write (default DATASET/manifests/split.json)"
    ),
    repin: bool = typer.Option(False, "--repin", help="replace an existing pin with a fresh split"),
    samples_per_shard: int = typer.Option(
        None,
        "--samples-per-shard",
        help="most samples per case shard (default: the dataset's, else 100)",
    ),
    min_shards: int = typer.Option(
        None,
        "--min-shards",
        help="fewest shards per split and scenario (default: the dataset's, else 8)",
    ),
    probe: bool = typer.Option(
        True,
        "--probe/--no-probe",
        help="after building case C, run `mmcd-data probe` on it (probe.json, card section)",
    ),
) -> None:
    """Split by trial per scenario (seeded, stratified, pinned) and build the case folders."""
    from mmcd_data.object_store import join
    from mmcd_data.pins import SPLIT_PIN_FILE
    from mmcd_data.split import SplitConfig, run

    with one_line_errors():
        if all_cases and (case or solo):
            raise UserError(
                "--all builds every case, solo ones included; drop --case/--solo or --all"
            )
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
            pin=pin,
            repin=repin,
            samples_per_shard=samples_per_shard,
            min_shards=min_shards,
            probe=probe,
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
