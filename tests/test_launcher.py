"""The launcher's supervision: exit codes that say what happened, and no process outliving it."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fleetrun import ROOT, fleet, run_dir, summary, wait_for_progress
from fleetrun import children as _children
from fleetrun import gone as _gone
from mcap.reader import make_reader

from launch.nodes import DEATH_SIGNAL_ENV, EXIT_PARENT_GONE, PARENT_PID_ENV
from launch.zsession import free_port
from logging_tools.mcap_io import read_run

DIVERGED = "error: the simulation diverged ("  # a non-finite number or a thrust beyond the hull


def _wait_gone(pids: list[int], timeout_s: float) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        left = [p for p in pids if not _gone(p)]
        if not left:
            return []
        time.sleep(0.02)
    return [p for p in pids if not _gone(p)]


def _diverging_scenario(tmp_path: Path) -> Path:
    text = (ROOT / "scenarios" / "paper.toml").read_text()
    wild, n = re.subn(r"(?m)^k_psi = .*$", "k_psi = 1e6", text)
    assert n == 1
    f = tmp_path / "wild.toml"
    f.write_text(wild)
    return f


def test_a_diverging_distributed_run_exits_3_like_the_inprocess_engine(tmp_path):
    f = _diverging_scenario(tmp_path)
    out = tmp_path / "runs"
    p = fleet("run", str(f), "--duration", "5", "--out", str(out), "--quiet", check=False, timeout=120)
    assert p.returncode == 3, p.stderr
    assert DIVERGED in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert "died unexpectedly" not in p.stderr  # the plant's exit code 3 is a divergence, not a crash
    # the very line the in-process engine prints
    q = fleet("run", str(f), "--duration", "5", "--engine", "inprocess", "--out", str(tmp_path / "inproc"),
              "--quiet", check=False, timeout=120)
    assert q.returncode == 3, q.stderr
    (line,) = [ln for ln in q.stderr.splitlines() if ln.startswith(DIVERGED)]
    assert line in p.stderr.splitlines()
    d = run_dir(out)
    with open(d / "run.mcap", "rb") as fh:  # the recorder finished its file, footer and all
        assert make_reader(fh).get_summary().statistics.message_count > 0
    data = read_run(d / "run.mcap")
    assert not data.recovered and data.clock_steps >= 1
    s = summary(d)
    # the law blew up in the vessels (a thrust beyond the hull's bound is never sent): they exit 3,
    # and the plant, which never got such a command, ran to the end
    assert {s["exit_codes"][f"vessel-{i}"] for i in (1, 2, 3)} == {3} and s["exit_codes"]["plant"] == 0
    assert _wait_gone(list(s["pids"].values()), 5.0) == []


def test_sigkill_of_the_launcher_leaves_no_process_and_a_readable_log(tmp_path):
    name = f"sigkill{os.getpid()}"
    p = subprocess.Popen([sys.executable, "-m", "launch.cli", "run", "--out", str(tmp_path), "--run-name", name],
                         cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # 200 s, 20k steps
    kids: list[int] = []
    try:
        wait_for_progress(p, 2.0)  # under way: 200 steps
        kids = _children(p.pid)
        assert len(kids) == 5, kids  # recorder, plant, 3 vessels
        recorder = [k for k in kids if b"record" in Path(f"/proc/{k}/cmdline").read_bytes().split(b"\0")]
        assert len(recorder) == 1
        p.kill()
        p.wait(10)
        # plant and vessels get SIGKILL at once; the recorder SIGTERM, and finishes its file first. (Without
        # the death signal the peers carry on the run among themselves, hub or no hub.)
        left = _wait_gone([k for k in kids if k not in recorder], 1.5)
        assert left == [], f"nodes outlived the launcher by 1.5 s: {left}"
        left = _wait_gone(kids, 10.0)
        assert left == [], f"children outlived the launcher: {left}"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        for pid in kids:  # only if the test failed: leave nothing behind either way
            if not _gone(pid):
                os.kill(pid, signal.SIGKILL)
    data = read_run(tmp_path / name / "run.mcap", quiet=True)  # finished (SIGTERM) or, at worst, recoverable
    assert data.clock_steps > 100
    assert not any(e.kind == "run_ended" for e in data.events)  # cut short, not run to its end
    # a SIGKILL cannot be seen: its run's credentials stay, until the next run in the same place
    stale = tmp_path / name / ".auth"
    assert (stale / "dictionary.txt").exists()
    nxt = fleet("run", "--duration", "0.5", "--out", str(tmp_path), "--quiet")
    assert f"deleted the credentials a killed launcher left in {stale}" in nxt.stderr
    assert not stale.exists() and not any(tmp_path.glob("*/.auth"))


def test_a_second_ctrl_c_while_the_live_view_closes_still_stops_everything(tmp_path):
    """Ctrl-C twice, 0.2 s apart, with the live view on (its close waits for its last rows): the
    launcher still stops the fleet, writes its summary and exits 130."""
    name = f"ctrlc2{os.getpid()}"
    p = subprocess.Popen([sys.executable, "-m", "launch.cli", "run", "--out", str(tmp_path), "--run-name", name,
                          "--rerun-save", str(tmp_path / "live.rrd")], cwd=ROOT, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    kids: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = p.stderr.readline()
            if line.startswith("t = ") or not line:
                break
        kids = _children(p.pid)
        p.send_signal(signal.SIGINT)
        time.sleep(0.2)
        p.send_signal(signal.SIGINT)
        assert p.wait(30) == 130
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert _wait_gone(kids, 10.0) == []
    assert summary(tmp_path / name)["interrupted"] is True
    with open(tmp_path / name / "run.mcap", "rb") as fh:
        assert make_reader(fh).get_summary().statistics.message_count > 100


@pytest.mark.timeout(90)  # the node is given 30 s, its sibling 3 s
@pytest.mark.parametrize("role, extra, sig", [("vessel", ["--ship", "1"], "SIGKILL"),
                                              ("record", ["--out", "r.mcap"], "SIGTERM")])
def test_a_node_whose_launcher_is_gone_leaves_at_once(tmp_path, role, extra, sig):
    """A node told that its launcher is a process that is not its parent (the launcher died between
    fork and the node's prctl call, so the node was adopted) leaves before doing anything. In peer
    mode with no hub it would otherwise wait for the scenario for 30 s."""
    port = free_port()
    argv = [sys.executable, "-m", "launch.cli", role, "--connect", f"tcp/127.0.0.1:{port}", "--run", "orphan",
            "--node-mode", "peer", *extra]
    not_parent = os.getppid()  # alive, and not the node's parent (this process is)
    env = dict(os.environ, **{PARENT_PID_ENV: str(not_parent), DEATH_SIGNAL_ENV: sig})
    t0 = time.monotonic()
    p = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=30)
    took = time.monotonic() - t0
    assert p.returncode == EXIT_PARENT_GONE, p.stderr
    assert f"error: the launcher (pid {not_parent}) is gone" in p.stderr and "Traceback" not in p.stderr
    assert took < 10.0
    assert not (tmp_path / "r.mcap").exists()
    # the same node with its real parent named stays (it waits for a scenario that never comes)
    env[PARENT_PID_ENV] = str(os.getpid())
    q = subprocess.Popen(argv, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        with pytest.raises(subprocess.TimeoutExpired):
            q.wait(3.0)
    finally:
        q.kill()
        q.wait()
