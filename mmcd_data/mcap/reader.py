"""The CRC-validating record scan of an MCAP file, shared by the trial reader (`trial_io`), the
integrity check (`check`) and the ROS 2 bag reader: every record in order, chunks opened and
checked, and any failure turned into one line naming the file (docs/reliability.md §1)."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import struct
from collections.abc import Iterator
from typing import Any, BinaryIO

import zstandard
from mcap.exceptions import EndOfFile, InvalidMagic
from mcap.records import Chunk
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

from mmcd_data.errors import DataError
from mmcd_data.mcap.profile import SourceChunks


def iter_records(
    path: str | os.PathLike, chunks: SourceChunks | None = None, stream: BinaryIO | None = None
) -> Iterator[Any]:
    """Every record of the file in order, with chunk, data-section CRCs validated; a Chunk record
    is yielded itself and then its contents. Any failure → DataError naming the file. `chunks`,
    if given, collects each chunk with its (CRC-checked) uncompressed content. `stream`, if
    given, is read instead of opening `path` (an open file or the bytes already read)."""
    try:
        with contextlib.nullcontext(stream) if stream is not None else open(path, "rb") as f:
            reader = StreamReader(f, emit_chunks=True, validate_crcs=True)
            for record in reader.records:
                yield record
                if isinstance(record, Chunk):
                    yield from _chunk_records(record, chunks)
    except DataError:
        raise
    except OSError as e:
        raise DataError(path, f"cannot read ({e.strerror or e})") from None
    except Exception as e:  # the mcap library signals corruption with many types
        raise DataError(path, describe_read_error(e)) from None


def _chunk_records(chunk: Chunk, chunks: SourceChunks | None) -> list[Any]:
    if chunks is None or chunk.compression != "zstd":
        return breakup_chunk(chunk, validate_crc=True)
    content = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    records = breakup_chunk(
        dataclasses.replace(chunk, compression="", data=content), validate_crc=True
    )
    chunks.add(chunk, content)  # after the CRC check passed
    return records


def describe_read_error(e: Exception) -> str:
    """A reader exception as the one-line problem a person can act on."""
    if isinstance(e, (EndOfFile, struct.error)):
        return (
            "truncated MCAP: the file ends inside a record, before its footer (interrupted writer?)"
        )
    if isinstance(e, InvalidMagic):
        return f"not an MCAP file (bad magic bytes: {e})"
    if isinstance(e, CRCValidationError):
        return f"corrupt MCAP: {e}"
    return f"not a readable MCAP ({type(e).__name__}: {e})"
