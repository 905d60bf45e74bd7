"""Write-then-rename, so an interrupted run never leaves a half-written output
(docs/reliability.md §2)."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path

from mmcd_data.errors import UserError


@contextlib.contextmanager
def atomic_path(final: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary sibling path; rename it onto `final` only if the block succeeds.

    The temporary name starts with '.' and ends with '.partial', so globbing for '*.mcap' or
    '*.tar' never sees it, and a later run can remove leftovers with `remove_partials`.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.{os.getpid()}.partial")
    try:
        yield tmp
        os.replace(tmp, final)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes(final: str | os.PathLike, data: bytes) -> None:
    with atomic_path(final) as tmp:
        tmp.write_bytes(data)


def write_text(final: str | os.PathLike, text: str) -> None:
    write_bytes(final, text.encode("utf-8"))


def write_json(final: str | os.PathLike, obj: object) -> None:
    write_text(final, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def remove_partials(folder: str | os.PathLike) -> int:
    """Delete leftovers of interrupted runs under `folder`; returns how many were removed."""
    n = 0
    for p in Path(folder).rglob(".*.partial"):
        p.unlink(missing_ok=True)
        n += 1
    return n


def output_folder(out: Path) -> None:
    """`out` made a writable folder (its parents too), or a one-line error naming it: what a
    command that writes many files into a folder (`generate`, `drive`) checks before any work."""
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: output exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"{out}: cannot create output folder ({e.strerror})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise UserError(f"{out}: output folder is not writable")
