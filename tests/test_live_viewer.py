"""`fleet run --rerun` with real viewers in real processes (the distributed engine): a display with no
X server behind it, an X server that never answers, SIGINT/SIGTERM while waiting for the viewer, and
a viewer (headless) that comes up. The run never hangs and never depends on the viewer: without one
it goes on to its end, one line says the live view is off and how to replay the run, and no viewer
is left behind; the viewer listens on loopback only and, when it comes up, gets the whole run."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest
from fleetrun import gone, run_dir, summary
from test_replay_viewer import (
    LOOPBACK_HEX,
    StalledXServer,
    assert_no_viewer_left,
    dead_display,
    finished,
    start_fleet,
    viewer_listening,
    wait_for,
)

from launch import exitcodes
from logging_tools.mcap_io import read_run

DURATION = "5"


@pytest.fixture
def stalled_x():
    x = StalledXServer()
    yield x
    x.close()


def start_run(out: Path, display: str | None, *extra: str):
    return start_fleet(display, "run", "scenarios/paper.toml", "--duration", DURATION, "--quiet", "--out", str(out),
                       "--rerun", *extra)


def live_lines(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if "live view" in ln]


def no_adapter(err: str) -> bool:
    """The live view went off because a headless viewer found no Vulkan adapter (a test environment's
    limit, not the code's)."""
    return any(ln.startswith("live view off:") and ("render context" in ln or "graphics adapter" in ln)
               for ln in live_lines(err))


def assert_ran_to_its_end(code: int, out: Path, err: str) -> Path:
    """Exit OK, the run complete and every step in its recording (the record, with or without a view)."""
    assert code == exitcodes.OK, err
    assert "Traceback" not in err
    d = run_dir(out)
    data = read_run(d / "run.mcap")
    assert summary(d)["completed"] is True
    assert data.clock_steps == data.scenario.steps + 1 == round(float(DURATION) / data.scenario.timing.dt) + 1
    return d


def assert_said_off(err: str, d: Path, why: str) -> None:
    (line,) = live_lines(err)  # one line, and only one
    assert line.startswith("live view off:") and why in line, err
    assert f"replay {d} --spawn" in line.replace("`", ""), line


@pytest.mark.timeout(240)
def test_a_display_with_no_server_behind_it_turns_the_live_view_off_and_the_run_goes_on(tmp_path):
    out = tmp_path / "runs"
    p, mark = start_run(out, dead_display())
    code, _, err = finished(p, 200)
    d = assert_ran_to_its_end(code, out, err)
    assert_said_off(err, d, "Failed to open connection to X server")
    assert_no_viewer_left(mark)


@pytest.mark.timeout(240)
def test_a_viewer_that_never_opens_its_window_is_given_up_on_and_the_run_goes_on(tmp_path, stalled_x):
    out = tmp_path / "runs"
    p, mark = start_run(out, stalled_x.display, "--viewer-wait", "3")
    _, addrs = wait_for(lambda: viewer_listening(mark), "the viewer to listen")
    assert addrs and {a for a, _ in addrs} <= LOOPBACK_HEX, addrs  # never every interface
    code, _, err = finished(p, 200)
    d = assert_ran_to_its_end(code, out, err)
    assert_said_off(err, d, "did not open its window within 3 s")
    assert_no_viewer_left(mark)


@pytest.mark.timeout(240)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_sigint_and_sigterm_while_waiting_for_the_viewer_stop_it_and_the_run(tmp_path, stalled_x, sig):
    out = tmp_path / "runs"
    p, mark = start_run(out, stalled_x.display, "--viewer-wait", "600")
    wait_for(lambda: viewer_listening(mark), "the viewer to listen")
    p.send_signal(sig)
    code, _, err = finished(p, 200)
    assert code == (exitcodes.INTERRUPTED if sig == signal.SIGINT else exitcodes.TERMINATED), err
    assert "Traceback" not in err
    assert len(live_lines(err)) == 1, err
    assert_no_viewer_left(mark)  # the viewer, and every node of the fleet (they carry the mark too)


@pytest.mark.timeout(300)
def test_a_viewer_that_comes_up_gets_the_whole_run_and_listens_on_loopback_only(tmp_path):
    import rerun.experimental as rrx

    out = tmp_path / "runs"
    p, mark = start_run(out, None, "--viewer-headless", "--viewer-wait", "120")
    code, _, err = finished(p, 250)
    (line,) = live_lines(err)
    if no_adapter(err):
        pytest.skip(f"no Vulkan adapter for a headless viewer here (mesa-vulkan-drivers): {line}")
    d = assert_ran_to_its_end(code, out, err)
    assert line.startswith("live view: a Rerun viewer"), err
    pid = int(line.split("pid ", 1)[1].split(",", 1)[0])
    port = int(line.rsplit(":", 1)[1].split()[0])
    try:
        assert not gone(pid)  # it outlives the run: the user looks on
        _, addrs = wait_for(lambda: viewer_listening(mark), "the viewer to listen")
        assert {a for a, _ in addrs} <= LOOPBACK_HEX and port in {n for _, n in addrs}, (addrs, port)
        state = rrx.ViewerClient(f"rerun+http://127.0.0.1:{port}/proxy").get_state()
        (rec,) = [r for r in state.recordings if r.store_id.endswith(f":{d.name}-live")]
        steps = round(float(DURATION) / read_run(d / "run.mcap").scenario.timing.dt)
        timelines = {t.name: (t.start, t.end) for t in rec.timelines}
        # the run's first and last step reached the viewer while it went (the live rate includes both)
        assert timelines["step"] == (0, steps), timelines
        assert timelines["sim_time"] == (0, int(float(DURATION) * 1e9)), timelines
    finally:
        os.killpg(pid, signal.SIGTERM)
    assert_no_viewer_left(mark)


def viewer_steps(port: int, run: str) -> int | None:
    """The newest step of the run's live recording the viewer on `port` holds (None: none yet)."""
    import rerun.experimental as rrx

    try:
        state = rrx.ViewerClient(f"rerun+http://127.0.0.1:{port}/proxy").get_state()
    except Exception:  # noqa: BLE001 - not answering (yet)
        return None
    for rec in state.recordings:
        if rec.store_id.endswith(f":{run}-live"):
            ends = [t.end for t in rec.timelines if t.name == "step"]
            return ends[0] if ends else None
    return None


@pytest.mark.timeout(300)
def test_a_viewer_killed_mid_run_turns_the_live_view_off_in_one_line_and_the_run_goes_on(tmp_path):
    """The viewer is killed once it holds some of the run, while the run goes (a 20 s lockstep run:
    2000 steps, some 4 s on an idle machine; the first rows reach the viewer within a block,
    FLUSH_S); the run ends as documented (exit 0, complete), one line says the view went off, and
    nothing hangs."""
    out = tmp_path / "runs"
    p, mark = start_run(out, None, "--viewer-headless", "--viewer-wait", "120", "--duration", "20",
                        "--run-name", "vkill")  # the last --duration counts
    try:
        up = wait_for(lambda: viewer_listening(mark) or p.poll() is not None, "the viewer to listen")
        if up is True:  # the run ended first: no viewer came up (skipped below, or failed)
            _, _, err = finished(p, 200)
            pytest.skip(f"no viewer came up: {live_lines(err)}") if no_adapter(err) else pytest.fail(err)
        pid, addrs = up
        ports = [n for _, n in addrs]
        got = wait_for(lambda: next((s for n in ports if (s := viewer_steps(n, "vkill"))), None),
                       "the viewer to hold some of the run")
        assert p.poll() is None and got < 2000, got  # killed mid-run
        os.kill(pid, signal.SIGKILL)  # the viewer proper (the process that listens)
        code, _, err = finished(p, 200)
    finally:
        if p.poll() is None:
            p.kill()
    lines = live_lines(err)
    assert code == exitcodes.OK, err
    assert "Traceback" not in err and "ERROR" not in err, err
    d = run_dir(out)
    assert summary(d)["completed"] is True
    assert read_run(d / "run.mcap").clock_steps == 2001
    first, off = lines  # the viewer came up, then one line said the view went off
    assert first.startswith("live view: a Rerun viewer"), err
    assert off.startswith("live view off: the Rerun viewer stopped taking the run"), err
    assert f"replay {d} --spawn" in off.replace("`", ""), off
    assert_no_viewer_left(mark)
