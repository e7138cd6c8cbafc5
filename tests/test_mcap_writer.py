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


@pytest.mark.parametrize("background", [False, True], ids=["in-line", "background"])
@pytest.mark.parametrize("chunk_size", [512, 32768, 262144])
def test_same_bytes_as_the_library_writer(chunk_size, background):
    """Also with zstd on a worker thread: attachments and metadata between the chunks stay in place."""
    ours, theirs = io.BytesIO(), io.BytesIO()
    _calls(Writer(theirs, chunk_size=chunk_size, compression=CompressionType.ZSTD), random.Random(7), 3000)
    _calls(ChunkedWriter(ours, chunk_size=chunk_size, background=background), random.Random(7), 3000)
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


def _batches(rnd: random.Random, messages: int) -> list[tuple[list[int], list[int], int, int, list[bytes]]]:
    """Batches of messages sharing a time: many channels, a channel twice in one batch, empty and
    large payloads, batches of one, and times out of order, some beyond 2**63 (MCAP's are uint64)."""
    out, k = [], 0
    while k < messages:
        n = rnd.choice((1, 7, 40, 120))
        chans = [rnd.randint(1, 4) for _ in range(n)]
        log = rnd.randint(0, 10**12) if rnd.random() < 0.8 else 2**64 - rnd.randint(2 * 10**9, 10**12)
        out.append((chans, list(range(k, k + n)), log, k,
                    [rnd.randbytes(rnd.choice((0, 150, 3000))) for _ in range(n)]))
        k += n
    return out


@pytest.mark.parametrize("background", [False, True], ids=["in-line", "background"])
@pytest.mark.parametrize("chunk_size", [512, 32768, 262144])
def test_a_batch_writes_the_bytes_of_its_messages_written_one_by_one(chunk_size, background):
    """add_messages (one call for many) against the library's writer given the same messages one at a
    time, with single messages between the batches: the same file."""
    def calls(w, batched: bool) -> None:
        rnd = random.Random(11)
        w.start(profile="", library="fleetsim-test")
        sid = w.register_schema("a", "jsonschema", b"{}")
        for i in range(4):
            w.register_channel(f"ship/{i}/state", "json", sid)
        for j, (chans, seqs, log, pub, datas) in enumerate(_batches(rnd, 4000)):
            if batched and j % 5 == 1:  # a time for each message
                logs = [log + rnd.randint(0, 10**9) for _ in chans]
                pubs = [pub + i for i in range(len(chans))]
                w.add_messages(chans, seqs, logs, pubs, datas)
            elif batched and j % 5:
                w.add_messages(chans, seqs, log, pub, datas)
            elif j % 5 == 1:
                for c, s, d in zip(chans, seqs, datas, strict=True):
                    t = log + rnd.randint(0, 10**9)
                    w.add_message(c, log_time=t, data=d, publish_time=pub + seqs.index(s), sequence=s)
            else:
                for c, s, d in zip(chans, seqs, datas, strict=True):
                    w.add_message(c, log_time=log, data=d, publish_time=pub, sequence=s)
            if j == 10:
                w.add_metadata("mid", {"a": "b"})
        w.finish()

    ours, theirs = io.BytesIO(), io.BytesIO()
    calls(Writer(theirs, chunk_size=chunk_size, compression=CompressionType.ZSTD), False)
    calls(ChunkedWriter(ours, chunk_size=chunk_size, background=background), True)
    assert len(theirs.getvalue()) > 100_000
    assert ours.getvalue() == theirs.getvalue()
