"""Errors on the command line: bad input is one line, a bug keeps its traceback
(docs/reliability.md §1).

- `UserError` (a bad request: a setting, a folder, a checkpoint) and `DataError` (bad input data,
  naming the file) print `error: ...` as one line on stderr and exit with code 2; so do
  `FileNotFoundError` and `PermissionError`, whose message names the path the user gave.
- Anything else is a bug or a failure nobody foresaw: it is not caught, so Python prints its
  traceback (exit code 1) and it can be reported and fixed rather than read as bad input.
- `MMCD_DEBUG=1` prints the traceback of the expected errors too, before their line.
"""

from __future__ import annotations

import contextlib
import os
import sys
import traceback
from collections.abc import Iterator

import typer

from mmcd_data.errors import (
    DataError,
    UserError,
)  # UserError re-exported: the CLI reports it, the library raises it

__all__ = ["DEBUG_ENV", "UserError", "one_line_errors"]

DEBUG_ENV = "MMCD_DEBUG"
EXPECTED = (UserError, DataError, FileNotFoundError, PermissionError)


def debugging() -> bool:
    return os.environ.get(DEBUG_ENV, "").strip() not in ("", "0")


@contextlib.contextmanager
def one_line_errors() -> Iterator[None]:
    try:
        yield
    except EXPECTED as e:
        if debugging():
            traceback.print_exc()
        print(f"error: {e}", file=sys.stderr)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        print("interrupted: no partial output was kept", file=sys.stderr)
        raise typer.Exit(130) from None
