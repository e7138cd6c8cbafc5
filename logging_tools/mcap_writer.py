"""A chunked MCAP writer with a fast message path, byte for byte what `mcap.writer.Writer` writes.

Why: the library's `Writer.add_message` builds a `Message` record object and packs it field by field
for every message, a per-message cost larger than the rest of the recorder's loop together.
This writer packs a message record with one `struct` call into the open chunk and uses the library's
own record classes (`Chunk`, `MessageIndex`, `ChunkIndex`, `Statistics`, ...) for everything else,
in the library's order, so its file is identical to the library's for the same calls (a test
checks this) and every MCAP tool reads it. Only what fleetsim uses is here: zstd chunks, all
indexes, statistics and summary offsets, summary CRC on, data-section CRC off (the library's defaults).
The zstd level is a parameter: the library's is 3, a run's is 1 (see mcap_io.ZSTD_LEVEL).
"""

from __future__ import annotations

import struct
import zlib
from typing import IO

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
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
from mcap.writer import MCAP0_MAGIC

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log time, publish time
_MESSAGE_FIXED = 22  # bytes of a message record's body before its data


class ChunkedWriter:
    """Schemas, channels, messages, attachments and metadata into a zstd-chunked, indexed MCAP."""

    def __init__(self, stream: IO[bytes], chunk_size: int = 1024 * 1024, zstd_level: int = 3) -> None:
        """zstd_level 3 is what `zstandard.compress`, and so the library's writer, uses."""
        self._stream = stream
        self._chunk_size = chunk_size
        self._zstd = zstandard.ZstdCompressor(level=zstd_level)
        self._records = RecordBuilder()  # records outside chunks, flushed to the stream at once
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk = bytearray()
        self._chunk_messages = 0
        self._chunk_start = 0
        self._chunk_end = 0
        self._chunk_index: dict[int, list[int]] = {}  # channel -> [log time, offset, log time, offset, ...]
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._channel_counts: dict[int, int] = {}
        self._messages = 0
        self._start_time = 0
        self._end_time = 0
        self._attachments = 0
        self._metadata = 0

    def start(self, profile: str = "", library: str = "") -> None:
        self._stream.write(MCAP0_MAGIC)
        Header(profile, library).write(self._records)
        self._flush()

    def _flush(self) -> None:
        self._stream.write(self._records.end())

    def _into_chunk(self, record: Schema | Channel) -> None:
        b = RecordBuilder()
        record.write(b)
        self._chunk += b.end()
        if len(self._chunk) > self._chunk_size:
            self._finalize_chunk()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        self._schemas[sid] = schema = Schema(id=sid, data=data, encoding=encoding, name=name)
        self._into_chunk(schema)
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        cid = len(self._channels) + 1
        self._channels[cid] = channel = Channel(id=cid, topic=topic, message_encoding=message_encoding,
                                                schema_id=schema_id, metadata={})
        self._into_chunk(channel)
        return cid

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        chunk = self._chunk
        if self._messages == 0 or log_time < self._start_time:
            self._start_time = log_time
        if log_time > self._end_time:
            self._end_time = log_time
        self._messages += 1
        self._channel_counts[channel_id] = self._channel_counts.get(channel_id, 0) + 1
        if self._chunk_messages == 0 or log_time < self._chunk_start:
            self._chunk_start = log_time
        if log_time > self._chunk_end:
            self._chunk_end = log_time
        self._chunk_messages += 1
        index = self._chunk_index.get(channel_id)
        if index is None:
            index = self._chunk_index[channel_id] = []
        index.append(log_time)
        index.append(len(chunk))
        chunk += _MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time,
                                    publish_time)
        chunk += data
        if len(chunk) > self._chunk_size:
            self._finalize_chunk()

    def _finalize_chunk(self) -> None:
        if self._chunk_messages == 0:
            return
        data = bytes(self._chunk)
        compressed = self._zstd.compress(data)
        chunk = Chunk(compression="zstd", data=compressed, message_start_time=self._chunk_start,
                      message_end_time=self._chunk_end, uncompressed_crc=zlib.crc32(data),
                      uncompressed_size=len(data))
        self._flush()
        start = self._stream.tell()
        chunk.write(self._records)
        index = ChunkIndex(message_start_time=chunk.message_start_time, message_end_time=chunk.message_end_time,
                           chunk_start_offset=start, chunk_length=self._records.count, message_index_offsets={},
                           message_index_length=0, compression="zstd", compressed_size=len(compressed),
                           uncompressed_size=len(data))
        self._flush()
        index_start = self._stream.tell()
        for cid, entries in self._chunk_index.items():
            index.message_index_offsets[cid] = index_start + self._records.count
            # a MessageIndex record (opcode, length, channel, entries' byte length, entries) in one pack
            n = len(entries)
            self._records.write(struct.pack(f"<BQHI{n}Q", Opcode.MESSAGE_INDEX, 6 + 8 * n, cid, 8 * n, *entries))
        index.message_index_length = self._records.count
        self._flush()
        self._chunk_indexes.append(index)
        self._chunk = bytearray()
        self._chunk_messages = self._chunk_start = self._chunk_end = 0
        self._chunk_index = {}

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        self._flush()
        offset = self._stream.tell()
        self._attachments += 1
        Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type,
                   data=data).write(self._records)
        self._attachment_indexes.append(AttachmentIndex(offset=offset, length=self._records.count,
                                                        create_time=create_time, log_time=log_time,
                                                        data_size=len(data), name=name, media_type=media_type))
        self._flush()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._flush()
        offset = self._stream.tell()
        self._metadata += 1
        Metadata(name=name, metadata=data).write(self._records)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=self._records.count, name=name))
        self._flush()

    def finish(self) -> None:
        """The last chunk, the summary (every group the library writes, in its order) and the footer.
        Does not close the stream."""
        self._finalize_chunk()
        DataEnd(0).write(self._records)
        self._flush()
        summary_start = self._stream.tell()
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []
        stats = Statistics(attachment_count=self._attachments, channel_count=len(self._channels),
                           channel_message_counts=self._channel_counts, chunk_count=len(self._chunk_indexes),
                           message_count=self._messages, metadata_count=self._metadata,
                           message_start_time=self._start_time, message_end_time=self._end_time,
                           schema_count=len(self._schemas))
        groups = ((Opcode.SCHEMA, self._schemas.values()), (Opcode.CHANNEL, self._channels.values()),
                  (Opcode.STATISTICS, [stats]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                  (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
                  (Opcode.METADATA_INDEX, self._metadata_indexes))
        for opcode, records in groups:
            group_start = summary.count
            for rec in records:
                rec.write(summary)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start,
                                         group_length=summary.count - group_start))
        offset_start = summary_start + summary.count
        for off in offsets:
            off.write(summary)
        data = summary.end()
        crc = zlib.crc32(data)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, offset_start), crc)
        self._stream.write(data)
        Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc).write(self._records)
        self._flush()
        self._stream.write(MCAP0_MAGIC)
