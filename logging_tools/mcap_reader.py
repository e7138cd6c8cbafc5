"""A fast MCAP reader: every record of the data section in file order, the messages as light
tuples, what `mcap.stream_reader.StreamReader(emit_chunks=False)` yields otherwise.

Why: the library parses each message record through its stream object into a `Message`, a cost per
record that dominates `fleet report`, `fleet figure` and `fleet replay` on a long run of a large
fleet (bench/bench_replay.py measures both readers side by side). This reader walks
the records with `struct.unpack_from` over the file's bytes and a chunk's decompressed bytes, makes a
`RawMessage` (a named tuple with the library Message's field names) for each message, and leaves
every other record to the library's own classes.

`read` uses the file's summary when it has one whose CRC holds (the footer gives where the summary
starts; its Chunk Index records give where every chunk starts and how long it is; its Attachment and
Metadata Index records where those are): a chunk that does not hold (CRC mismatch, sizes that do
not fit, a record head that disagrees with its index) is skipped alone and reported as `Damage`,
and the reading goes on at the next chunk the index names. A file without a footer (a recorder
killed mid-write) is read sequentially up to its last complete record, as the library's reader does
before it raises; so is a file whose summary or footer does not hold, and the reading says so.
`records` is that sequential scan alone.
"""

from __future__ import annotations

import gc
import struct
import warnings
import zlib
from bisect import bisect_right
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from io import BytesIO
from typing import NamedTuple

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, ChunkIndex, Footer, Metadata, Schema

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
_MESSAGE_FIXED = struct.Struct("<HIQQ")  # channel, sequence, log time, publish time
_CHUNK_FIXED = struct.Struct("<QQQII")  # start time, end time, uncompressed size, crc, compression length
_U64 = struct.Struct("<Q")
# records outside chunks this reader builds with the library's classes (the others are skipped)
_LIBRARY_RECORDS = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.ATTACHMENT: Attachment,
                    Opcode.METADATA: Metadata, Opcode.FOOTER: Footer}


class RawMessage(NamedTuple):
    """A message record: the library `Message`'s fields, without its object."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


class CutFile(Exception):
    """The bytes end inside a record, or a record does not hold together: the file was cut there."""


MAX_CHUNK_BYTES = 1 << 30  # a chunk said to be larger uncompressed is taken for a damaged size field
# what a cut or damaged record raises on the way: the reading ends there, quietly
DAMAGE = (CutFile, struct.error, UnicodeDecodeError, EOFError, ValueError, OverflowError, MemoryError,
          McapError, zstandard.ZstdError, RuntimeError)


def _chunk_records(buf: bytes, start: int, end: int, out: list) -> None:
    """Append the records inside a chunk's (decompressed) bytes to `out`."""
    pos = start
    unpack_head, unpack_msg = _RECORD_HEAD.unpack_from, _MESSAGE_FIXED.unpack_from
    append, new = out.append, tuple.__new__
    message = Opcode.MESSAGE
    while pos < end:
        if pos + 9 > end:
            raise CutFile
        opcode, length = unpack_head(buf, pos)
        body, pos = pos + 9, pos + 9 + length
        if pos > end:
            raise CutFile
        if opcode == message:
            if length < 22:  # too short for its own fixed fields
                raise CutFile
            append(new(RawMessage, (*unpack_msg(buf, body), buf[body + 22:pos])))
        elif opcode == Opcode.SCHEMA or opcode == Opcode.CHANNEL:
            append(_LIBRARY_RECORDS[opcode].read(ReadDataStream(BytesIO(buf[body:pos]))))


