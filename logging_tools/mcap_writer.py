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
from bisect import bisect_right
from collections.abc import Sequence
from itertools import accumulate
from typing import IO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    SummaryOffset,
)
from mcap.writer import MCAP0_MAGIC

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log time, publish time
_MESSAGE_FIXED = 22  # bytes of a message record's body before its data
_MESSAGE_RECORD = 9 + _MESSAGE_FIXED  # bytes of a message record before its data
# a Chunk record up to its data: opcode, length, start, end, uncompressed size and CRC, "zstd", data length
_CHUNK_HEAD = struct.Struct("<BQQQQII4sQ")
_CHUNK_FIXED = 8 + 8 + 8 + 4 + 4 + 4 + 8  # bytes of a Chunk record's body before its data
_INDEX_HEAD = np.dtype([("op", "u1"), ("length", "<u8"), ("channel", "<u2"), ("entries", "<u4")])  # 15 bytes
_CHANNEL_OFFSET = np.dtype([("channel", "<u2"), ("value", "<u8")])  # a map entry of ChunkIndex and Statistics


class ChunkedWriter:
    """Schemas, channels, messages, attachments and metadata into a zstd-chunked, indexed MCAP.

    Messages go in one at a time (`add_message`) or a batch at a time (`add_messages`: one Python
    call for many, the same bytes as the calls one by one). A chunk's index is built when the chunk
    is closed, from flat lists of (channel, log time, offset), with numpy."""

    def __init__(self, stream: IO[bytes], chunk_size: int = 1024 * 1024, zstd_level: int = 3) -> None:
        """zstd_level 3 is what `zstandard.compress`, and so the library's writer, uses."""
        self._stream = stream
        self._chunk_size = chunk_size
        self._zstd = zstandard.ZstdCompressor(level=zstd_level)
        self._records = RecordBuilder()  # records outside chunks, flushed to the stream at once
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk = bytearray()
        self._chunk_start = 0
        self._chunk_end = 0
        # the open chunk's messages in order: channel, log time, offset in the chunk
        self._ix_channel: list[int] = []
        self._ix_time: list[int] = []
        self._ix_offset: list[int] = []
        self._chunk_indexes: list[bytes] = []  # packed ChunkIndex records, for the summary
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._channel_order: list[int] = []  # channels in the order of their first message
        self._channel_counts = np.zeros(1, np.int64)  # messages per channel id in closed chunks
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

    def _times(self, lo: int, hi: int) -> None:
        """Messages of log times lo..hi are about to be added."""
        if self._messages == 0 or lo < self._start_time:
            self._start_time = lo
        if hi > self._end_time:
            self._end_time = hi
        if not self._ix_channel or lo < self._chunk_start:
            self._chunk_start = lo
        if hi > self._chunk_end:
            self._chunk_end = hi

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        chunk = self._chunk
        self._times(log_time, log_time)
        self._messages += 1
        self._ix_channel.append(channel_id)
        self._ix_time.append(log_time)
        self._ix_offset.append(len(chunk))
        chunk += _MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time,
                                    publish_time)
        chunk += data
        if len(chunk) > self._chunk_size:
            self._finalize_chunk()

    def add_messages(self, channel_ids: Sequence[int], sequences: Sequence[int], log_time: int | Sequence[int],
                     publish_time: int | Sequence[int], datas: Sequence[bytes]) -> None:
        """Messages in order, with one log and publish time for all (an int) or one each (a sequence):
        the bytes `add_message` writes for each in turn (chunks close after the same message)."""
        n = len(datas)
        logs = [log_time] * n if isinstance(log_time, int) else log_time
        pubs = [publish_time] * n if isinstance(publish_time, int) else publish_time
        while datas:
            lens = list(map(len, datas))
            base = len(self._chunk)
            starts = list(accumulate([_MESSAGE_RECORD + n for n in lens], initial=base))
            # the per-message path closes the chunk after the first message that takes it past its size
            k = bisect_right(starts, self._chunk_size, 1) if starts[-1] > self._chunk_size else len(datas)
            if k < len(datas):
                channel_ids, rest_channels = channel_ids[:k], channel_ids[k:]
                sequences, rest_sequences = sequences[:k], sequences[k:]
                logs, rest_logs = logs[:k], logs[k:]
                pubs, rest_pubs = pubs[:k], pubs[k:]
                datas, rest = datas[:k], datas[k:]
                lens, starts = lens[:k], starts[:k]
            else:
                rest = ()
            if isinstance(log_time, int):
                self._times(log_time, log_time)
            else:
                self._times(min(logs), max(logs))
            self._messages += k
            self._ix_channel.extend(channel_ids)
            self._ix_time.extend(logs)
            self._ix_offset.extend(starts[:k])
            pack = _MESSAGE_HEAD.pack
            parts: list = [None] * (2 * k)
            parts[::2] = [pack(Opcode.MESSAGE, _MESSAGE_FIXED + n, c, s, t, p)
                          for n, c, s, t, p in zip(lens, channel_ids, sequences, logs, pubs, strict=True)]
            parts[1::2] = datas
            self._chunk += b"".join(parts)
            if len(self._chunk) > self._chunk_size:
                self._finalize_chunk()
            if not rest:
                return
            channel_ids, sequences, logs, pubs, datas = rest_channels, rest_sequences, rest_logs, rest_pubs, rest

    def _message_indexes(self, index_start: int) -> tuple[bytes, dict[int, int]]:
        """The open chunk's MessageIndex records (one per channel, in the order of its first message
        in the chunk, entries in write order) and each one's file offset; counts the messages."""
        channel = np.array(self._ix_channel, np.int64)
        ids, first, inverse, counts = np.unique(channel, return_index=True, return_inverse=True, return_counts=True)
        order = np.argsort(first, kind="stable")  # groups in the order of their first message
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        perm = np.argsort(rank[inverse.ravel()], kind="stable")
        entries = np.empty((len(channel), 2), "<u8")
        entries[:, 0] = np.array(self._ix_time, np.uint64)[perm]
        entries[:, 1] = np.array(self._ix_offset, np.uint64)[perm]
        ids, counts = ids[order], counts[order]
        sizes = 15 + 16 * counts
        starts = np.concatenate(([0], np.cumsum(sizes)[:-1]))
        head = np.empty(len(ids), _INDEX_HEAD)
        head["op"] = Opcode.MESSAGE_INDEX
        head["length"] = 6 + 16 * counts
        head["channel"] = ids
        head["entries"] = 16 * counts
        out = np.empty(int(sizes.sum()), np.uint8)
        at_head = (starts[:, None] + np.arange(15)).ravel()
        out[at_head] = head.view(np.uint8)
        body = np.ones(len(out), bool)
        body[at_head] = False
        out[body] = entries.view(np.uint8).ravel()
        top = int(ids.max())
        if top >= len(self._channel_counts):
            self._channel_counts = np.concatenate([self._channel_counts, np.zeros(top + 1 - len(self._channel_counts),
                                                                                 np.int64)])
        new = self._channel_counts[ids] == 0
        self._channel_order.extend(ids[new].tolist())
        self._channel_counts[ids] += counts
        return out.tobytes(), dict(zip(ids.tolist(), (index_start + starts).tolist(), strict=True))

    def _finalize_chunk(self) -> None:
        if not self._ix_channel:
            return
        data = bytes(self._chunk)
        compressed = self._zstd.compress(data)
        self._flush()
        start = self._stream.tell()
        self._stream.write(_CHUNK_HEAD.pack(Opcode.CHUNK, _CHUNK_FIXED + len(compressed), self._chunk_start,
                                            self._chunk_end, len(data), zlib.crc32(data), 4, b"zstd", len(compressed)))
        self._stream.write(compressed)
        chunk_length = 9 + _CHUNK_FIXED + len(compressed)
        indexes, offsets = self._message_indexes(start + chunk_length)
        self._stream.write(indexes)
        self._chunk_indexes.append(_chunk_index(self._chunk_start, self._chunk_end, start, chunk_length, offsets,
                                                len(indexes), len(compressed), len(data)))
        self._chunk = bytearray()
        self._chunk_start = self._chunk_end = 0
        self._ix_channel, self._ix_time, self._ix_offset = [], [], []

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
        order = np.array(self._channel_order, np.int64)
        stats = _statistics(self, order)
        groups = ((Opcode.SCHEMA, self._schemas.values()), (Opcode.CHANNEL, self._channels.values()),
                  (Opcode.STATISTICS, [stats]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                  (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
                  (Opcode.METADATA_INDEX, self._metadata_indexes))
        for opcode, records in groups:
            group_start = summary.count
            for rec in records:
                if isinstance(rec, bytes):
                    summary.write(rec)
                else:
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


def _channel_map(ids: list[int] | np.ndarray, values: list[int] | np.ndarray) -> bytes:
    """A record's map of channel id -> uint64, as the library writes it: its byte length, then the pairs."""
    pairs = np.empty(len(ids), _CHANNEL_OFFSET)
    pairs["channel"] = ids
    pairs["value"] = values
    return struct.pack("<I", pairs.nbytes) + pairs.tobytes()


def _chunk_index(start: int, end: int, offset: int, length: int, index_offsets: dict[int, int], index_length: int,
                 compressed: int, uncompressed: int) -> bytes:
    """A ChunkIndex record (zstd), the bytes of the library's `ChunkIndex.write`."""
    body = (struct.pack("<QQQQ", start, end, offset, length) + _channel_map(list(index_offsets),
                                                                          list(index_offsets.values()))
            + struct.pack("<QI4sQQ", index_length, 4, b"zstd", compressed, uncompressed))
    return struct.pack("<BQ", Opcode.CHUNK_INDEX, len(body)) + body


def _statistics(w: ChunkedWriter, order: np.ndarray) -> bytes:
    """The Statistics record, the bytes of the library's `Statistics.write` (channel counts in the
    order of each channel's first message)."""
    counts = w._channel_counts[order] if len(order) else np.zeros(0, np.int64)
    body = (struct.pack("<QHIIIIQQ", w._messages, len(w._schemas), len(w._channels), w._attachments, w._metadata,
                        len(w._chunk_indexes), w._start_time, w._end_time) + _channel_map(order, counts))
    return struct.pack("<BQ", Opcode.STATISTICS, len(body)) + body
