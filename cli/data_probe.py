"""`mmcd-data probe`: thin wrapper over mmcd_data.probe.learnability."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.command import progress_option
from cli.dataset_paths import dataset_argument
from cli.defaults import declared

PROBE = "mmcd_data.probe.learnability"  # read from its source: importing it loads scikit-learn


def _default(field: str):
    return declared(PROBE, f"ProbeConfig.{field}")


# One docstring line: typer's command list shows its line breaks as they are.
def probe(
    dataset: str = dataset_argument("dataset made by `mmcd-data ingest` and `split`"),
    case: str = typer.Option(
        _default("case"),
        "--case",
        help="case folder to probe (train on its train split, score on test)",
    ),
    seed: int = typer.Option(_default("seed"), "--seed", help="seed of the classifiers"),
    out: Path | None = typer.Option(
        _default("out"),
        "--out",
        show_default="DATASET/cases/CASE/probe.json",
        help="probe.json to write (a local file)",
    ),
    cards: bool = typer.Option(
        _default("write_cards"),
        "--cards/--no-cards",
        help="write the Probe section of the case and dataset cards",
    ),
    progress: bool | None = progress_option(),
) -> None:
    """Learnability probe per scenario: oracle, LiDAR and RGB, ego-only vs collaborative."""
    from mmcd_data.probe.learnability import ProbeConfig, format_result, run

    cfg = ProbeConfig(dataset=dataset, case=case, seed=seed, out=out, write_cards=cards)
    result = run(cfg)
    print(format_result(result))
    print(f"wrote {cfg.out_named}")
