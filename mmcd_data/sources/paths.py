"""The one path rule of every source adapter: nothing outside the source the user named is read.

The source root is a path given on the command line, resolved (a symlink the user names there is
what they pointed at, so it is followed). Every file an adapter opens and every folder it lists is
resolved first and must lie inside that root: a symlink that resolves inside it is followed, one
that leads outside it is a `DataError` and its target is never opened. A path that is not a
regular file (a FIFO, a device, a folder where a file should be) is refused before it is opened,
so a FIFO cannot block ingest. Only `stat` and `readlink` touch anything outside the root.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from mmcd_data.errors import DataError


def resolve_inside(path: str | os.PathLike, root: str | os.PathLike) -> Path:
    """`path` resolved; DataError when it resolves outside `root` (nothing is opened)."""
    p, top = Path(path), Path(root).resolve()
    resolved = p.resolve()
    if resolved == top or resolved.is_relative_to(top):
        return resolved
    what = "a symlink to" if p.is_symlink() else "resolves to"
    raise DataError(path, f"{what} {resolved}, outside the source {top}: not read")


def regular_file(
    path: str | os.PathLike, root: str | os.PathLike, allow_empty: bool = True
) -> Path:
    """The resolved path of a regular file inside `root`, else DataError (nothing is opened)."""
    resolved = resolve_inside(path, root)
    try:
        st = os.stat(resolved)
    except OSError as e:
        raise DataError(path, f"cannot read ({e.strerror or e})") from None
    if not stat.S_ISREG(st.st_mode):
        kind = (
            "a folder"
            if stat.S_ISDIR(st.st_mode)
            else "a FIFO"
            if stat.S_ISFIFO(st.st_mode)
            else "not a regular file"
        )
        raise DataError(path, f"{kind} where a file should be: not read")
    if not allow_empty and st.st_size == 0:
        raise DataError(path, "empty file (0 bytes)")
    return resolved


def folder_inside(path: str | os.PathLike, root: str | os.PathLike) -> Path:
    resolved = resolve_inside(path, root)
    if not resolved.is_dir():
        raise DataError(path, "not a folder")
    return resolved


def read_bytes(path: str | os.PathLike, root: str | os.PathLike) -> bytes:
    """A file's bytes, after the path rule; an empty file is refused (no format here is empty)."""
    resolved = regular_file(path, root)
    try:
        data = resolved.read_bytes()
    except OSError as e:
        raise DataError(path, f"cannot read ({e.strerror or e})") from None
    if not data:
        raise DataError(path, "empty file (0 bytes)")
    return data


def files_under(folder: str | os.PathLike, root: str | os.PathLike) -> list[Path]:
    """Every file under `folder`, sorted, each checked by the path rule (a folder symlink is not
    descended into; one that leaves the root is refused like a file symlink)."""
    out = []
    for p in sorted(Path(folder).rglob("*")):
        if p.is_symlink():
            resolve_inside(p, root)
        if p.is_file() or (p.exists() and not p.is_dir()):
            out.append(p)
    return out
