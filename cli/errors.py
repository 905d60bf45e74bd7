"""One-line errors for the command line: bad input exits non-zero with a message naming the problem."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

import typer

from mmcd_data.errors import DataError, UserError  # UserError re-exported: the CLI reports it, the library raises it

__all__ = ["UserError", "one_line_errors"]


@contextlib.contextmanager
def one_line_errors() -> Iterator[None]:
    try:
        yield
    except (UserError, DataError, FileNotFoundError, PermissionError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        print("interrupted: no partial output was kept", file=sys.stderr)
        raise typer.Exit(130) from None
