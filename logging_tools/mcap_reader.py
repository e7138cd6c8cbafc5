"""A fast sequential MCAP reader: every record of the data section in file order, the messages as
light tuples, what `mcap.stream_reader.StreamReader(emit_chunks=False)` yields otherwise.

Why: the library parses each message record through its stream object into a `Message` (about 5 us
a message here: 8.5 s for the 1.6 million records of a 40 s, 100-ship run), which made reading a
long run the slowest part of `fleet report`, `fleet figure` and `fleet replay`. This reader walks
the records with `struct.unpack_from` over the file's bytes and a chunk's decompressed bytes, makes a
`RawMessage` (a named tuple with the library Message's field names) for each message, and leaves
every other record to the library's own classes. A cut file (a recorder killed mid-write) is read
up to its last complete record, as the library's reader does before it raises; a chunk whose
CRC does not match its bytes (the library checks it only when asked) ends the reading there too.
"""

from __future__ import annotations

import gc
import struct
import warnings
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from io import BytesIO
from typing import NamedTuple

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Footer, Metadata, Schema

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
        raise CutFile
    _, _, size, crc, clen = _CHUNK_FIXED.unpack_from(buf, body)
    rlen_at = body + 32 + clen
    if rlen_at + 8 > end:
        raise CutFile
    compression = bytes(buf[body + 32:rlen_at]).decode()
    (rlen,) = _U64.unpack_from(buf, rlen_at)
    rstart = rlen_at + 8
    if rstart + rlen > end or size > MAX_CHUNK_BYTES:
        raise CutFile
    inner = _decompress(compression, buf[rstart:rstart + rlen], size)
    if len(inner) != size or (crc and zlib.crc32(inner) != crc):  # zstd raw blocks carry no check
        raise CutFile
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
    """(records in file order, whether the reading reached the footer) for a whole file's bytes.
    Messages are RawMessage tuples; Schema, Channel, Attachment, Metadata and Footer are the
    library's records; index, statistics and summary records are skipped. A chunk's records come
    all or none. Raises ValueError if the bytes do not start with the MCAP magic; never for what
    follows it (a cut or damaged file is read up to the first record that does not hold)."""
    with bulk():
        return _records(data)


def _records(data: bytes) -> tuple[list, bool]:
    if len(data) < 8 and MAGIC.startswith(data):
        return [], False  # cut inside the magic
    if data[:8] != MAGIC:
        raise ValueError("not an MCAP file (bad magic bytes)")
    buf = memoryview(data)
    n = len(buf)
    out: list = []
    pos = 8
    try:
        while True:
            if pos + 9 > n:
                raise CutFile
            opcode, length = _RECORD_HEAD.unpack_from(buf, pos)
            body, pos = pos + 9, pos + 9 + length
            if pos > n:
                raise CutFile
            if opcode == Opcode.CHUNK:
                inner = _chunk(buf, body, pos)
                chunk: list = []
                _chunk_records(inner, 0, len(inner), chunk)
                out.extend(chunk)
            elif opcode == Opcode.MESSAGE:
                _chunk_records(data, body - 9, pos, out)
            elif opcode in _LIBRARY_RECORDS:
                rec = _LIBRARY_RECORDS[opcode].read(ReadDataStream(BytesIO(buf[body:pos])))
                out.append(rec)
                if opcode == Opcode.FOOTER:
                    return out, bytes(buf[pos:pos + 8]) == MAGIC
    except DAMAGE:
        return out, False  # cut or damaged from here: what came before is kept
    except Exception as exc:  # noqa: BLE001 - a reader of broken files must not fail on one
        warnings.warn(f"stopped reading at {type(exc).__name__}: {exc}", stacklevel=2)
        return out, False
