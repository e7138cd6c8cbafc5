"""The fast MCAP reader yields what the mcap library's StreamReader yields, record for record, for
files the library's own Writer writes (zstd, lz4 and uncompressed chunks, and no chunks at all), for
a recorded run, and for every cut of a file a killed writer could leave."""

import io
import random
import struct
import warnings

import pytest
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from test_mcap_writer import _calls

from logging_tools.mcap_reader import RawMessage, read, records

KEPT = (Schema, Channel, Attachment, Metadata, Footer)  # what the fast reader keeps besides messages


def _key(rec) -> tuple:
    if isinstance(rec, (Message, RawMessage)):
        return ("message", rec.channel_id, rec.sequence, rec.log_time, rec.publish_time, bytes(rec.data))
    return (type(rec).__name__, repr(rec))


def library_records(data: bytes) -> tuple[list[tuple], bool]:
    """What the library's stream reader yields before it ends or raises (a cut file)."""
    out = []
    try:
        for rec in StreamReader(io.BytesIO(data), skip_magic=False, emit_chunks=False).records:
            if isinstance(rec, (Message, *KEPT)):
                out.append(_key(rec))
    except Exception:  # noqa: BLE001 - the library raises at the cut, of whatever type
        return out, False
    return out, True


def written(compression: CompressionType, chunked: bool = True, messages: int = 2000, seed: int = 3) -> bytes:
    f = io.BytesIO()
    _calls(Writer(f, chunk_size=8192, compression=compression, use_chunking=chunked), random.Random(seed), messages)
    return f.getvalue()


@pytest.mark.parametrize(("compression", "chunked"), [(CompressionType.ZSTD, True), (CompressionType.LZ4, True),
                                                      (CompressionType.NONE, True), (CompressionType.NONE, False)])
def test_same_records_as_the_library_reader(compression, chunked):
    data = written(compression, chunked)
    got, complete = records(data)
    want, whole = library_records(data)
    assert whole and complete
    assert sum(1 for r in got if isinstance(r, RawMessage)) == 2000
    assert [_key(r) for r in got] == want


def test_a_recorded_run_reads_the_same(tmp_path):
    from fleetrun import paper_scenario

    from fleet.scenario_toml import load_scenario
    from launch.inprocess import run_inprocess
    from launch.runinfo import run_metadata
    from logging_tools.mcap_io import RunWriter

    sc, text = load_scenario(paper_scenario(tmp_path, 5.0, name="rd", faults=""))
    path = tmp_path / "run.mcap"
    w = RunWriter.for_scenario(path, sc, text, run_metadata(sc, "rd", "inprocess", "lockstep"))
    run_inprocess(sc, "rd", lambda k, d, ns: w.write(k, d, ns, ns), progress=False)
    w.close()
    data = path.read_bytes()
    got, complete = records(data)
    want, whole = library_records(data)
    assert whole and complete
    assert sum(1 for r in got if isinstance(r, RawMessage)) > 3 * 500 * 3  # states, commands, guidance
    assert [_key(r) for r in got] == want


def test_every_cut_reads_what_the_library_reads_before_it_stops():
    """A writer killed at any byte: the records before the cut, none invented, never an exception."""
    data = written(CompressionType.ZSTD, messages=600, seed=11)
    rnd = random.Random(5)
    cuts = sorted({0, 8, 9, 17, len(data) - 8, len(data) - 1, *rnd.sample(range(8, len(data)), 150)})
    for cut in cuts:
        got, complete = records(data[:cut])
        want, _ = library_records(data[:cut])
        assert not complete, cut
        assert [_key(r) for r in got] == want, cut


def test_damaged_chunk_keeps_what_came_before():
    """Bytes overwritten inside a chunk's compressed data: the reader stops there, keeps the records
    before that chunk and says the file is not complete (no exception)."""
    data = bytearray(written(CompressionType.ZSTD, messages=600, seed=2))
    whole, _ = records(bytes(data))
    mid = len(data) // 2
    data[mid:mid + 64] = b"\xff" * 64
    got, complete = records(bytes(data))
    assert not complete
    assert 0 < len(got) < len(whole)
    assert [_key(r) for r in got] == [_key(r) for r in whole[:len(got)]]


