"""The MCAP writer of our trial profile: the byte layout of `mcap.writer.Writer` (chunked, zstd,
CRCs, message/chunk/metadata indexes, repeated schemas and channels, statistics, summary offsets)
with two changes that make a trial cheap to write (ingest throughput, BENCHMARKS.md):

- messages are packed into the chunk with one `struct.pack` each instead of mcap's per-field
  `RecordBuilder` calls (the record layout is the MCAP spec's, the same bytes:
  `tests/data/mcap/test_mcap_io.py` compares the whole file with `mcap.writer.Writer`'s);
- a chunk whose uncompressed content equals a chunk of the source trial (`SourceChunks`, filled
  by the reader from the same bytes it decoded, CRC-validated) takes that chunk's compressed
  bytes and CRC instead of running zstd again. The equality is checked byte for byte, so the
  chunk holds exactly the content this writer would compress; with the same zstd build the file
  is bit-identical to a fresh write (tested). Poses are written with the quaternions the reader
  decoded them from (`SourceChunks.quaternions`, mmcd_data/geometry/quaternion.py), so a trial that
  synchronisation left unchanged reproduces every chunk, and the file is the source's own bytes.

Chunks close before their uncompressed content would pass `schema.MCAP_CHUNK_SIZE` (a single
larger message gets a chunk of its own), as docs/data-contract.md §2.1 asks.
"""

from __future__ import annotations

import struct
import zlib
from typing import BinaryIO

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from mmcd_data import schema
from mmcd_data.mcap.profile import SourceChunks

MCAP_MAGIC = b"\x89MCAP0\r\n"
# MCAP spec, Message record: opcode u8, record length u64, channel_id u16, sequence u32,
# log_time u64, publish_time u64, then the payload.
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
MESSAGE_RECORD_OVERHEAD = _MESSAGE_HEAD.size  # 31


