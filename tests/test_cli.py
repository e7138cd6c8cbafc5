"""The command line as a person meets it: help on every option, --version, one exit code per kind
of failure, the progress line, and hints that work with the virtual environment not activated."""

import argparse
import importlib.metadata as md
import io
import os
import pty
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT

from launch import exitcodes
from launch.cli import build_parser
from launch.progress import Progress

BIN = Path(sys.executable).parent
FLEET = str(BIN / "fleet")
BARE_PATH = "/usr/bin:/bin"  # the virtual environment not activated


def bare_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "DISPLAY", "WAYLAND_DISPLAY")}
    return {**env, "PATH": BARE_PATH, **extra}


def _actions(p: argparse.ArgumentParser, name: str = "fleet"):
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for sub_name, sub in a.choices.items():
                yield from _actions(sub, f"{name} {sub_name}")
        else:
            yield name, a


def test_every_option_of_every_command_has_help():
    missing = [f"{cmd} {'/'.join(a.option_strings) or a.dest}" for cmd, a in _actions(build_parser())
               if a.help != argparse.SUPPRESS and not (a.help or "").strip()]
    assert not missing, missing


@pytest.mark.timeout(60)
def test_version_and_the_exit_codes_in_the_help():
    p = subprocess.run([FLEET, "--version"], capture_output=True, text=True, env=bare_env(), cwd=ROOT, timeout=60)
    assert p.returncode == 0 and f"fleetsim) {md.version('fleetsim')}" in p.stdout, p
    h = subprocess.run([FLEET, "--help"], capture_output=True, text=True, env=bare_env(), cwd=ROOT, timeout=60)
    codes = [code for code, _ in exitcodes.TABLE]
    assert len(set(codes)) == len(codes) == 11
    for code, meaning in exitcodes.TABLE:
        assert f"{code:>3}  {meaning}" in h.stdout
    commands = (ROOT / "docs" / "cli.md").read_text()
    for code, meaning in exitcodes.TABLE:  # the documentation's table is the same
        assert f"| {code} | {meaning} |" in commands
    assert (exitcodes.USAGE, exitcodes.BAD_INPUT, exitcodes.OUTPUT_FAILED, exitcodes.INTERRUPTED,
            exitcodes.TERMINATED) == (2, 4, 5, 130, 143)


@pytest.mark.timeout(120)
def test_each_kind_of_failure_has_its_own_exit_code(tmp_path):
    def fleet(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([FLEET, *args], capture_output=True, text=True, env=bare_env(), cwd=tmp_path,
                              timeout=60)

    usage = fleet("run", "--engine", "warp")
    assert usage.returncode == exitcodes.USAGE and "invalid choice" in usage.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text((ROOT / "scenarios" / "paper.toml").read_text().replace("sigma = 0.9", "sigma = 1.5"))
    p = fleet("run", str(bad), "--engine", "inprocess")
    assert p.returncode == exitcodes.BAD_INPUT and "sigma" in p.stderr and "Traceback" not in p.stderr
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 100)
    p = fleet("report", str(garbage))
    assert p.returncode == exitcodes.BAD_INPUT and p.stderr.startswith("error: "), p
    p = fleet("vessel", "--connect", "tcp/127.0.0.1:1", "--run", "x", "--ship", "1", "--recorder-wait", "0")
    assert p.returncode == exitcodes.NETWORK, p


