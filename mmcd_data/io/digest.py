"""The one file digest: sha256 of a file, streamed in 1 MiB chunks so a shard or a source of any
size is hashed in bounded memory (docs/reliability.md §5)."""

from __future__ import annotations

import hashlib
import os
from typing import BinaryIO

CHUNK = 1 << 20


def hash_stream(h: hashlib._Hash, f: BinaryIO) -> int:
    """Feed every byte of `f` to `h`; the number of bytes read."""
    size = 0
    for chunk in iter(lambda: f.read(CHUNK), b""):
        h.update(chunk)
        size += len(chunk)
    return size


def file_digest(path: str | os.PathLike) -> tuple[str, int]:
    """(sha256 hex, size in bytes) of the file at `path`."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        size = hash_stream(h, f)
    return h.hexdigest(), size
