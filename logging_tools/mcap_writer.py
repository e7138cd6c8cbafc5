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
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import IO, NamedTuple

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
_MESSAGE_DTYPE = np.dtype([("op", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
                           ("log", "<u8"), ("publish", "<u8")])  # _MESSAGE_HEAD as a packed numpy record
_MESSAGE_VOID = np.dtype(f"V{_MESSAGE_RECORD}")  # a header's bytes as one item (tolist: bytes)
# a Chunk record up to its data: opcode, length, start, end, uncompressed size and CRC, "zstd", data length
_CHUNK_HEAD = struct.Struct("<BQQQQII4sQ")
_CHUNK_FIXED = 8 + 8 + 8 + 4 + 4 + 4 + 8  # bytes of a Chunk record's body before its data
_INDEX_HEAD = np.dtype([("op", "u1"), ("length", "<u8"), ("channel", "<u2"), ("entries", "<u4")])  # 15 bytes
_AT_INDEX_HEAD = np.arange(_INDEX_HEAD.itemsize)
_AT_INDEX_ENTRY = np.arange(16)  # a MessageIndex entry: log time, offset
_CHANNEL_OFFSET = np.dtype([("channel", "<u2"), ("value", "<u8")])  # a map entry of ChunkIndex and Statistics


class ChunkError(Exception):
    """A chunk that could not be compressed (the background's failure, raised in the writer's thread)."""


class _Closed(NamedTuple):
    """A closed chunk's record fields but its data, and its message indexes."""

    start: int
    end: int
    size: int  # uncompressed
    indexes: bytes
    ids: list[int]  # the channel of each MessageIndex record, in order
    at: list[int]  # each one's offset from the first


def _compress(zstd: zstandard.ZstdCompressor, data: bytes) -> tuple[bytes, int]:
    return zstd.compress(data), zlib.crc32(data)


class ChunkedWriter:
    """Schemas, channels, messages, attachments and metadata into a zstd-chunked, indexed MCAP.

    Messages go in one at a time (`add_message`) or a batch at a time (`add_messages`: one Python
    call for many, the same bytes as the calls one by one). A chunk's index is built when the chunk
    is closed, from flat lists of (channel, log time, offset), with numpy."""

    def __init__(self, stream: IO[bytes], chunk_size: int = 1024 * 1024, zstd_level: int = 3,
                 background: bool = False, fail: Callable[[str], Exception] = ChunkError) -> None:
        """zstd_level 3 is what `zstandard.compress`, and so the library's writer, uses. `background`:
        a closed chunk is compressed on a thread of its own (zstd lets go of the GIL) while the next
        one fills, and written when that one closes (or at the next record or `finish`), the same
        bytes in the same order; one whose compression failed raises `fail(reason)` then."""
        self._stream = stream
        self._pool = ThreadPoolExecutor(1, "mcap-zstd") if background else None
        self._pending: tuple[_Closed, Future] | None = None
        self._fail = fail
        self._chunk_size = chunk_size
        self._zstd = zstandard.ZstdCompressor(level=zstd_level)
        self._records = RecordBuilder()  # records outside chunks, flushed to the stream at once
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk = bytearray()
        self._chunk_start = 0
        self._chunk_end = 0
        # the open chunk's messages in order, for its index: the batches' (channel, log time, offset in
        # the chunk) as arrays, then those added one at a time since the last batch, as lists
        self._ix_batches: list[tuple[np.ndarray, np.ndarray | int, np.ndarray]] = []
        self._ix_channel: list[int] = []
        self._ix_time: list[int] = []
        self._ix_offset: list[int] = []
        self._in_chunk = 0  # messages in the open chunk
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
        self._drain()  # the file in the order of the calls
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
        if not self._in_chunk or lo < self._chunk_start:
            self._chunk_start = lo
        if hi > self._chunk_end:
            self._chunk_end = hi

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        chunk = self._chunk
        self._times(log_time, log_time)
        self._messages += 1
        self._in_chunk += 1
        self._ix_channel.append(channel_id)
        self._ix_time.append(log_time)
        self._ix_offset.append(len(chunk))
        chunk += _MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time,
                                    publish_time)
        chunk += data
        if len(chunk) > self._chunk_size:
            self._finalize_chunk()

    def add_messages(self, channel_ids: Sequence[int] | np.ndarray, sequences: Sequence[int] | np.ndarray,
                     log_time: int | Sequence[int], publish_time: int | Sequence[int], datas: Sequence[bytes]) -> None:
        """Messages in order, with one log and publish time for all (an int) or one each (a sequence):
        the bytes `add_message` writes for each in turn (chunks close after the same message).

        The records' headers are packed at once, as one numpy array of the header's layout, whose
        rows (`tolist` of its 31-byte void view: one bytes object each, at C speed) are joined with
        the payloads."""
        n = len(datas)
        if not n:
            return
        lens = np.fromiter(map(len, datas), np.int64, n)
        channels = np.asarray(channel_ids, np.int64)
        seqs = np.asarray(sequences, np.int64)
        logs = log_time if isinstance(log_time, int) else np.asarray(log_time, np.uint64)
        pubs = publish_time if isinstance(publish_time, int) else np.asarray(publish_time, np.uint64)
        lo = 0
        while lo < n:
            ends = np.cumsum(lens[lo:] + _MESSAGE_RECORD)
            ends += len(self._chunk)
            # the per-message path closes the chunk after the first message that takes it past its size
            hi = n if ends[-1] <= self._chunk_size else lo + int(np.searchsorted(ends, self._chunk_size, "right")) + 1
            k = hi - lo
            ends = ends[:k]
            head = np.empty(k, _MESSAGE_DTYPE)
            head["op"] = Opcode.MESSAGE
            head["length"] = lens[lo:hi] + _MESSAGE_FIXED
            head["channel"] = channels[lo:hi]
            head["sequence"] = seqs[lo:hi]
            if isinstance(logs, int):
                head["log"] = t = logs
                self._times(t, t)
            else:
                head["log"] = t = logs[lo:hi]
                self._times(int(t.min()), int(t.max()))
            head["publish"] = pubs if isinstance(pubs, int) else pubs[lo:hi]
            self._index_batch(channels[lo:hi], t, ends - (lens[lo:hi] + _MESSAGE_RECORD))
            self._messages += k
            self._in_chunk += k
            parts: list = [None] * (2 * k)
            parts[::2] = head.view(_MESSAGE_VOID).tolist()
            parts[1::2] = datas[lo:hi] if lo or hi < n else datas
            self._chunk += b"".join(parts)
            if len(self._chunk) > self._chunk_size:
                self._finalize_chunk()
            lo = hi

    def _index_batch(self, channels: np.ndarray | None, times: np.ndarray | int | None,
                     offsets: np.ndarray | None) -> None:
        """A batch's index entries after the messages added one at a time before it (None: only those)."""
        if self._ix_channel:
            self._ix_batches.append((np.array(self._ix_channel, np.int64), np.array(self._ix_time, np.uint64),
                                     np.array(self._ix_offset, np.int64)))
            self._ix_channel, self._ix_time, self._ix_offset = [], [], []
        if channels is not None:
            self._ix_batches.append((channels, times, offsets))

    def _message_indexes(self) -> tuple[bytes, list[int], list[int]]:
        """The open chunk's MessageIndex records (one per channel, in the order of its first message
        in the chunk, entries in write order), their channels and offsets from the first; counts the
        messages."""
        self._index_batch(None, None, None)
        batches = self._ix_batches
        channel = np.concatenate([c for c, _, _ in batches])
        times = np.concatenate([np.full(len(c), t, np.uint64) if isinstance(t, int) else t for c, t, _ in batches])
        offset = np.concatenate([o for _, _, o in batches])
        n, top = len(channel), int(channel.max())
        first = np.empty(top + 1, np.int64)
        first[channel[::-1]] = np.arange(n - 1, -1, -1)  # the last assignment to an index stays: the first message
        per_id = np.bincount(channel, minlength=top + 1)
        ids = np.flatnonzero(per_id)
        ids = ids[np.argsort(first[ids])]  # channels in the order of their first message
        counts = per_id[ids]
        rank = np.empty(top + 1, np.uint16 if len(ids) < 1 << 16 else np.int64)  # 16 bits: a radix sort
        rank[ids] = np.arange(len(ids))
        group = rank[channel]
        perm = np.argsort(group, kind="stable")
        entries = np.empty((n, 2), "<u8")
        entries[:, 0] = times[perm]
        entries[:, 1] = offset[perm]
        sizes = 15 + 16 * counts
        starts = np.zeros(len(ids), np.int64)
        np.cumsum(sizes[:-1], out=starts[1:])
        head = np.empty(len(ids), _INDEX_HEAD)
        head["op"] = Opcode.MESSAGE_INDEX
        head["length"] = 6 + 16 * counts
        head["channel"] = ids
        head["entries"] = 16 * counts
        out = np.empty(int(starts[-1] + sizes[-1]), np.uint8)
        out[(starts[:, None] + _AT_INDEX_HEAD).ravel()] = head.view(np.uint8)
        # entry j (in channel order) follows the heads of its group and every group before it
        at_entry = 16 * np.arange(n) + 15 * (group[perm].astype(np.int64) + 1)
        out[(at_entry[:, None] + _AT_INDEX_ENTRY).ravel()] = entries.view(np.uint8).ravel()
        if top >= len(self._channel_counts):
            self._channel_counts = np.concatenate([self._channel_counts, np.zeros(top + 1 - len(self._channel_counts),
                                                                                 np.int64)])
        new = self._channel_counts[ids] == 0
        self._channel_order.extend(ids[new].tolist())
        self._channel_counts[ids] += counts
        return out.tobytes(), ids.tolist(), starts.tolist()

    def _finalize_chunk(self) -> None:
        if not self._in_chunk:
            return
        data = bytes(self._chunk)
        closed = _Closed(self._chunk_start, self._chunk_end, len(data), *self._message_indexes())
        self._chunk = bytearray()
        self._chunk_start = self._chunk_end = 0
        self._ix_batches = []
        self._in_chunk = 0
        if self._pool is None:
            self._write_chunk(closed, *_compress(self._zstd, data))
            return
        work = self._pool.submit(_compress, self._zstd, data)
        self._drain()  # the chunk before, compressed while this one filled
        self._pending = (closed, work)

    def _drain(self) -> None:
        """Write the chunk compressing in the background, if any, once it is compressed."""
        if self._pending is None:
            return
        closed, work = self._pending
        self._pending = None
        try:
            compressed, crc = work.result()
        except Exception as exc:  # noqa: BLE001 - whatever stopped zstd ends the file here, in one line
            if self._pool is not None:
                self._pool.shutdown(wait=False, cancel_futures=True)
            failure = self._fail(f"cannot compress a chunk: {type(exc).__name__}: {exc}")
            raise failure from exc
        self._write_chunk(closed, compressed, crc)

    def _write_chunk(self, closed: _Closed, compressed: bytes, crc: int) -> None:
        start = self._stream.tell()
        self._stream.write(_CHUNK_HEAD.pack(Opcode.CHUNK, _CHUNK_FIXED + len(compressed), closed.start, closed.end,
                                            closed.size, crc, 4, b"zstd", len(compressed)))
        self._stream.write(compressed)
        chunk_length = 9 + _CHUNK_FIXED + len(compressed)
        self._stream.write(closed.indexes)
        offsets = dict(zip(closed.ids, [start + chunk_length + at for at in closed.at], strict=True))
        self._chunk_indexes.append(_chunk_index(closed.start, closed.end, start, chunk_length, offsets,
                                                len(closed.indexes), len(compressed), closed.size))

    def close_chunks(self, write: bool = True) -> None:
        """The chunk compressing in the background written (unless not `write`: the stream failed), and
        the thread ended: for a writer cut off without `finish` (what it completed stays, the open
        chunk is not written)."""
        try:
            if write:
                self._drain()
        finally:
            if self._pool is not None:
                self._pool.shutdown()
                self._pool = None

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
        self.close_chunks()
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
