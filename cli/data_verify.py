"""`mmcd-data verify`: thin wrapper over mmcd_data.inspect.verify."""

from __future__ import annotations

import sys

import typer

from cli.command import progress_option
from cli.dataset_paths import dataset_argument
from cli.errors import REFUSED


def verify(
    dataset: str = dataset_argument("dataset to check"),
    progress: bool | None = progress_option(),
) -> None:
    """Re-hash shards, check tar structure, MCAP CRCs and case masks; exit 1 naming each problem."""
    from mmcd_data.inspect.verify import verify as verify_dataset

    problems = verify_dataset(dataset)
    for p in problems:
        print(p, file=sys.stderr)
    if problems:
        print(f"{dataset}: {len(problems)} problem(s)", file=sys.stderr)
        raise typer.Exit(REFUSED)
    print(f"{dataset}: ok")
