"""Programs beside the running interpreter: a virtual environment's bin/ (which need not be on PATH)
first, then PATH. Rerun's viewer is found this way for `replay --spawn` and the live view
(`run --rerun`); `start_viewer` starts it for both, listening on loopback only, and never waits for
it without end: on a written .rrd (the replay) or empty, for a recording to stream to it (live)."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path


def beside_interpreter(name: str) -> Path | None:
    """bin/<name> next to the running Python (not resolved: a venv's python is a symlink), if it is there."""
    p = Path(sys.executable).parent / name
    return p if p.is_file() and os.access(p, os.X_OK) else None


def executable(name: str) -> str | None:
    """The program to start: beside the interpreter, else on PATH, else None."""
    p = beside_interpreter(name)
    return str(p) if p is not None else shutil.which(name)


def rerun_viewer() -> str | None:
    """Rerun's viewer program (`start_viewer` runs it)."""
    return executable("rerun")


# -- opening a viewer on a written .rrd -----------------------------------------------------------

VIEWER_WAIT_S = 10.0  # how long a viewer may take to show its window before it is given up on
LOOPBACK = "127.0.0.1"  # the viewer's gRPC server listens here only, never on every interface
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_SOURCE = re.compile(r" at \S+\.rs:\d+(:\d+)?")  # where in Rust's sources, which tells a user nothing


class ViewerFailed(Exception):
    """The viewer could not be opened; the message is one line saying why."""


@dataclass(frozen=True)
class OpenedViewer:
    pid: int
    port: int

    @property
    def url(self) -> str:
        """Where a recording stream connects to it (`RecordingStream.connect_grpc`)."""
        return f"rerun+http://{LOOPBACK}:{self.port}/proxy"


def free_port(host: str = LOOPBACK) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def viewer_command(program: str, port: int, headless: bool = False) -> list[str]:
    """The viewer with its server on loopback, on a port of its own (so it never hands its work to
    another viewer already on the default port and exits). The file is opened once it answers
    (`_open_when_up`): a headless viewer given a file on its command line fails without a window."""
    return [program, "--bind", LOOPBACK, "--port", str(port), "--hide-welcome-screen", "--expect-data-soon",
            *(["--headless"] if headless else [])]


def last_error_line(log: bytes) -> str:
    """The viewer's own reason, from what it printed: the last line that says error, else the last line."""
    lines = [_ANSI.sub("", ln).strip() for ln in log.decode("utf-8", "replace").splitlines()]
    lines = [ln for ln in lines if ln]
    errors = [ln for ln in lines if "error" in ln.lower() or "panic" in ln.lower()]
    line = _SOURCE.sub("", (errors or lines or [""])[-1])
    return line if len(line) <= 200 else line[:197] + "..."


def how_it_ended(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit {code}"


def _open_when_up(url: str, rrd: Path | None, stop: threading.Event, up: threading.Event, failed: list[str]) -> None:
    """Ask the viewer what it shows until it answers (it answers once its window runs), then have it
    open `rrd` (if one is given)."""
    import rerun.experimental as rrx

    while not stop.is_set():
        try:
            client = rrx.ViewerClient(url)
            client.get_state()
        except Exception:  # noqa: BLE001 - not listening yet, or no answer within the client's 15 s
            if stop.wait(0.2):
                return
            continue
        try:
            if rrd is not None:
                client.open(str(rrd))
        except Exception as exc:  # noqa: BLE001 - the viewer's own reason, in its words
            failed.append(f"the Rerun viewer could not open {rrd}: {exc}")
        up.set()
        return


def stop_viewer(proc: subprocess.Popen) -> None:
    """End the viewer's whole session (`rerun` is a launcher that starts the viewer proper, which
    outlives a launcher killed alone) and reap the launcher: no process and no zombie left. A second
    Ctrl-C or SIGTERM meanwhile waits until this is done."""
    held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        for sig, wait in ((signal.SIGTERM, 3.0), (signal.SIGKILL, 10.0)):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(wait)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, held)


def start_viewer(rrd: Path | None, wait_s: float = VIEWER_WAIT_S, headless: bool = False,
                 cancel: threading.Event | None = None) -> OpenedViewer:
    """Rerun's viewer, open on `rrd` (None: empty, for a stream), or `ViewerFailed` saying in one line
    why none could be: no display, no viewer program, or what `open_viewer` found."""
    if not headless and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ViewerFailed("no display here to open a viewer on (neither DISPLAY nor WAYLAND_DISPLAY)")
    program = rerun_viewer()
    if program is None:
        raise ViewerFailed(f"no Rerun viewer beside {sys.executable} or on PATH")
    return open_viewer(rrd, program, wait_s, headless, cancel)


def open_viewer(rrd: Path | None, program: str, wait_s: float = VIEWER_WAIT_S, headless: bool = False,
                cancel: threading.Event | None = None) -> OpenedViewer:
    """Start Rerun's viewer on `rrd` (None: empty) and wait until its window answers. It then runs on
    by itself (its own session: a Ctrl-C meant for this command does not reach it). If it exits
    first, or has not answered after `wait_s`, it is stopped and reaped and `ViewerFailed` says which.
    A KeyboardInterrupt (SIGINT, or SIGTERM through `exitcodes.Terminated`) while waiting stops it
    too, and so does `cancel` being set (a caller whose signal handlers only set an event), which
    raises `ViewerFailed`."""
    port = free_port()
    log = tempfile.TemporaryFile()  # a file, not a pipe: the viewer outlives this process and must not block
    env = {**os.environ, "RERUN_APP_ONLY": "true"}  # what rerun.spawn tells its viewer (no analytics prompt)
    proc = subprocess.Popen(viewer_command(program, port, headless), stdin=subprocess.DEVNULL,
                            stdout=log, stderr=log, env=env, start_new_session=True)
    stop, up, failed = threading.Event(), threading.Event(), []
    threading.Thread(target=_open_when_up, args=(OpenedViewer(proc.pid, port).url, rrd, stop, up, failed),
                     daemon=True, name="viewer-open").start()
    deadline = time.monotonic() + wait_s
    try:
        while not up.is_set():
            code = proc.poll()
            if code is not None:
                stop_viewer(proc)  # the viewer proper, if only its launcher ended
                reason = last_error_line(os.pread(log.fileno(), 1 << 20, 0))
                raise ViewerFailed(f"the Rerun viewer stopped before its window opened ({how_it_ended(code)}"
                                   f"{': ' + reason if reason else ''})")
            if time.monotonic() > deadline:
                stop_viewer(proc)
                raise ViewerFailed(f"the Rerun viewer did not open its window within {wait_s:g} s; stopped it")
            if cancel is not None and cancel.is_set():
                stop_viewer(proc)
                raise ViewerFailed("asked to stop while the Rerun viewer was starting; stopped it")
            up.wait(0.1)
    except BaseException:
        stop.set()
        stop_viewer(proc)
        log.close()
        raise
    stop.set()
    log.close()
    if failed:
        stop_viewer(proc)
        raise ViewerFailed(failed[0])
    return OpenedViewer(proc.pid, port)
