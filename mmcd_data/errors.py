"""The one error type for bad input data: it names the file and the problem
(docs/reliability.md §1).

Sources, sync and validation raise `DataError`; ingest catches it per trial, writes a quarantine
entry with `path` and `problem`, and goes on with the other trials. One that reaches the command
line is one line with exit code 1: an input was refused (docs/cli.md §5).
"""

from __future__ import annotations

import os


class DataError(Exception):
    def __init__(self, path: str | os.PathLike, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def as_record(self) -> dict[str, str]:
        return {"path": self.path, "problem": self.problem}


class UserError(Exception):
    """A problem with the user's request or environment (a setting, a folder, a checkpoint); the
    command line reports it as one line with exit code 2, bad usage (docs/cli.md §5)."""


class InputRefused(UserError):
    """A valid request whose every input was refused, e.g. ingest with each source quarantined:
    one line with exit code 1, as a failed check (docs/cli.md §5). A UserError, so a caller that
    catches those catches it too."""
