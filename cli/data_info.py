"""`mmcd-data info`: thin wrapper over mmcd_data.info."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.errors import one_line_errors


def info(dataset: Path = typer.Argument(..., help="dataset folder to describe")) -> None:
    """Print a table of what the dataset holds: per scenario and per case."""
    from mmcd_data.info import InfoConfig, run

    with one_line_errors():
        run(InfoConfig(dataset=dataset))
