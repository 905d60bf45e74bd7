"""The one type of every command-line argument that names a dataset, a case folder or a split
(docs/cli.md §2).

typer turns an argument typed `Path` into `pathlib.Path`, and `Path("s3://b/p")` is the local
`s3:/b/p`: `mmcd-data info s3://b/p` would then look for a folder `s3:`. An argument built here
is a `str` that keeps the text as given, and `resolve` checks it before the command runs (the
commands are registered through cli/command.py, which calls it for each such argument):

- `s3://bucket/prefix` stays a URL (trailing `/` dropped); a URL of another scheme or without a
  bucket and prefix is refused (mmcd_data/io/object_store.py). Whether the prefix holds a complete
  dataset is the library's check, made when it reads (the manifest object last, docs/data-
  contract.md §5), so no request is sent before the command runs.
- a local path stays as given; one the command reads must be an existing folder.

The library behind each command then reads a URL through mmcd_data/io/object_store.py (a local
copy kept by ETag, or a staged copy published back for a command that writes), so every option
built here works on a local folder and on an s3:// prefix alike.
tests/commands/test_cli_dataset_paths.py
finds every such option by introspection and runs each command on an s3:// dataset.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from mmcd_data.errors import UserError

WHERE = "a local folder or s3://bucket/prefix"


def read_location(text: str) -> str:
    """typer's parser of a location a command reads: the text as given (never a `Path`)."""
    return str(text)


def written_location(text: str) -> str:
    """typer's parser of a location a command creates or resumes: the text as given."""
    return str(text)


PARSERS = {read_location: True, written_location: False}  # parser → must it exist (locally)?


def dataset_argument(help: str, metavar: str = "DATASET") -> Any:
    """A required positional argument naming a dataset (or a case folder, a split) to read."""
    return typer.Argument(..., parser=read_location, metavar=metavar, help=f"{help} ({WHERE})")


def dataset_option(help: str, metavar: str, created: bool = False) -> Any:
    """A required option naming a dataset, a case folder or a split; `created`: one the command
    writes, which need not exist yet."""
    parser = written_location if created else read_location
    return typer.Option(..., parser=parser, metavar=metavar, help=f"{help} ({WHERE})")


def is_dataset_parameter(info: object) -> bool:
    """Whether a typer parameter (a function default, typer's ParameterInfo) is of this type."""
    return getattr(info, "parser", None) in PARSERS


def must_exist(info: Any) -> bool:
    return PARSERS[info.parser]


def resolve(text: str, must_exist: bool) -> str:
    """The location as the library takes it: a URL checked and without a trailing `/`, or the
    local path as given; a local folder to read that is not there is a one-line UserError."""
    from mmcd_data.io import object_store  # light, but only a command that runs needs it

    if object_store.is_url(text):  # refuses gs://, az://, ...: never taken for a folder `gs:`
        return object_store.Remote.of(text).url
    path = Path(text)
    if must_exist and not path.is_dir():
        raise UserError(f"{text}: not a folder" + ("" if path.exists() else " (no such path)"))
    return text
