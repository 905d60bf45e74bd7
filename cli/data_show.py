"""Placeholder until its module lands; replaced by the owner of this file."""

import typer


def show() -> None:
    """Not built yet."""
    raise typer.Exit(3)
