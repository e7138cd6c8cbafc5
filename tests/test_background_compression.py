"""A recording whose chunks are compressed on a worker thread (`RunWriter(background=True)`) is the
file compressed in line, byte for byte, closed or cut as a recorder_kill cuts it; a chunk that
cannot be compressed ends the file in one line, after exactly the chunks before it."""

from __future__ import annotations

from pathlib import Path

import msgspec
import pytest
import zstandard
from conftest import ROOT
from mcap.reader import make_reader

from fleet.scenario_toml import load_scenario
from launch.inprocess import run_inprocess
from launch.runinfo import run_metadata
from logging_tools import mcap_io
from logging_tools.mcap_io import RunWriter, StepSink
from logging_tools.outputs import OutputError

pytestmark = pytest.mark.timeout(300)

STEPS = 400


@pytest.fixture
def scenario(monkeypatch):
    """The case study with 16 KiB chunks (a chunk every few steps), and the start's wall time fixed
    (the one entry of the file that would differ between two runs)."""
    monkeypatch.setattr(mcap_io.time, "time_ns", lambda: 1_700_000_000_000_000_000)
    sc, text = load_scenario(ROOT / "scenarios" / "paper.toml")
    return msgspec.structs.replace(sc, recording=msgspec.structs.replace(sc.recording, chunk_size=16384)), text


def record(sc, text, path: Path, background: bool, end: str = "close", writer_hook=None) -> RunWriter:
    w = RunWriter.for_scenario(path, sc, text, run_metadata(sc, "bg", "inprocess", "lockstep"), background=background)
    if writer_hook is not None:
        writer_hook(w)
    sink = StepSink(w, sc.timing.dt)
    try:
        run_inprocess(sc, "bg", sink, steps=STEPS, progress=False)
        sink.flush()
    finally:
        w.cut() if end == "cut" else w.close()
    return w


def chunk_starts(path: Path) -> list[int]:
    with open(path, "rb") as f:
        return [c.chunk_start_offset for c in make_reader(f).get_summary().chunk_indexes]


@pytest.mark.parametrize("end", ["close", "cut"])
def test_the_same_bytes_as_compressing_in_line(tmp_path, scenario, end):
    sc, text = scenario
    record(sc, text, tmp_path / "inline.mcap", False, end)
    record(sc, text, tmp_path / "background.mcap", True, end)
    inline, background = (tmp_path / "inline.mcap").read_bytes(), (tmp_path / "background.mcap").read_bytes()
    assert len(inline) > 100_000
    assert background == inline
    if end == "close":
        assert len(chunk_starts(tmp_path / "inline.mcap")) > 20


class FailingZstd:
    """zstd that fails on its n-th chunk (as it would on memory exhaustion)."""

    def __init__(self, fail_on: int, level: int) -> None:
        self.calls = 0
        self.fail_on = fail_on
        self._z = zstandard.ZstdCompressor(level=level)

    def compress(self, data: bytes) -> bytes:
        self.calls += 1
        if self.calls == self.fail_on:
            raise zstandard.ZstdError("injected failure")
        return self._z.compress(data)


def test_a_chunk_that_cannot_be_compressed_ends_the_file_after_the_chunks_before(tmp_path, scenario):
    sc, text = scenario
    record(sc, text, tmp_path / "whole.mcap", False)
    whole = (tmp_path / "whole.mcap").read_bytes()
    starts = chunk_starts(tmp_path / "whole.mcap")
    fail_on = 5  # the fifth chunk's compression fails on the worker thread

    def inject(w: RunWriter) -> None:
        w._w._zstd = FailingZstd(fail_on, mcap_io.ZSTD_LEVEL)

    path = tmp_path / "failed.mcap"
    with pytest.raises(OutputError) as err:
        record(sc, text, path, True, writer_hook=inject)
    line = str(err.value)
    assert "\n" not in line and "cannot compress a chunk" in line and "injected failure" in line, line
    assert str(path) in line
    # the file holds every chunk before the failed one and nothing after: a prefix of the whole file,
    # ending where the failed chunk would have begun
    failed = path.read_bytes()
    assert failed == whole[:starts[fail_on - 1]]
    data = mcap_io.read_run(path, quiet=True)
    assert data.recovered and data.ships[1].state_step[0] == 0


def test_after_the_failure_the_writer_is_closed_and_says_why(tmp_path, scenario):
    sc, text = scenario
    w = RunWriter.for_scenario(tmp_path / "run.mcap", sc, text, run_metadata(sc, "bg", "inprocess", "lockstep"),
                               background=True)
    w._w._zstd = FailingZstd(1, mcap_io.ZSTD_LEVEL)
    sink = StepSink(w, sc.timing.dt)
    with pytest.raises(OutputError) as err:
        run_inprocess(sc, "bg", sink, steps=STEPS, progress=False)
    assert w.closed and w.failure is err.value
    w.close()  # once failed, does nothing
    w.cut()
