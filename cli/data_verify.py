"""`mmcd-data verify`: thin wrapper over mmcd_data.verify."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from cli.errors import UserError, one_line_errors


def verify(
    dataset: str = typer.Argument(..., help="dataset folder or s3://bucket/prefix to check"),
) -> None:
    """Re-hash shards, check tar structure, MCAP CRCs and case masks; exit 1 naming each problem."""
    from mmcd_data.object_store import is_url
    from mmcd_data.verify import verify as verify_dataset

    with one_line_errors():
        if not is_url(dataset) and not Path(dataset).is_dir():
            raise UserError(f"{dataset}: not a folder")
        problems = verify_dataset(dataset)
    for p in problems:
        print(p, file=sys.stderr)
    if problems:
        print(f"{dataset}: {len(problems)} problem(s)", file=sys.stderr)
        raise typer.Exit(1)
    print(f"{dataset}: ok")
