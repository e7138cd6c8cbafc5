"""Hostile files: one flipped byte in each chunk of a complete recorded run costs that chunk alone
(reported as damage, counted, every other chunk read as the mcap library reads the intact file), also
through `fleet recover`; a damaged summary or footer falls back to the sequential scan and says so;
unreadable inputs, unwritable outputs, names already taken and a full disk are one line and an exit
code (launch/exitcodes.py) through the real `fleet` command, and what was recorded stays readable."""

from __future__ import annotations

import io
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from fleetrun import ROOT, paper_scenario
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from launch import exitcodes
from logging_tools.mcap_io import RunWriter, key_of_topic, read_file, read_run
from logging_tools.mcap_reader import RawMessage, read, records
from logging_tools.outputs import OutputError, write_atomic

ROOT_USER = os.geteuid() == 0


def _key(m) -> tuple:
    return (m.channel_id, m.sequence, m.log_time, m.publish_time, bytes(m.data))


def library_stream(data: bytes) -> tuple[list[tuple], dict[int, str]]:
    """Messages in file order and channel topics, as the mcap library's stream reader reads them."""
    msgs, topics = [], {}
    for r in StreamReader(io.BytesIO(data), skip_magic=False, emit_chunks=False).records:
        if isinstance(r, Message):
            msgs.append(_key(r))
        elif isinstance(r, Channel):
            topics[r.id] = r.topic
    return msgs, topics


