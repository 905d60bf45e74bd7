"""Placeholder until its module lands; replaced by the owner of this file."""

import typer


def fit() -> None:
    """Not built yet."""
    raise typer.Exit(3)


def evaluate() -> None:
    """Not built yet."""
    raise typer.Exit(3)


def reproduce() -> None:
    """Not built yet."""
    raise typer.Exit(3)
