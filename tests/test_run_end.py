"""The end of a run tells the truth: a hang-up stops the fleet as SIGTERM does, a launcher that was
stopped (SIGSTOP) says so and never reports a run its file does not hold as complete, and no run's
secrets outlive it (real `fleet run` processes)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest
from fleetrun import ROOT, run_dir, summary

from launch import exitcodes
from logging_tools.mcap_io import read_run


def _start(tmp_path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "launch.cli", "run", "--out", str(tmp_path / "runs"), *args],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _under_way(p: subprocess.Popen) -> None:
    """Until the run's progress line shows (step 0 was taken)."""
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        line = p.stderr.readline()
        if line.startswith("t = ") or not line:
            return
    raise AssertionError("the run never got under way")


@pytest.mark.timeout(180)
def test_sighup_stops_the_fleet_as_sigterm_does(tmp_path):
    p = _start(tmp_path)  # the case study: 20k steps, far longer than the test waits
    try:
        _under_way(p)
        p.send_signal(signal.SIGHUP)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == exitcodes.TERMINATED, err
    assert "terminated (SIGHUP): stopping the fleet" in err and "Traceback" not in err
    d = run_dir(tmp_path / "runs")
    s = summary(d)
    assert s["interrupted"] is True and s["completed"] is False
    assert not (d / ".auth").exists()  # the credentials went with the hub


@pytest.mark.timeout(240)
def test_a_stopped_launcher_says_so_and_claims_no_complete_run(tmp_path):
    p = _start(tmp_path, "--duration", "30")
    try:
        _under_way(p)
        p.send_signal(signal.SIGSTOP)
        time.sleep(4.0)  # the stop itself is what is tested: longer than the members' 1 s lease
        p.send_signal(signal.SIGCONT)
        _, err = p.communicate(timeout=200)
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGCONT)
            p.kill()
            p.wait()
    assert "the launcher did not run for" in err, err
    d = run_dir(tmp_path / "runs")
    s = summary(d)
    assert s["launcher_stalls_s"] and max(s["launcher_stalls_s"]) >= 3.0
    data = read_run(d / "run.mcap", quiet=True)
    holds = data.clock_steps == 3001
    # whatever the members did while the hub was gone, the summary says what the file holds
    assert s["file_holds_every_step"] is holds
    assert s["completed"] is (holds and p.returncode == 0)
    if not holds:
        assert p.returncode != 0
    assert not (d / ".auth").exists()
