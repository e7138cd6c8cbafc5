"""The fast MCAP reader yields what the mcap library's StreamReader yields, record for record, for
files the library's own Writer writes (zstd, lz4 and uncompressed chunks, and no chunks at all), for
a recorded run, and for every cut of a file a killed writer could leave."""

import io
import random

import pytest
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from test_mcap_writer import _calls

from logging_tools.mcap_reader import RawMessage, records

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

    from fleet.scenario import load_scenario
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
