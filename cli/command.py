"""How a command joins its typer app: the conventions of docs/cli.md hold by construction.

`register(app, name, fn)` adds `fn` as the command `name`, wrapped so that
- every error leaves with its exit code (cli/errors.py): one line for bad input, the traceback
  for a bug;
- every argument of the dataset type (cli/dataset_paths.py) is resolved before `fn` runs, so an
  s3:// URL arrives as a URL and a local folder that is not there is one line;
- `--progress/--no-progress` (`progress_option`) sets the one switch of mmcd_data/io/progress.py
  while `fn` runs, which every progress bar of the libraries obeys.

tests/commands/test_cli_conventions.py checks that every command of both apps went through here.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
from collections.abc import Callable
from typing import Any

import typer

from cli.dataset_paths import is_dataset_parameter, must_exist, resolve
from cli.errors import one_line_errors

PROGRESS = "progress"  # the parameter name of `progress_option`
PROGRESS_DEFAULT = "when stderr is a terminal"  # tqdm's own rule, mmcd_data.io.progress.enabled


def progress_option() -> Any:
    """`--progress/--no-progress`, for every command that runs long (docs/cli.md §4)."""
    return typer.Option(
        None,
        "--progress/--no-progress",
        show_default=PROGRESS_DEFAULT,
        help="progress bars on stderr",
    )


def register(app: typer.Typer, name: str, fn: Callable[..., Any]) -> None:
    params = inspect.signature(fn).parameters
    locations = {
        n: must_exist(p.default) for n, p in params.items() if is_dataset_parameter(p.default)
    }
    shows_progress = PROGRESS in params

    @functools.wraps(fn)  # typer reads the options from fn's signature through __wrapped__
    def command(**kwargs: Any) -> Any:
        from mmcd_data.io import progress

        with one_line_errors():
            for n, needed in locations.items():
                kwargs[n] = resolve(kwargs[n], needed)
            switch = (
                progress.shown(kwargs[PROGRESS]) if shows_progress else contextlib.nullcontext()
            )
            with switch:
                return fn(**kwargs)

    command.registered = True  # type: ignore[attr-defined] — what the conventions test looks for
    app.command(name)(command)
