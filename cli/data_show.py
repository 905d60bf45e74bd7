"""`mmcd-data show`: a contact sheet PNG of one frame of a trial."""

from __future__ import annotations

from typing import Annotated

import typer

from cli.errors import UserError, one_line_errors
from mmcd_data.errors import DataError


# One docstring line: typer's command list shows its line breaks as they are.
def show(
    trial: Annotated[str, typer.Argument(help="trial .mcap in the mmcd profile")],
    out: Annotated[str, typer.Option("--out", help="PNG to write")],
    frame: Annotated[
        int | None,
        typer.Option("--frame", help="frame index (default: first brake frame, else middle)"),
    ] = None,
) -> None:
    """Contact sheet: every agent's camera, all LiDAR from above, the brake timeline."""
    from mmcd_data.show import ShowConfig, run

    with one_line_errors():
        try:
            path = run(ShowConfig(trial=trial, out=out, frame=frame))
        except DataError as e:
            raise UserError(str(e)) from None
        typer.echo(f"wrote {path}")