def test_not_mcap_is_refused():
    with pytest.raises(ValueError, match="not an MCAP file"):
        records(b"PK\x03\x04 a zip, not a run")


def _top_level(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of each top-level record of a whole file."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, op, length))
        if op == Opcode.FOOTER:
            break
        pos += 9 + length
    return out


def _first(data: bytes, opcode: int) -> int:
    return next(off for off, op, _ in _top_level(data) if op == opcode)


def test_a_message_record_too_short_for_its_fields_ends_the_reading():
    """Unchunked: a message whose length (10) cannot hold channel, sequence and times is damage,
    not a message with empty data and times borrowed from the next record."""
    data = bytearray(written(CompressionType.NONE, chunked=False, messages=50))
    off = _first(bytes(data), Opcode.MESSAGE)
    before = records(bytes(data[:off]))[0]
    struct.pack_into("<Q", data, off + 1, 10)
    got, complete = records(bytes(data))
    assert not complete and [_key(r) for r in got] == [_key(r) for r in before]


@pytest.mark.parametrize("field", ["compression_length", "records_length", "uncompressed_size"])
def test_a_chunk_whose_sizes_do_not_hold_ends_the_reading(field):
    """A chunk's own size fields pointing past its record, or an absurd uncompressed size (which
    would allocate 2**60 bytes): the reading stops before that chunk, without an exception."""
    data = bytearray(written(CompressionType.ZSTD, messages=300))
    off = _first(bytes(data), Opcode.CHUNK)
    body = off + 9
    (clen,) = struct.unpack_from("<I", data, body + 28)
    at = {"uncompressed_size": (body + 16, "<Q", 2**60), "compression_length": (body + 28, "<I", 2**31),
          "records_length": (body + 32 + clen, "<Q", 2**40)}[field]
    struct.pack_into(at[1], data, at[0], at[2])
    got, complete = records(bytes(data))
    assert not complete
    assert not any(isinstance(r, RawMessage) for r in got)  # everything before the first chunk only
    assert [_key(r) for r in got] == [_key(r) for r in records(bytes(data[:off]))[0]]


def test_random_damage_never_raises():
    """2000 files, each with 1-4 random bytes overwritten, in all four layouts: the reader always
    returns (what it could read, complete or not); it never raises, and every failure on the way is
    one it expects of damage (no warning about an unexpected one)."""
    rnd = random.Random(17)
    files = [written(c, ch, messages=200, seed=1) for c, ch in
             ((CompressionType.ZSTD, True), (CompressionType.LZ4, True), (CompressionType.NONE, True),
              (CompressionType.NONE, False))]
    for i in range(2000):
        data = bytearray(files[i % 4])
        for _ in range(rnd.randint(1, 4)):
            data[rnd.randrange(8, len(data))] = rnd.randrange(256)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            got, complete = records(bytes(data))
        assert isinstance(got, list) and isinstance(complete, bool)


def test_random_damage_by_the_index_never_raises_nor_invents():
    """The same damage read by `read` (the summary's chunk index): it never raises nor warns, and in
    chunked files (every message under its chunk's CRC, the summary under its own) every message it
    returns is the intact file's, in the intact file's order: damage drops messages, never alters one;
    and read by the index, nothing is lost that is not reported as damage."""
    rnd = random.Random(23)
    layouts = ((CompressionType.ZSTD, True), (CompressionType.LZ4, True), (CompressionType.NONE, True),
               (CompressionType.NONE, False))
    files = [written(c, ch, messages=200, seed=1) for c, ch in layouts]
    intact = [[_key(r) for r in read(f).records if isinstance(r, RawMessage)] for f in files]
    for i in range(2000):
        data = bytearray(files[i % 4])
        for _ in range(rnd.randint(1, 4)):
            data[rnd.randrange(8, len(data))] = rnd.randrange(256)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            r = read(bytes(data))
        if layouts[i % 4][1]:
            got = iter(intact[i % 4])
            assert all(any(k == x for x in got) for k in (_key(m) for m in r.records if isinstance(m, RawMessage)))
            n = sum(1 for m in r.records if isinstance(m, RawMessage))
            if r.indexed:
                assert n + r.messages_lost == 200 and (r.damage or n == 200)
