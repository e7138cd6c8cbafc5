"""The fast MCAP writer writes exactly the bytes of the mcap library's own Writer, and its files read
back with the library's indexed reader, CRCs checked."""

import io
import random

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from logging_tools.mcap_writer import ChunkedWriter

pytestmark = pytest.mark.timeout(60)  # no processes: seconds, even under load


def _calls(w, rnd: random.Random, messages: int) -> None:
    """The same sequence of calls for both writers: attachments and metadata between chunks and inside
    one, a channel registered mid-run, log times out of order, empty and large payloads."""
    w.start(profile="", library="fleetsim-test")
    w.add_attachment(0, 0, "scenario.toml", "application/toml", b"name = 'x'\n")
    sid = w.register_schema("a", "jsonschema", b"{}")
    chans = [w.register_channel(f"fleet/r/ship/{i}/state", "json", sid) for i in range(3)]
    w.add_metadata("fleetsim", {"engine": "inprocess"})
    for k in range(messages):
        data = rnd.randbytes(rnd.choice((0, 150, 3000)))
        w.add_message(rnd.choice(chans), log_time=rnd.randint(0, 10**12), data=data, publish_time=k, sequence=k)
        if k == messages // 3:
            sid2 = w.register_schema("b", "jsonschema", b'{"type": "object"}')
            chans.append(w.register_channel("fleet/r/events", "json", sid2))
            w.add_attachment(1, 2, "mid.txt", "text/plain", b"between")
    w.add_metadata("recorder", {"counts": "{}"})
    w.finish()


@pytest.mark.parametrize("chunk_size", [512, 32768, 262144])
def test_same_bytes_as_the_library_writer(chunk_size):
    ours, theirs = io.BytesIO(), io.BytesIO()
    _calls(Writer(theirs, chunk_size=chunk_size, compression=CompressionType.ZSTD), random.Random(7), 3000)
    _calls(ChunkedWriter(ours, chunk_size=chunk_size), random.Random(7), 3000)
    assert len(theirs.getvalue()) > 10_000
    assert ours.getvalue() == theirs.getvalue()


def test_at_a_run_s_zstd_level_the_bytes_are_the_library_s_at_that_level(monkeypatch):
    """Runs compress at level 1 (mcap_io.ZSTD_LEVEL); the library's writer, made to compress at that
    level too, writes the same bytes."""
    import zstandard
    from mcap import writer as library

    from logging_tools.mcap_io import ZSTD_LEVEL

    assert ZSTD_LEVEL != 3
    at_level = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
    monkeypatch.setattr(library.zstandard, "compress", at_level.compress)
    ours, theirs = io.BytesIO(), io.BytesIO()
    _calls(Writer(theirs, chunk_size=32768, compression=CompressionType.ZSTD), random.Random(5), 3000)
    _calls(ChunkedWriter(ours, chunk_size=32768, zstd_level=ZSTD_LEVEL), random.Random(5), 3000)
    assert ours.getvalue() == theirs.getvalue()
    default = io.BytesIO()
    _calls(ChunkedWriter(default, chunk_size=32768), random.Random(5), 3000)
    assert default.getvalue() != ours.getvalue()  # the level really changed what was written


@pytest.mark.parametrize("level", [1, 3])
def test_reads_back_with_crcs_checked(level):
    buf = io.BytesIO()
    _calls(ChunkedWriter(buf, chunk_size=4096, zstd_level=level), random.Random(3), 2000)
    buf.seek(0)
    reader = make_reader(buf, validate_crcs=True)
    summary = reader.get_summary()
    assert summary.statistics.message_count == 2000
    assert len(summary.chunk_indexes) > 10
    seqs = sorted(m.sequence for _, _, m in reader.iter_messages())
    assert seqs == list(range(2000))
    assert [a.name for a in reader.iter_attachments()] == ["scenario.toml", "mid.txt"]
    assert [m.name for m in reader.iter_metadata()] == ["fleetsim", "recorder"]


def test_empty_file_is_the_library_s():
    ours, theirs = io.BytesIO(), io.BytesIO()
    for w in (Writer(theirs, compression=CompressionType.ZSTD), ChunkedWriter(ours)):
        w.start(library="x")
        w.finish()
    assert ours.getvalue() == theirs.getvalue()
