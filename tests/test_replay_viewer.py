"""`fleet replay --spawn` with real viewers in real processes: a display with no X server behind it,
an X server that never answers, a viewer killed while it starts, SIGINT/SIGTERM while waiting, and a
viewer (headless) that comes up. The command never hangs, always writes the .rrd, says in one line
why no viewer opened and how to open the file, exits NO_VIEWER, and leaves no viewer behind; the
viewer listens on loopback only."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
from fleetrun import ROOT, fleet, gone, run_dir
from rrd_read import entity_paths

from launch import exitcodes


@pytest.fixture(scope="module")
def run_mcap(tmp_path_factory):
    out = tmp_path_factory.mktemp("viewer")
    fleet("run", "--engine", "inprocess", "--duration", "5", "--out", str(out), "--quiet")
    return run_dir(out) / "run.mcap"


@pytest.fixture
def mcap(run_mcap, tmp_path):
    """A copy in a directory of its own: the .rrd checked is the one this command wrote."""
    m = tmp_path / "run.mcap"
    shutil.copyfile(run_mcap, m)
    return m


class StalledXServer:
    """A TCP X display that accepts connections and never answers: a viewer connecting to it hangs
    before its window opens (as over a broken SSH forwarding)."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        for n in range(50, 100):
            try:
                self.sock.bind(("127.0.0.1", 6000 + n))
                break
            except OSError:
                continue
        else:
            raise RuntimeError("no free X display number")
        self.display = f"127.0.0.1:{n}"
        self.sock.listen(16)
        self.held: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            self.held.append(c)

    def close(self) -> None:
        self.sock.close()
        for c in self.held:
            c.close()


@pytest.fixture
def stalled_x():
    x = StalledXServer()
    yield x
    x.close()


def dead_display() -> str:
    """A display number on which no X server listens."""
    for n in range(50, 100):
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", 6000 + n)) != 0:
                return f"127.0.0.1:{n}"
    raise RuntimeError("every display number answers")


