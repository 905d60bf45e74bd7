"""`mmcd-data probe`: thin wrapper over mmcd_data.probe."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.errors import one_line_errors


def probe(
    dataset: Path = typer.Argument(..., help="dataset folder made by `mmcd-data ingest` and `split`"),
    case: str = typer.Option("C", "--case", help="case folder to probe (train on its train split, score on test)"),
    seed: int = typer.Option(0, "--seed", help="seed of the classifiers"),
    out: Path = typer.Option(None, "--out", help="probe.json to write (default DATASET/cases/CASE/probe.json)"),
    cards: bool = typer.Option(True, "--cards/--no-cards", help="write the Probe section of the case and dataset cards"),
) -> None:
    """Learnability probe per scenario: oracle, LiDAR and RGB probes, ego-only vs collaborative (ADR / IR)."""
    from mmcd_data.probe import ProbeConfig, format_result, run

    with one_line_errors():
        cfg = ProbeConfig(dataset=dataset, case=case, seed=seed, out=out, write_cards=cards)
        result = run(cfg)
        print(format_result(result))
        print(f"wrote {cfg.out_path}")