def _decompress(compression: str, data: memoryview, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        return zstandard.decompress(data, size)
    if compression == "lz4":
        import lz4.frame  # the library's optional dependency: only for files that use it

        return lz4.frame.decompress(bytes(data))
    raise CutFile(f"unsupported chunk compression {compression!r}")


def _chunk(buf: memoryview, body: int, end: int) -> bytes:
    """A chunk record's records, decompressed and checked against the chunk's own sizes and CRC."""
    if body + 40 > end:
        raise CutFile("chunk record shorter than its fixed fields")
    _, _, size, crc, clen = _CHUNK_FIXED.unpack_from(buf, body)
    rlen_at = body + 32 + clen
    if rlen_at + 8 > end:
        raise CutFile("compression name longer than the chunk")
    compression = bytes(buf[body + 32:rlen_at]).decode()
    (rlen,) = _U64.unpack_from(buf, rlen_at)
    rstart = rlen_at + 8
    if rstart + rlen > end or size > MAX_CHUNK_BYTES:
        raise CutFile("chunk sizes do not fit its record")
    inner = _decompress(compression, buf[rstart:rstart + rlen], size)
    if len(inner) != size:
        raise CutFile("decompressed size differs from the chunk's")
    if crc and zlib.crc32(inner) != crc:  # zstd raw blocks carry no check
        raise CutFile("CRC mismatch")
    return inner


@contextmanager
def bulk() -> Iterator[None]:
    """The cyclic garbage collector paused while millions of small acyclic objects are made: each of
    its passes would walk all of them again, a large share of the time spent reading a big run."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def records(data: bytes) -> tuple[list, bool]:
    """The sequential scan alone: (records in file order, whether the reading reached the footer)
    for a whole file's bytes. Messages are RawMessage tuples; Schema, Channel, Attachment, Metadata
    and Footer are the library's records; index, statistics and summary records are skipped. A
    chunk's records come all or none. Raises ValueError if the bytes do not start with the MCAP magic;
    never for what follows it (a cut or damaged file is read up to the first record that does not
    hold)."""
    with bulk():
        _check_magic(data)
        out: list = []
        stop, footer = _scan(data, memoryview(data), 8, len(data), out)
        return out, footer and data[stop:stop + 8] == MAGIC


def _check_magic(data: bytes) -> None:
    if data[:8] != MAGIC and not (len(data) < 8 and MAGIC.startswith(data)):  # cut inside the magic: empty
        raise ValueError("not an MCAP file (bad magic bytes)")


def _scan(data: bytes, buf: memoryview, pos: int, end: int, out: list) -> tuple[int, bool]:
    """Top-level records from `pos` until `end` or a Footer, appended to `out`. Returns (where the
    reading stopped, whether it stopped at a Footer); it stops, quietly, at the start of the first
    record that does not hold together or does not fit before `end`."""
    start = pos
    try:
        while pos < end:
            start = pos
            if pos + 9 > end:
                raise CutFile
            opcode, length = _RECORD_HEAD.unpack_from(buf, pos)
            body, pos = pos + 9, pos + 9 + length
            if pos > end:
                raise CutFile
            if opcode == Opcode.CHUNK:
                inner = _chunk(buf, body, pos)
                chunk: list = []
                _chunk_records(inner, 0, len(inner), chunk)
                out.extend(chunk)
            elif opcode == Opcode.MESSAGE:
                _chunk_records(data, body - 9, pos, out)
            elif opcode in _LIBRARY_RECORDS:
                out.append(_LIBRARY_RECORDS[opcode].read(ReadDataStream(BytesIO(buf[body:pos]))))
                if opcode == Opcode.FOOTER:
                    return pos, True
        return pos, False
    except DAMAGE:
        return start, False  # cut or damaged from here: what came before is kept
    except Exception as exc:  # noqa: BLE001 - a reader of broken files must not fail on one
        warnings.warn(f"stopped reading at {type(exc).__name__}: {exc}", stacklevel=2)
        return start, False


class Damage(NamedTuple):
    """Bytes of a file that has its footer that could not be read, and what they cost."""

    offset: int  # where the unreadable bytes start in the file
    length: int  # how many bytes were skipped
    what: str  # "chunk" (a chunk the index names) or "records" (top-level records between chunks)
    reason: str
    messages: int | None  # messages lost there, from the chunk's message index (None: not known)


@dataclass
class Reading:
    """What `read` got from a file, and how."""

    records: list  # as `records` gives them, the damaged chunks' records left out
    cut: bool  # no footer at the end: a writer killed mid-write (or a copy cut short), read to the cut
    damage: list[Damage] = field(default_factory=list)
    indexed: bool = False  # read by the summary's chunk index
    note: str = ""  # why a file with a footer was read sequentially, "" otherwise
    message_count: int | None = None  # messages the summary's statistics say the file holds

    @property
    def complete(self) -> bool:
        """Every record the writer wrote was read."""
        return not self.cut and not self.damage

    @property
    def messages_lost(self) -> int | None:
        """Messages the writer wrote that were not read (None: not known)."""
        if not self.damage:
            return 0
        if self.message_count is not None:
            return self.message_count - sum(1 for r in self.records if type(r) is RawMessage)
        known = [d.messages for d in self.damage]
        return None if None in known else sum(known)  # type: ignore[arg-type]


_FOOTER_RECORD = 9 + 20  # opcode, length, summary start, summary offset start, summary CRC
_FOOTER = struct.Struct("<BQQQI")
_MESSAGE_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel, entries' byte length


class _Summary(NamedTuple):
    start: int  # where the summary section starts: the data section ends there
    chunks: list[ChunkIndex]  # in file order
    marks: list[int]  # offsets of every indexed record (chunks, attachments, metadata), sorted
    message_count: int | None


def read(data: bytes) -> Reading:
    """A whole file's records, by its summary's chunk index when it has a summary that holds (one
    damaged chunk then costs that chunk alone), else by the sequential scan. Raises ValueError if the
    bytes do not start with the MCAP magic; never for what follows it."""
    with bulk():
        _check_magic(data)
        summary, why = _summary(data)
        if summary is None:
            return _sequential(data, why)
        return _indexed(data, summary)


def _summary(data: bytes) -> tuple[_Summary | None, str]:
    """The file's summary if it has one that holds, else (None, why not: "" for a file that simply
    has no footer or no summary)."""
    n = len(data)
    foot = n - 8 - _FOOTER_RECORD
    if n < 8 + _FOOTER_RECORD + 8 or data[-8:] != MAGIC:
        return None, ""
    opcode, length, start, offset_start, crc = _FOOTER.unpack_from(data, foot)
    if opcode != Opcode.FOOTER or length != 20:
        return None, "the footer is damaged"
    if start == 0:
        return None, ""  # no summary section: nothing to index by
    if not 8 < start <= foot or not (offset_start == 0 or start <= offset_start <= foot):
        return None, "the footer's summary offsets point outside the file"
    if crc and zlib.crc32(memoryview(data)[start:foot + 9 + 16]) != crc:
        return None, "the summary or the footer does not match its CRC"
    chunks: list[ChunkIndex] = []
    marks: list[int] = []
    message_count = None
    buf = memoryview(data)
    pos = start
    try:
        while pos < foot:
            opcode, length = _RECORD_HEAD.unpack_from(buf, pos)
            body, pos = pos + 9, pos + 9 + length
            if pos > foot:
                raise CutFile
            if opcode == Opcode.CHUNK_INDEX:
                chunks.append(ChunkIndex.read(ReadDataStream(BytesIO(buf[body:pos]))))
            elif opcode in (Opcode.ATTACHMENT_INDEX, Opcode.METADATA_INDEX):
                marks.append(_U64.unpack_from(buf, body)[0])
            elif opcode == Opcode.STATISTICS:
                message_count = _U64.unpack_from(buf, body)[0]
    except DAMAGE:
        return None, "the summary's records do not hold together"
    chunks.sort(key=lambda c: c.chunk_start_offset)
    end = 8
    for c in chunks:
        if c.chunk_start_offset < end or c.chunk_length < 9 + 40:
            return None, "the summary's chunk index does not fit the file"
        end = c.chunk_start_offset + c.chunk_length
    if end > start or any(not 8 <= m < start for m in marks):
        return None, "the summary's indexes point outside the data section"
    marks = sorted({*marks, *(c.chunk_start_offset for c in chunks), start})
    return _Summary(start, chunks, marks, message_count), ""


def _sequential(data: bytes, why: str) -> Reading:
    """The sequential scan, and what it means for a file with or without its footer."""
    out: list = []
    buf = memoryview(data)
    stop, footer = _scan(data, buf, 8, len(data), out)
    if footer:
        if data[stop:stop + 8] != MAGIC:
            why = why or "the magic after the footer is damaged"
        return Reading(out, cut=False, note=f"{why}: read sequentially" if why else "")
    if data[-8:] != MAGIC or len(data) <= 8 + 9:
        return Reading(out, cut=True)  # a writer killed before its footer: today's reading up to the cut
    if stop == len(data) - 8:  # every record read; only the footer itself did not hold
        return Reading(out, cut=False, note=f"{why or 'the footer is damaged'}: read sequentially")
    # it ends with the magic but the scan stopped: a finished file damaged where the scan stopped
    note = f"{why or 'the footer is damaged'}: read sequentially, nothing after the first damage could be located"
    return Reading(out, cut=False, note=note,
                   damage=[Damage(stop, len(data) - stop, "records", "does not hold together", None)])


def _indexed(data: bytes, s: _Summary) -> Reading:
    buf = memoryview(data)
    out: list = []
    damage: list[Damage] = []
    by_offset = {c.chunk_start_offset: c for c in s.chunks}
    marks = s.marks
    pos = 8
    while pos < s.start:
        c = by_offset.get(pos)
        if c is not None:
            end = pos + c.chunk_length
            try:
                opcode, length = _RECORD_HEAD.unpack_from(buf, pos)
                if opcode != Opcode.CHUNK or 9 + length != c.chunk_length:
                    raise CutFile("record head differs from the chunk index")
                inner = _chunk(buf, pos + 9, end)
                chunk: list = []
                _chunk_records(inner, 0, len(inner), chunk)
                out.extend(chunk)
            except DAMAGE as exc:
                damage.append(Damage(pos, c.chunk_length, "chunk", str(exc) or type(exc).__name__,
                                     _indexed_messages(buf, c, s.start)))
            pos = end
            if c.message_index_length and pos < s.start and \
                    end + c.message_index_length <= marks[bisect_right(marks, pos)]:
                pos = end + c.message_index_length  # the chunk's message index records: not needed here
            continue
        nxt = marks[bisect_right(marks, pos)]  # the next record the summary locates (the summary last)
        stop, _ = _scan(data, buf, pos, nxt, out)
        if stop < nxt:
            damage.append(Damage(stop, nxt - stop, "records", "does not hold together", None))
        pos = nxt
    _scan(data, buf, s.start, len(data), out)  # the summary's own records and the footer, as a scan gives them
    return Reading(out, cut=False, damage=damage, indexed=True, message_count=s.message_count)


def _indexed_messages(buf: memoryview, c: ChunkIndex, data_end: int) -> int | None:
    """The messages a chunk held, from its message index records (None if those do not hold)."""
    n = 0
    for offset in c.message_index_offsets.values():
        if not 8 <= offset <= data_end - 15:
            return None
        opcode, length, _, entries = _MESSAGE_INDEX_HEAD.unpack_from(buf, offset)
        if opcode != Opcode.MESSAGE_INDEX or length != 6 + entries or entries % 16:
            return None
        n += entries // 16
    return n