def start_fleet(display: str | None, *args: str) -> tuple[subprocess.Popen, str]:
    """`fleet ARGS` with a mark in its environment, which every process it starts inherits, and
    `display` (None: no display at all) as its only display."""
    mark = uuid.uuid4().hex
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["FLEETSIM_TEST_MARK"] = mark
    if display:
        env["DISPLAY"] = display
    p = subprocess.Popen([sys.executable, "-m", "launch.cli", *args], cwd=ROOT,
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return p, mark


def start_replay(mcap: Path, display: str | None, *extra: str) -> tuple[subprocess.Popen, str]:
    """`fleet replay --spawn`, marked (`start_fleet`)."""
    return start_fleet(display, "replay", str(mcap), "--spawn", *extra)


def marked(mark: str) -> list[int]:
    """Live processes (zombies included: their environment can no longer be read, their stat can)
    that carry the mark, the fleet command itself excepted."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            env = (d / "environ").read_bytes()
            cmd = (d / "cmdline").read_bytes()
        except OSError:
            continue
        if f"FLEETSIM_TEST_MARK={mark}".encode() in env and b"launch.cli" not in cmd:
            found.append(int(d.name))
    return found


def wait_for(cond, what: str, timeout: float = 120.0, every: float = 0.05):
    """Poll `cond` until it returns something truthy; the timeout only stops a broken run."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(every)
    raise AssertionError(f"timed out waiting for {what}")


def listening_addresses(pid: int) -> list[tuple[str, int]]:
    """(address in /proc's hex, port) of the TCP sockets `pid` listens on, from /proc (IPv4 and IPv6)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            link = os.readlink(fd)
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    out = []
    for table in ("tcp", "tcp6"):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:  # 0A: LISTEN
                addr, port = f[1].split(":")
                out.append((addr, int(port, 16)))
    return out


LOOPBACK_HEX = {"0100007F", "00000000000000000000000001000000"}  # 127.0.0.1 and ::1 as /proc writes them


def viewer_listening(mark: str) -> tuple[int, list[tuple[str, int]]] | None:
    """A marked Rerun process that listens, and where (the fleet's own nodes, also marked, are not it)."""
    for pid in marked(mark):
        try:
            if b"rerun" not in Path(f"/proc/{pid}/cmdline").read_bytes():
                continue
            addrs = listening_addresses(pid)
        except OSError:
            continue
        if addrs:
            return pid, addrs
    return None


def finished(p: subprocess.Popen, timeout: float = 120.0) -> tuple[int, str, str]:
    out, err = p.communicate(timeout=timeout)
    return p.returncode, out, err


def assert_no_viewer_left(mark: str) -> None:
    wait_for(lambda: not any(not gone(pid) for pid in marked(mark)), "every viewer process to end")


def assert_told_and_written(code: int, err: str, mcap: Path, why: str) -> None:
    rrd = mcap.with_suffix(".rrd")
    assert code == exitcodes.NO_VIEWER, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and why in lines[0] and f"rerun {rrd}" in lines[0].replace("`", ""), err
    assert "Traceback" not in err
    assert "/map/ship1/hull" in entity_paths(rrd)


@pytest.mark.timeout(180)
def test_a_display_with_no_server_behind_it_says_so_writes_the_file_and_exits_no_viewer(mcap):
    # a patient wait: what is checked is that the viewer's own failure is named, however long a
    # loaded machine takes the viewer to reach it (a quiet one: well under a second)
    p, mark = start_replay(mcap, dead_display(), "--viewer-wait", "90")
    code, _, err = finished(p)
    assert_told_and_written(code, err, mcap, "Failed to open connection to X server")
    assert_no_viewer_left(mark)


@pytest.mark.timeout(180)
def test_a_viewer_that_never_opens_its_window_is_given_up_on_and_stopped(mcap, stalled_x):
    p, mark = start_replay(mcap, stalled_x.display, "--viewer-wait", "3")
    pid, addrs = wait_for(lambda: viewer_listening(mark), "the viewer to listen")
    assert addrs and {a for a, _ in addrs} <= LOOPBACK_HEX, addrs  # never every interface
    code, _, err = finished(p)
    assert_told_and_written(code, err, mcap, "did not open its window within 3 s")
    assert_no_viewer_left(mark)


@pytest.mark.timeout(180)
def test_a_viewer_killed_while_it_starts_is_reported_and_reaped(mcap, stalled_x):
    p, mark = start_replay(mcap, stalled_x.display, "--viewer-wait", "600")
    pid, _ = wait_for(lambda: viewer_listening(mark), "the viewer to listen")
    os.kill(pid, signal.SIGKILL)
    code, _, err = finished(p)
    assert_told_and_written(code, err, mcap, "stopped before its window opened")
    assert_no_viewer_left(mark)


@pytest.mark.timeout(180)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_sigint_and_sigterm_while_waiting_for_the_viewer_stop_it_and_the_command(mcap, stalled_x, sig):
    p, mark = start_replay(mcap, stalled_x.display, "--viewer-wait", "600")
    wait_for(lambda: viewer_listening(mark), "the viewer to listen")
    p.send_signal(sig)
    code, _, err = finished(p)
    assert code == (exitcodes.INTERRUPTED if sig == signal.SIGINT else exitcodes.TERMINATED), err
    assert "Traceback" not in err
    assert "/map/ship1/hull" in entity_paths(mcap.with_suffix(".rrd"))  # written before the viewer started
    assert_no_viewer_left(mark)


@pytest.mark.timeout(240)
def test_a_viewer_that_comes_up_shows_the_run_and_listens_on_loopback_only(mcap, run_mcap):
    import rerun.experimental as rrx

    p, mark = start_replay(mcap, None, "--viewer-headless", "--viewer-wait", "120")
    code, out, err = finished(p, 200)
    if code == exitcodes.NO_VIEWER and ("render context" in err or "graphics adapter" in err):
        pytest.skip(f"no Vulkan adapter for a headless viewer here (mesa-vulkan-drivers): {err.strip()}")
    assert code == exitcodes.OK, err
    line = next(ln for ln in out.splitlines() if ln.startswith("opened it in a Rerun viewer"))
    pid = int(line.split("pid ", 1)[1].split(",", 1)[0])
    port = int(line.rsplit(":", 1)[1].split()[0])
    try:
        assert not gone(pid)
        viewer, addrs = wait_for(lambda: viewer_listening(mark), "the viewer to listen")
        assert {a for a, _ in addrs} <= LOOPBACK_HEX and port in {n for _, n in addrs}, (addrs, port)
        state = rrx.ViewerClient(f"rerun+http://127.0.0.1:{port}/proxy").get_state()
        run = run_mcap.parent.name  # the recording is named after the run
        assert any(r.store_id.endswith(f":{run}") for r in state.recordings), state.recordings
    finally:
        os.killpg(pid, signal.SIGTERM)
    assert_no_viewer_left(mark)
