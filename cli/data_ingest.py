"""Placeholder until its module lands; replaced by the owner of this file."""

import typer


def ingest() -> None:
    """Not built yet."""
    raise typer.Exit(3)
