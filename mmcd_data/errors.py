"""The one error type for bad input data: it names the file and the problem
(docs/reliability.md §1).

Sources, sync and validation raise `DataError`; ingest catches it per trial, writes a quarantine
entry with `path` and `problem`, and goes on with the other trials.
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
    """A problem with the user's input or environment (a setting, a folder, a checkpoint); the
    command line reports it as one line with exit code 2 (cli/errors.py)."""
