"""Integrity check of an MCAP file: every record read with CRCs validated, and the summary
section's statistics compared with what a full scan of the data section counts.

Used by `mmcd-data verify` and the tests. It checks the file (CRCs, summary vs. data) and the
two profile rules any MCAP can be held to (zstd chunks, ≤ MCAP_CHUNK_SIZE uncompressed unless a
chunk holds a single larger message); it does not decode messages (read_recording does).
"""

from __future__ import annotations

import os
import struct
import zlib
from collections import Counter
from dataclasses import dataclass, field

from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Message,
    Metadata,
    Schema,
    Statistics,
)

from mmcd_data import schema
from mmcd_data.errors import DataError
from mmcd_data.mcap.reader import iter_records

_MAGIC_LEN = 8
_FOOTER_CRC_LEN = 4


@dataclass
class _Scan:
    """What the data section holds, counted record by record."""

    in_summary: bool = False
    messages: Counter = field(default_factory=Counter)
    start: int | None = None
    end: int | None = None
    schemas: set = field(default_factory=set)
    channels: set = field(default_factory=set)
    chunks: list = field(default_factory=list)
    chunk_messages: list = field(default_factory=list)
    chunk_indexes: int = 0
    metadata: int = 0
    attachments: int = 0
    statistics: Statistics | None = None
    footer: Footer | None = None

    def add(self, record) -> None:
        if isinstance(record, DataEnd):
            self.in_summary = True
        elif isinstance(record, Statistics):
            self.statistics = record
        elif isinstance(record, ChunkIndex):
            self.chunk_indexes += 1
        elif isinstance(record, Footer):
            self.footer = record
        elif isinstance(record, Schema):
            self.schemas.add(record.id)
        elif isinstance(record, Channel):
            self.channels.add(record.id)
        elif not self.in_summary:
            self._add_data(record)

    def _add_data(self, record) -> None:
        if isinstance(record, Chunk):
            self.chunks.append(record)
            self.chunk_messages.append(0)
        elif isinstance(record, Message):
            self.messages[record.channel_id] += 1
            self.start = record.log_time if self.start is None else min(self.start, record.log_time)
            self.end = record.log_time if self.end is None else max(self.end, record.log_time)
            if self.chunk_messages:
                self.chunk_messages[-1] += 1
        elif isinstance(record, Metadata):
            self.metadata += 1
        elif isinstance(record, Attachment):
            self.attachments += 1


def _compare_statistics(scan: _Scan) -> list[str]:
    st = scan.statistics
    if st is None:
        return ["summary section has no Statistics record"]
    pairs = [
        ("message_count", st.message_count, sum(scan.messages.values())),
        ("schema_count", st.schema_count, len(scan.schemas)),
        ("channel_count", st.channel_count, len(scan.channels)),
        ("chunk_count", st.chunk_count, len(scan.chunks)),
        ("chunk index count", st.chunk_count, scan.chunk_indexes),
        ("metadata_count", st.metadata_count, scan.metadata),
        ("attachment_count", st.attachment_count, scan.attachments),
    ]
    if scan.messages:
        pairs += [
            ("message_start_time", st.message_start_time, scan.start),
            ("message_end_time", st.message_end_time, scan.end),
        ]
    problems = [
        f"statistics {name} = {a} but the data section has {b}" for name, a, b in pairs if a != b
    ]
    recorded = {cid: n for cid, n in st.channel_message_counts.items() if n}
    if recorded != dict(scan.messages):
        problems.append(
            f"statistics per-channel message counts {recorded} != scanned {dict(scan.messages)}"
        )
    return problems


def _chunk_problems(scan: _Scan) -> list[str]:
    problems = []
    for i, (chunk, count) in enumerate(zip(scan.chunks, scan.chunk_messages)):
        if chunk.compression != "zstd":
            problems.append(
                f"chunk {i} is compressed with {chunk.compression or 'nothing'!r}, expected zstd"
            )
        if chunk.uncompressed_size > schema.MCAP_CHUNK_SIZE and count > 1:
            problems.append(
                f"chunk {i} holds {chunk.uncompressed_size} bytes (> {schema.MCAP_CHUNK_SIZE}) in "
                f"{count} messages"
            )
    return problems


def _summary_crc_problem(path: str, footer: Footer) -> list[str]:
    """Footer.summary_crc covers the summary section up to and including the footer's
    summary_offset_start field (MCAP spec, Footer)."""
    if footer.summary_crc == 0 or footer.summary_start == 0:
        return []
    with open(path, "rb") as f:
        f.seek(footer.summary_start)
        data = f.read()
    covered = data[: len(data) - _MAGIC_LEN - _FOOTER_CRC_LEN]
    stored = struct.unpack("<I", data[len(covered) : len(covered) + _FOOTER_CRC_LEN])[0]
    actual = zlib.crc32(covered)
    return (
        []
        if actual == stored == footer.summary_crc
        else [f"summary CRC {stored:#010x} != computed {actual:#010x}"]
    )


def check_mcap(path: str | os.PathLike) -> list[str]:
    """Problems found in the MCAP at `path` (empty list if none), each naming the file."""
    path = str(path)
    scan = _Scan()
    try:
        for record in iter_records(path):
            scan.add(record)
    except DataError as e:
        return [str(e)]
    if scan.footer is None:
        return [f"{path}: no footer"]
    problems = (
        _compare_statistics(scan) + _chunk_problems(scan) + _summary_crc_problem(path, scan.footer)
    )
    return [f"{path}: {p}" for p in problems]
