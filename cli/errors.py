"""Errors on the command line and the exit codes they give (docs/cli.md §5, docs/reliability.md
§1): bad input is one line on stderr, a bug keeps its traceback.

- 0: success.
- 1 (`REFUSED`): a check failed or an input was refused: `verify` found problems, a `DataError`
  (bad input data, naming the file), an `InputRefused` (e.g. ingest with every source
  quarantined).
- 2 (`USAGE`): bad usage: a `UserError` (a bad setting, folder or checkpoint), a path the user
  named that is not there (`FileNotFoundError`; `PermissionError` with it), and click's own usage
  errors (an unknown option, a bad value), which give 2 already.
- 70 (`BUG`): anything else, a bug: its traceback, then one line saying so. 70 is EX_SOFTWARE of
  sysexits(3), "internal software error"; not 1, so a script or a CI job can tell "mmcd refused
  my data" from "mmcd crashed", which Python's own 1 for an uncaught exception would blur.
- 130: interrupted (Ctrl-C), as a shell reports SIGINT.

`MMCD_DEBUG=1` prints the traceback of the one-line errors too, before their line.
"""

from __future__ import annotations

import contextlib
import os
import sys
import traceback
from collections.abc import Iterator

import typer

from mmcd_data.errors import (  # UserError re-exported: the CLI reports it, the library raises it
    DataError,
    InputRefused,
    UserError,
)

__all__ = ["BUG", "DEBUG_ENV", "REFUSED", "USAGE", "UserError", "one_line_errors"]

DEBUG_ENV = "MMCD_DEBUG"
REFUSED = 1
USAGE = 2  # click's code for a usage error, so every kind of bad usage reads the same
BUG = 70  # EX_SOFTWARE (sysexits.h)
INTERRUPTED = 130
# first match wins: InputRefused is a UserError, so it comes first
ONE_LINE = (
    (InputRefused, REFUSED),
    (DataError, REFUSED),
    (UserError, USAGE),
    (FileNotFoundError, USAGE),
    (PermissionError, USAGE),
)
# Left to typer: its exits (`typer.Exit(1)` of a failed check) and click's usage errors. Taken from
# typer, not click: typer 0.17 and later carry their own copy of click, whose classes these are.
CLICK_ERROR = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")
PASS_THROUGH = (typer.Exit, typer.Abort, CLICK_ERROR)


def debugging() -> bool:
    return os.environ.get(DEBUG_ENV, "").strip() not in ("", "0")


def exit_code(error: BaseException) -> int | None:
    """The code of a one-line error, None for a bug."""
    return next((code for kind, code in ONE_LINE if isinstance(error, kind)), None)


@contextlib.contextmanager
def one_line_errors() -> Iterator[None]:
    try:
        yield
    except PASS_THROUGH:
        raise
    except KeyboardInterrupt:
        print("interrupted: no partial output was kept", file=sys.stderr)
        raise typer.Exit(INTERRUPTED) from None
    except Exception as e:  # noqa: BLE001 — every error leaves with its code, a bug with its trace
        code = exit_code(e)
        if code is None:
            traceback.print_exc()
            print(
                f"bug: {type(e).__name__} is not an error mmcd expects (exit code {BUG}); "
                "the traceback above says where",
                file=sys.stderr,
            )
            raise typer.Exit(BUG) from None
        if debugging():
            traceback.print_exc()
        print(f"error: {e}", file=sys.stderr)
        raise typer.Exit(code) from None
