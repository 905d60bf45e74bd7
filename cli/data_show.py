"""`mmcd-data show`: a contact sheet PNG of one frame of a trial."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cli.errors import UserError


# One docstring line: typer's command list shows its line breaks as they are.
def show(
    trial: Annotated[str, typer.Argument(help="trial .mcap in the mmcd profile")],
    out: Annotated[str, typer.Option("--out", help="PNG to write")],
    frame: Annotated[
        int | None,
        typer.Option(
            "--frame",
            show_default="the first brake frame, else the middle one",
            help="frame index",
        ),
    ] = None,
) -> None:
    """Contact sheet: every agent's camera, all LiDAR from above, the brake timeline."""
    from mmcd_data.inspect.show import ShowConfig, run

    # a trial file, not a dataset: no s3:// here. A file that is not there is bad usage (exit 2);
    # a file that is there but is not a readable trial is a DataError, an input refused (exit 1).
    if not Path(trial).is_file():
        raise UserError(f"{trial}: no such trial file")
    path = run(ShowConfig(trial=trial, out=out, frame=frame))
    typer.echo(f"wrote {path}")