@pytest.mark.timeout(300)
def test_a_run_s_hints_work_without_the_environment_activated_and_output_failures_exit_5(tmp_path):
    p = subprocess.run([FLEET, "run", "--engine", "inprocess", "--duration", "2", "--out", "runs"], capture_output=True,
                       text=True, env=bare_env(), cwd=tmp_path, timeout=120)
    assert p.returncode == 0, p.stderr
    hint = next(ln for ln in p.stdout.splitlines() if ln.startswith("replay it: "))
    cmd = hint.removeprefix("replay it: ").split()
    assert Path(cmd[0]).resolve() == Path(FLEET).resolve() and cmd[1] == "replay"  # the venv's fleet, by path
    r = subprocess.run(cmd, capture_output=True, text=True, env=bare_env(), cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    rrd = Path(tmp_path, cmd[2]).with_suffix(".rrd")
    assert rrd.stat().st_size > 0
    # the viewer it names is the environment's own, found beside the interpreter
    viewer, rrd_named = r.stdout.split("open it with `", 1)[1].split("`", 1)[0].split()
    assert Path(tmp_path, viewer).resolve() == (BIN / "rerun").resolve() and Path(tmp_path, rrd_named) == rrd
    # --spawn without a display writes the file all the same, says so in one line, and exits NO_VIEWER
    s = subprocess.run([*cmd, "--spawn", "-o", "spawned.rrd"], capture_output=True, text=True, env=bare_env(),
                       cwd=tmp_path, timeout=120)
    assert s.returncode == exitcodes.NO_VIEWER and "no display" in s.stderr, s
    assert len(s.stderr.strip().splitlines()) == 1 and (tmp_path / "spawned.rrd").stat().st_size > 0, s
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    f = subprocess.run([FLEET, "figure", cmd[2], "-o", str(locked / "x" / "run.svg")], capture_output=True, text=True,
                       env=bare_env(), cwd=tmp_path, timeout=120)
    assert f.returncode == exitcodes.OUTPUT_FAILED, f


def test_the_viewer_is_found_beside_the_interpreter_with_path_bare():
    code = "from logging_tools.viewer import rerun_viewer; print(rerun_viewer())"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=bare_env(), cwd=ROOT,
                       timeout=60)
    assert p.stdout.strip() == str(BIN / "rerun"), p


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_is_one_line_redrawn_on_a_terminal_and_plain_lines_in_a_pipe():
    tty, pipe = _Tty(), io.StringIO()
    for stream in (tty, pipe):
        pr = Progress(100, 0.01, stream=stream)
        pr.show("waiting")
        pr.show("t = 0.5")
        pr.close()
    assert tty.getvalue() == "waiting\x1b[K\rt = 0.5\x1b[K\r\x1b[K"  # cursor back at the start; erased at the end
    assert pipe.getvalue() == "waiting\nt = 0.5\n"


def _run_on_a_pty(args: list[str], cwd: Path, stop: int | None = None) -> tuple[int, bytes]:
    """Run with stderr on a pseudo-terminal; send `stop` (a signal) once progress shows."""
    master, slave = pty.openpty()
    p = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=slave, stdin=subprocess.DEVNULL, cwd=cwd,
                         env=bare_env(), start_new_session=True)
    os.close(slave)
    out = b""
    deadline = time.monotonic() + 120
    sent = False
    while time.monotonic() < deadline:
        r, _, _ = select.select([master], [], [], 0.2)
        if r:
            try:
                chunk = os.read(master, 4096)
            except OSError:
                break
            if not chunk:
                break
            out += chunk
        if stop is not None and not sent and b"real time" in out:
            p.send_signal(stop)
            sent = True
        if p.poll() is not None and not r:
            break
    os.close(master)
    return p.wait(30), out


@pytest.mark.timeout(180)
def test_on_a_terminal_progress_redraws_one_line_and_sigint_sigterm_exit_130_143(tmp_path):
    rc, out = _run_on_a_pty([FLEET, "run", "--engine", "inprocess", "--duration", "400", "--out", "r1"], tmp_path,
                            signal.SIGINT)
    assert rc == exitcodes.INTERRUPTED, out[-500:]
    assert b"real time\x1b[K\r" in out and b"real time\n" not in out
    rc, _ = _run_on_a_pty([FLEET, "run", "--engine", "inprocess", "--duration", "400", "--out", "r2"], tmp_path,
                          signal.SIGTERM)
    assert rc == exitcodes.TERMINATED
    # the distributed launcher too: SIGTERM stops the fleet and exits 143, leaving a valid file
    rc, out = _run_on_a_pty([FLEET, "run", "--duration", "400", "--out", str(tmp_path / "r3")], tmp_path,
                            signal.SIGTERM)
    assert rc == exitcodes.TERMINATED, out[-800:]
    (d,) = list((tmp_path / "r3").iterdir())
    from logging_tools.mcap_io import read_run

    assert not read_run(d / "run.mcap", quiet=True).recovered