class ProfileWriter:
    """Writes one trial MCAP to `stream`: header, metadata, chunked messages, summary."""

    def __init__(
        self, stream: BinaryIO, profile: str, library: str, reuse: SourceChunks | None = None
    ):
        self._stream, self._reuse = stream, reuse
        self._offset = 0
        self._crc = 0  # data-section CRC
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._counts: dict[int, int] = {}  # channel id → messages, in first-message order
        self._n_messages, self._t_min, self._t_max = 0, 0, 0
        self.chunks_reused = 0
        self._new_chunk()
        self._emit(MCAP_MAGIC)
        self._emit_record(Header(profile=profile, library=library))

    # -- data section ---------------------------------------------------------------------------
    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        record = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(record)
        self._chunk_record(record)
        return record.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        record = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata={},
        )
        self._channels.append(record)
        self._chunk_record(record)
        return record.id

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        data = _serialised(Metadata(name=name, metadata=values))
        self._metadata_indexes.append(
            MetadataIndex(offset=self._offset, length=len(data), name=name)
        )
        self._emit(data)

    def add_message(self, channel_id: int, t_ns: int, data: bytes, sequence: int) -> None:
        """One message with log time = publish time = `t_ns`."""
        size = MESSAGE_RECORD_OVERHEAD + len(data)
        if self._chunk_messages and self._chunk_size + size > schema.MCAP_CHUNK_SIZE:
            self._finish_chunk()
        if self._n_messages == 0:
            self._t_min = self._t_max = t_ns
        self._t_min, self._t_max = min(self._t_min, t_ns), max(self._t_max, t_ns)
        self._n_messages += 1
        self._counts[channel_id] = self._counts.get(channel_id, 0) + 1
        if self._chunk_messages == 0:
            self._chunk_t = [t_ns, t_ns]
        self._chunk_t = [min(self._chunk_t[0], t_ns), max(self._chunk_t[1], t_ns)]
        self._chunk_index.setdefault(channel_id, []).append((t_ns, self._chunk_size))
        self._chunk_parts.append(
            _MESSAGE_HEAD.pack(Opcode.MESSAGE, size - 9, channel_id, sequence, t_ns, t_ns)
        )
        self._chunk_parts.append(data)
        self._chunk_size += size
        self._chunk_messages += 1
        if self._chunk_size > schema.MCAP_CHUNK_SIZE:
            self._finish_chunk()

    def _chunk_record(self, record) -> None:
        data = _serialised(record)
        self._chunk_parts.append(data)
        self._chunk_size += len(data)

    def _new_chunk(self) -> None:
        self._chunk_parts: list[bytes] = []
        self._chunk_size, self._chunk_messages = 0, 0
        self._chunk_index: dict[int, list[tuple[int, int]]] = {}
        self._chunk_t = [0, 0]

    def _finish_chunk(self) -> None:
        if self._chunk_messages == 0:
            return
        content = b"".join(self._chunk_parts)
        known = self._reuse.find(content) if self._reuse is not None else None
        if known is not None and known.compression == "zstd":
            compressed, crc = known.data, known.uncompressed_crc or zlib.crc32(content)
            self.chunks_reused += 1
        else:
            compressed, crc = zstandard.compress(content), zlib.crc32(content)
        chunk = Chunk(
            compression="zstd",
            data=compressed,
            message_start_time=self._chunk_t[0],
            message_end_time=self._chunk_t[1],
            uncompressed_crc=crc,
            uncompressed_size=len(content),
        )
        start = self._offset
        self._emit(_serialised(chunk))
        index = ChunkIndex(
            message_start_time=chunk.message_start_time,
            message_end_time=chunk.message_end_time,
            chunk_start_offset=start,
            chunk_length=self._offset - start,
            message_index_offsets={},
            message_index_length=0,
            compression="zstd",
            compressed_size=len(compressed),
            uncompressed_size=len(content),
        )
        parts, at = [], self._offset
        for channel_id, records in self._chunk_index.items():
            index.message_index_offsets[channel_id] = at
            parts.append(_message_index(channel_id, records))
            at += len(parts[-1])
        index.message_index_length = at - self._offset
        self._emit(b"".join(parts))
        self._chunk_indexes.append(index)
        self._new_chunk()

    # -- summary --------------------------------------------------------------------------------
    def finish(self) -> None:
        self._finish_chunk()
        self._emit_record(DataEnd(data_section_crc=self._crc))
        summary_start, builder, offsets = self._offset, RecordBuilder(), []
        stats = Statistics(
            message_count=self._n_messages,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=0,
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._t_min,
            message_end_time=self._t_max,
            channel_message_counts=dict(self._counts),
        )
        for opcode, records in (
            (Opcode.SCHEMA, self._schemas),
            (Opcode.CHANNEL, self._channels),
            (Opcode.STATISTICS, [stats]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.ATTACHMENT_INDEX, []),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        ):
            group_start = builder.count
            for record in records:
                record.write(builder)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + group_start,
                    group_length=builder.count - group_start,
                )
            )
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        footer_head = struct.pack(
            "<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start
        )
        self._stream.write(summary)
        footer = Footer(
            summary_start=summary_start,
            summary_offset_start=summary_offset_start,
            summary_crc=zlib.crc32(footer_head, zlib.crc32(summary)),
        )
        self._stream.write(_serialised(footer))
        self._stream.write(MCAP_MAGIC)

    def _emit_record(self, record) -> None:
        self._emit(_serialised(record))

    def _emit(self, data: bytes) -> None:
        self._crc = zlib.crc32(data, self._crc)
        self._stream.write(data)
        self._offset += len(data)


def _message_index(channel_id: int, records: list[tuple[int, int]]) -> bytes:
    """MCAP spec, MessageIndex record: channel_id u16, then u32 byte length of (log_time u64,
    offset u64) pairs (what `mcap.records.MessageIndex.write` writes, one pack per record)."""
    n = len(records)
    head = struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + 16 * n, channel_id, 16 * n)
    return head + struct.pack(f"<{2 * n}Q", *(v for pair in records for v in pair))


def _serialised(record) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()
