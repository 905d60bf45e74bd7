"""Placeholder until its module lands; replaced by the owner of this file."""

import typer


def split() -> None:
    """Not built yet."""
    raise typer.Exit(3)


def verify() -> None:
    """Not built yet."""
    raise typer.Exit(3)


def info() -> None:
    """Not built yet."""
    raise typer.Exit(3)
