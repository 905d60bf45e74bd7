"""`mmcd-data probe`: thin wrapper over mmcd_data.probe.learnability."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.defaults import given
from cli.errors import one_line_errors


# One docstring line: typer's command list shows its line breaks as they are.
def probe(
    dataset: Path = typer.Argument(
        ..., help="dataset folder made by `mmcd-data ingest` and `split`"
    ),
    case: str | None = typer.Option(
        None,
        "--case",
        help="case folder to probe (train on its train split, score on test) "
        "(default: ProbeConfig.case)",
    ),
    seed: int | None = typer.Option(
        None, "--seed", help="seed of the classifiers (default: ProbeConfig.seed)"
    ),
    out: Path = typer.Option(
        None, "--out", help="probe.json to write (default DATASET/cases/CASE/probe.json)"
    ),
    cards: bool | None = typer.Option(
        None,
        "--cards/--no-cards",
        show_default=False,
        help="write the Probe section of the case and dataset cards (default: on)",
    ),
) -> None:
    """Learnability probe per scenario: oracle, LiDAR and RGB, ego-only vs collaborative."""
    from mmcd_data.probe.learnability import ProbeConfig, format_result, run

    with one_line_errors():
        cfg = ProbeConfig(
            dataset=dataset, **given(case=case, seed=seed, out=out, write_cards=cards)
        )
        result = run(cfg)
        print(format_result(result))
        print(f"wrote {cfg.out_path}")