def library_chunk(data: bytes, offset: int, length: int) -> list[tuple]:
    """The messages inside one chunk record, read by the library from that record's bytes alone."""
    out = []
    try:
        for r in StreamReader(io.BytesIO(data[offset:offset + length]), skip_magic=True, emit_chunks=False).records:
            if isinstance(r, Message):
                out.append(_key(r))
    except Exception:  # noqa: BLE001 - the library raises at the end of bytes that have no footer
        pass
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A complete recorded run (the case study, 10 s, in-process) in 64 KiB chunks, and what the
    library reads of it: every message in file order, per chunk, and the topics."""
    from fleet.scenario_toml import load_scenario
    from launch.inprocess import run_inprocess
    from launch.runinfo import run_metadata

    d = tmp_path_factory.mktemp("hostile")
    sc, text = load_scenario(paper_scenario(d, 10.0, name="hostile", faults="[recording]\nchunk_size = 65536"))
    path = d / "run.mcap"
    w = RunWriter.for_scenario(path, sc, text, run_metadata(sc, "hostile", "inprocess", "lockstep"))
    run_inprocess(sc, "hostile", lambda k, b, ns: w.write(k, b, ns, ns), progress=False)
    w.close()
    data = path.read_bytes()
    everything, topics = library_stream(data)
    chunks = sorted(make_reader(io.BytesIO(data)).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    per_chunk = [library_chunk(data, c.chunk_start_offset, c.chunk_length) for c in chunks]
    assert len(chunks) >= 10 and sum(map(len, per_chunk)) == len(everything)  # every message is in a chunk
    assert [m for c in per_chunk for m in c] == everything
    return path, data, chunks, per_chunk, topics


def _messages(reading) -> list[tuple]:
    return [_key(r) for r in reading.records if type(r) is RawMessage]


def _flip(data: bytes, at: int) -> bytes:
    b = bytearray(data)
    b[at] ^= 0x5A
    return bytes(b)


def _chunk_positions(chunk) -> dict[str, int]:
    """Bytes of a chunk record a flip is tried at: its record length, its uncompressed size (high
    byte: an absurd size), its CRC, and its compressed data (middle, last byte)."""
    o, n = chunk.chunk_start_offset, chunk.chunk_length
    body = o + 9
    return {"record length": o + 1, "uncompressed size": body + 16 + 6, "crc": body + 24,
            "data middle": o + n // 2, "data last byte": o + n - 1}


@pytest.mark.timeout(240)
def test_a_flipped_byte_in_any_chunk_costs_that_chunk_alone(recorded):
    _, data, chunks, per_chunk, _ = recorded
    for i, c in enumerate(chunks):
        want = [m for j, msgs in enumerate(per_chunk) if j != i for m in msgs]
        for where, at in _chunk_positions(c).items():
            r = read(_flip(data, at))
            assert r.indexed and not r.cut, (i, where)
            assert [(d.offset, d.length, d.what) for d in r.damage] == [(c.chunk_start_offset, c.chunk_length,
                                                                         "chunk")], (i, where)
            assert r.damage[0].messages == len(per_chunk[i]) == r.messages_lost, (i, where)
            assert _messages(r) == want, (i, where)


def test_an_intact_file_reads_by_its_index_as_the_library_reads_it(recorded):
    _, data, _, _, _ = recorded
    r = read(data)
    assert r.indexed and r.complete and r.note == "" and r.messages_lost == 0
    assert _messages(r) == library_stream(data)[0]
    assert [_key(x) if type(x) is RawMessage else repr(x) for x in r.records] == \
        [_key(x) if type(x) is RawMessage else repr(x) for x in records(data)[0]]  # the scan gives the same


def test_read_run_counts_what_a_damaged_chunk_lost(recorded, tmp_path):
    path, data, chunks, per_chunk, topics = recorded
    i = len(chunks) // 2
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(_flip(data, chunks[i].chunk_start_offset + chunks[i].chunk_length // 2))
    whole, broken = read_run(path, quiet=True), read_run(bad, quiet=True)
    lost: dict[str, int] = {}
    root = f"fleet/{whole.metadata['fleetsim']['run']}"
    for m in per_chunk[i]:
        key = key_of_topic(topics[m[0]], root)  # read_run counts by key (topics are relative to the run)
        lost[key] = lost.get(key, 0) + 1
    assert broken.counts == {t: n - lost.get(t, 0) for t, n in whole.counts.items() if n - lost.get(t, 0)}
    assert not broken.recovered and broken.messages_lost == len(per_chunk[i]) and len(broken.damage) == 1


def _fleet(*args: str, unprivileged: bool = False, timeout: float = 120) -> subprocess.CompletedProcess:
    """The real `fleet` command; `unprivileged`: as user nobody when run as root (root reads and writes
    past file modes)."""
    cmd = [sys.executable, "-m", "launch.cli", *args]
    if unprivileged and ROOT_USER:
        # nobody must be able to reach the checkout and the interpreter (a clone under a 0700
        # directory, as `mktemp -d` makes, is out of its reach: the file-mode cases cannot be played)
        reach = [ROOT, Path(sys.executable).parent]
        if not all(os.stat(d).st_mode & 0o001 for q in reach for d in (q, *q.parents)):
            pytest.skip("user nobody cannot reach the checkout here, so file modes cannot be tested as root")
        cmd = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", *cmd]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=timeout)


def _one_line_error(p: subprocess.CompletedProcess, code: int, *words: str) -> None:
    assert p.returncode == code, (p.returncode, p.stdout, p.stderr)
    assert "Traceback" not in p.stderr + p.stdout, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), p.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])


@pytest.mark.timeout(240)
@pytest.mark.parametrize("which", ["first", "middle", "last"])
def test_fleet_recover_keeps_every_intact_chunk(recorded, tmp_path, which):
    _, data, chunks, per_chunk, topics = recorded
    i = {"first": 0, "middle": len(chunks) // 2, "last": len(chunks) - 1}[which]
    bad, fixed = tmp_path / "bad.mcap", tmp_path / "fixed.mcap"
    bad.write_bytes(_flip(data, chunks[i].chunk_start_offset + chunks[i].chunk_length // 2))
    p = _fleet("recover", str(bad), "-o", str(fixed))
    assert p.returncode == exitcodes.OK, p.stderr
    assert f"{len(per_chunk[i])} messages lost in 1 unreadable chunk" in p.stderr and "killed" not in p.stderr
    # the fixed file, read back by the library's indexed reader: every message of every other chunk
    want = [(topics[m[0]], m[1], m[2], m[3], m[4]) for j, msgs in enumerate(per_chunk) if j != i for m in msgs]
    got = [(ch.topic, m.sequence, m.log_time, m.publish_time, bytes(m.data))
           for _, ch, m in make_reader(open(fixed, "rb")).iter_messages(log_time_order=False)]
    assert got == want
    assert read_file(fixed).complete


def test_a_damaged_summary_or_footer_falls_back_to_the_scan_and_says_so(recorded, tmp_path):
    path, data, chunks, per_chunk, _ = recorded
    everything = [m for c in per_chunk for m in c]
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - 8 - 20)
    (offset_start,) = struct.unpack_from("<Q", data, len(data) - 8 - 12)
    cases = {"a chunk index in the summary": summary_start + (offset_start - summary_start) // 2,
             "the footer's summary start": len(data) - 8 - 20, "the footer's CRC": len(data) - 8 - 2,
             "the footer's opcode": len(data) - 8 - 29}
    for what, at in cases.items():
        r = read(_flip(data, at))
        assert not r.indexed and not r.cut and r.complete, what
        assert "read sequentially" in r.note, (what, r.note)
        assert _messages(r) == everything, what
    r = read(_flip(data, len(data) - 3))  # the end magic
    assert not r.indexed and not r.cut and "magic" in r.note and _messages(r) == everything
    # summary and chunk 3 both damaged: nothing after chunk 3 can be located, said as damage, not a kill
    both = _flip(_flip(data, cases["a chunk index in the summary"]), chunks[3].chunk_start_offset + 100)
    r = read(both)
    assert not r.cut and [d.offset for d in r.damage] == [chunks[3].chunk_start_offset]
    assert _messages(r) == [m for c in per_chunk[:3] for m in c]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(_flip(data, cases["the footer's CRC"]))
    p = _fleet("report", str(bad))
    assert p.returncode == exitcodes.OK and "read sequentially" in p.stderr and "killed" not in p.stderr


def test_a_file_without_footer_reads_as_before(recorded):
    _, data, chunks, per_chunk, _ = recorded
    cut = data[:chunks[5].chunk_start_offset + 1000]  # a writer killed inside chunk 5
    r = read(cut)
    assert r.cut and not r.damage and not r.indexed
    assert _messages(r) == [m for c in per_chunk[:5] for m in c]
    assert [repr(x) for x in r.records] == [repr(x) for x in records(cut)[0]]


@pytest.fixture
def shared_dir():
    """A directory user nobody can reach (pytest's tmp_path is root's own)."""
    d = Path(tempfile.mkdtemp(prefix="fleetsim-hostile-"))
    d.chmod(0o755)
    yield d
    for child in d.iterdir():
        child.chmod(0o700)
    shutil.rmtree(d, ignore_errors=True)


@pytest.mark.timeout(300)
def test_unreadable_inputs_are_one_line_and_bad_input(recorded, shared_dir):
    path = recorded[0]
    empty, text, denied = shared_dir / "empty.mcap", shared_dir / "text.mcap", shared_dir / "denied.mcap"
    empty.write_bytes(b"")
    text.write_text("not a run\n")
    shutil.copy(path, denied)
    denied.chmod(0)
    hidden = shared_dir / "hidden"  # a directory that may not be searched
    hidden.mkdir()
    shutil.copy(path, hidden / "run.mcap")
    hidden.chmod(0)
    cases = {str(shared_dir): "Is a directory", str(text): "not an MCAP file", str(empty): "empty file",
             str(denied): "Permission denied", str(hidden / "run.mcap"): "Permission denied"}
    for command in ("report", "figure", "replay", "recover"):
        for arg, why in cases.items():
            extra = ["-o", str(shared_dir / "out.mcap")] if command == "recover" else []
            p = _fleet(command, arg, *extra, unprivileged=True)
            _one_line_error(p, exitcodes.BAD_INPUT, why, arg)
    assert sorted(os.listdir(shared_dir)) == ["denied.mcap", "empty.mcap", "hidden", "text.mcap"]  # nothing written


@pytest.mark.timeout(300)
def test_unwritable_and_taken_outputs_are_one_line_and_output_failed(recorded, shared_dir):
    path = recorded[0]
    run = shared_dir / "run.mcap"
    shutil.copy(path, run)
    run.chmod(0o644)
    locked = shared_dir / "locked"
    locked.mkdir(mode=0o555)
    locked.chmod(0o555)
    taken = shared_dir / "taken.mcap"
    taken.write_bytes(b"an earlier output")
    taken.chmod(0o666)
    hidden = shared_dir / "hidden"  # a directory that may not be searched
    hidden.mkdir()
    hidden.chmod(0)
    for command, out in (("replay", locked / "x.rrd"), ("figure", locked / "x.svg"), ("recover", locked / "x.mcap"),
                         ("replay", shared_dir / "no" / "such" / "dir.rrd"), ("figure", hidden / "x.svg"),
                         ("recover", hidden / "x.mcap")):
        p = _fleet(command, str(run), "-o", str(out), unprivileged=True)
        _one_line_error(p, exitcodes.OUTPUT_FAILED, str(out), "cannot write")
    # a name already taken: refused, the earlier file untouched (the recorded run among them)
    for command, out in (("recover", taken), ("recover", run), ("figure", run), ("replay", run), ("figure", taken)):
        p = _fleet(command, str(run), "-o", str(out))
        _one_line_error(p, exitcodes.OUTPUT_FAILED, str(out), "already exists")
    assert taken.read_bytes() == b"an earlier output" and run.read_bytes() == path.read_bytes()
    hidden.chmod(0o700)
    assert os.listdir(locked) == os.listdir(hidden) == []
    assert sorted(os.listdir(shared_dir)) == ["hidden", "locked", "run.mcap", "taken.mcap"]
    # a picture made again replaces the earlier picture
    assert _fleet("figure", str(run), "-o", str(shared_dir / "a.svg")).returncode == 0
    assert _fleet("figure", str(run), "-o", str(shared_dir / "a.svg")).returncode == 0


@pytest.fixture
def full_disk():
    """A 256 KiB tmpfs filled to the last byte (root only: mounting needs it)."""
    if not ROOT_USER or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root")
    d = Path(tempfile.mkdtemp(prefix="fleetsim-full-"))
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k,mode=0777", "tmpfs", str(d)]).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], check=False)
        d.rmdir()


def _fill(d: Path) -> None:
    with open(d / "filler", "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 4096)
        except OSError:
            pass
    with open(d / "filler", "ab", buffering=0) as f:
        try:
            while True:
                f.write(b"\0")
        except OSError:
            pass


@pytest.mark.timeout(180)
def test_a_full_disk_is_one_line_and_leaves_nothing_half_written(recorded, full_disk):
    path = recorded[0]
    _fill(full_disk)
    for command, name in (("recover", "x.mcap"), ("replay", "x.rrd"), ("figure", "x.svg")):
        p = _fleet(command, str(path), "-o", str(full_disk / name))
        _one_line_error(p, exitcodes.OUTPUT_FAILED, str(full_disk / name), "no space left")
    with pytest.raises(OutputError, match="summary.json: cannot write: no space left on the device"):
        write_atomic(full_disk / "summary.json", '{"a": 1}')
    assert os.listdir(full_disk) == ["filler"]  # no 0-byte or partial output left behind


@pytest.mark.timeout(120)
def test_the_in_process_writer_on_a_full_disk_stops_with_one_error_and_a_readable_file(full_disk, tmp_path):
    from fleet.scenario_toml import load_scenario
    from launch.inprocess import run_inprocess
    from launch.runinfo import run_metadata

    sc, text = load_scenario(paper_scenario(tmp_path, 30.0, name="fulldisk",
                                            faults="[recording]\nchunk_size = 16384"))
    out = full_disk / "run.mcap"
    w = RunWriter.for_scenario(out, sc, text, run_metadata(sc, "fulldisk", "inprocess", "lockstep"))
    sent: list[tuple[str, bytes]] = []

    def sink(key: str, data: bytes, ns: int) -> None:
        sent.append((key, data))
        w.write(key, data, ns, ns)

    with pytest.raises(OutputError) as err:
        run_inprocess(sc, "fulldisk", sink, progress=False)
    assert "\n" not in str(err.value) and "no space left on the device" in str(err.value)
    assert w.closed and w.failure is err.value
    w.close()  # after the failure: does nothing, raises nothing
    r = read_file(out)  # what was written: every chunk completed before the disk filled
    assert r.cut and not r.damage
    topics = {x.id: x.topic for x in r.records if isinstance(x, Channel)}
    got = [(key_of_topic(topics[m.channel_id], "fleet/fulldisk"), m.data) for m in r.records if type(m) is RawMessage
           and not topics[m.channel_id].startswith("foxglove/")]
    assert len(got) > 100 and got == sent[:len(got)]  # a prefix of what was sent, in order, nothing invented


@pytest.mark.timeout(180)
def test_the_recorder_node_on_a_full_disk_says_one_line_and_leaves_a_readable_file(full_disk, tmp_path):
    """`fleet record` as its own process, fed by this test's hub until the 256 KiB disk is full: it
    ends with one line and OUTPUT_FAILED, and its file holds a prefix of what was published."""

    from fleet import messages as m
    from launch.zsession import free_port, open_hub, publisher

    text = Path(paper_scenario(tmp_path, 30.0, name="recfull", faults="[recording]\nchunk_size = 16384")).read_text()
    keys = m.Keys("recfull")
    hub = f"tcp/127.0.0.1:{free_port()}"
    out = full_disk / "run.mcap"
    with open_hub(hub) as s:
        queryable = s.declare_queryable(keys.scenario, lambda q: q.reply(keys.scenario, text.encode()))
        p = subprocess.Popen([sys.executable, "-m", "launch.cli", "record", "--connect", hub, "--run", "recfull",
                              "--out", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            for _ in range(300):
                if any(r.ok is not None for r in s.liveliness().get(keys.alive("recorder", 0), timeout=1.0)):
                    break
                time.sleep(0.1)
            else:
                raise AssertionError("the recorder never came up")
            pub = publisher(s, keys.state(1))
            sent = []
            for i in range(20000):  # about 20 MB: far more than the disk holds
                if p.poll() is not None:
                    break
                # states with a moving t (the writer orders by simulation time) and numbers that
                # do not compress
                noise = [int.from_bytes(os.urandom(6)) / 7.0 for _ in range(6)]
                payload = m.encode(m.ShipState(1, 1, i, i * 0.01, tuple(noise[:3]), tuple(noise[3:])))
                sent.append(payload)
                pub.put(payload)
            stdout, stderr = p.communicate(timeout=60)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
            queryable.undeclare()
    assert p.returncode == exitcodes.OUTPUT_FAILED, (stdout, stderr)
    assert "Traceback" not in stdout + stderr
    errors = [ln for ln in stdout.splitlines() if "no space left" in ln]
    assert len(errors) == 1 and errors[0].startswith(f"recorder: {out}: no space left on the device"), stdout
    r = read_file(out)
    assert r.cut and not r.damage
    fox = {x.id for x in r.records if isinstance(x, Channel) and x.topic.startswith("foxglove/")}
    got = [x.data for x in r.records if type(x) is RawMessage and x.channel_id not in fox]
    assert len(got) > 10 and got == sent[:len(got)]
