"""Replay in Rerun, the report, Foxglove channels, crash recovery, bad input."""

import os
import subprocess
import sys

import numpy as np
import pytest
from fleetrun import ROOT, fleet, run_dir, summary
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import Writer

from fleet.metrics import formation_error, leader_track
from logging_tools.mcap_io import read_run
from logging_tools.replay import MAP_RATE_HZ, to_map
from logging_tools.rrd_read import entity_paths, read_component


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay")
    fleet("run", "--engine", "inprocess", "--duration", "40", "--out", str(out), "--quiet")
    d = run_dir(out)
    fleet("replay", str(d / "run.mcap"), "-o", str(d / "run.rrd"))
    return d


def test_rrd_has_every_view_and_the_values_of_the_mcap(short_run):
    d = short_run
    data = read_run(d / "run.mcap")
    sc = data.scenario
    ents = entity_paths(d / "run.rrd")
    for sid in sc.ship_ids:
        n = f"ship{sid}"
        for e in (f"/map/{n}/hull", f"/map/{n}/position", f"/map/{n}/trail", f"/map/{n}/slot",
                  f"/map/{n}/collaborator", f"/map/{n}/mediator", f"/map/{n}/desired_velocity",
                  f"/errors/formation/{n}", f"/errors/along_cross/{n}", f"/errors/omega_tilde/{n}",
                  f"/errors/z_psi/{n}", f"/errors/z_nu_norm/{n}", f"/errors/log10_V_g/{n}", f"/estimate/b/{n}",
                  f"/thrust/{n}"):
            assert e in ents, e
    assert {"/map/path", "/map/leader", "/events"} <= ents
    leader = leader_track(sc, 4001)
    every = int(round(1 / (MAP_RATE_HZ * sc.timing.dt)))
    for sid in sc.ship_ids:
        s = data.ships[sid]
        n = f"ship{sid}"
        steps, err = read_component(d / "run.rrd", f"/errors/formation/{n}", "Scalars:scalars")
        assert np.array_equal(steps, s.state_step)
        assert np.array_equal(err[:, 0], formation_error(sc, sid, s.state_step, s.eta, leader))
        steps, pos = read_component(d / "run.rrd", f"/map/{n}/position", "Points2D:positions")
        assert np.array_equal(steps, s.state_step[::every])
        want = to_map(s.eta[::every, 0], s.eta[::every, 1])
        assert np.allclose(pos, want, rtol=0, atol=1e-5)  # Rerun stores positions as float32
        steps, b = read_component(d / "run.rrd", f"/estimate/b/{n}", "Scalars:scalars")
        assert np.array_equal(b[:, :3], s.guidance["b_hat"]) and np.array_equal(b[:, 3:], np.tile(sc.b(), (len(b), 1)))
        steps, tau = read_component(d / "run.rrd", f"/thrust/{n}", "Scalars:scalars")
        assert np.array_equal(steps, s.cmd_step) and np.array_equal(tau, s.tau)


def test_formation_error_series_agrees_with_the_run_summary(short_run):
    d = short_run
    s = summary(d)
    for row in s["ships"]:
        _, err = read_component(d / "run.rrd", f"/errors/formation/ship{row['ship']}", "Scalars:scalars")
        assert err[-1, 0] == row["final_formation_error_m"]
        assert err[:, 0].max() == row["max_formation_error_m"]


def test_report_json_has_the_table(short_run):
    import json

    rep = json.loads(fleet("report", str(short_run / "run.mcap"), "--json").stdout)
    assert [r["ship"] for r in rep["ships"]] == [1, 2, 3]
    assert rep["recovered_from_truncated_file"] is False


def _bad_inputs(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    text = tmp_path / "notes.mcap"
    text.write_text("this is not an MCAP file\n")
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/camera/image", "json", sid)
        w.add_message(cid, log_time=0, data=b"{}", publish_time=0)
        w.finish()
    return {empty: "empty file", text: "not an MCAP file", other: "no fleet channels"}


@pytest.mark.parametrize("command", ["report", "replay"])
def test_bad_input_files_get_a_clear_error(tmp_path, command):
    for path, message in _bad_inputs(tmp_path).items():
        p = fleet(command, str(path), check=False)
        assert p.returncode == 2, (path, p.stdout, p.stderr)
        assert message in p.stderr and "Traceback" not in p.stderr, p.stderr
    missing = fleet(command, str(tmp_path / "nope.mcap"), check=False)
    assert missing.returncode == 2 and "No such file" in missing.stderr and "Traceback" not in missing.stderr


def test_recorder_killed_with_sigkill_report_and_recover(tmp_path):
    """A recorder_kill fault mid-run leaves a file without footer; report reads it, recover fixes it."""
    sc_text = (ROOT / "scenarios" / "paper.toml").read_text()
    sc_text = sc_text.replace("duration = 200.0", "duration = 20.0")
    sc_text += '\n[recording]\nchunk_size = 32768\n\n[[faults]]\nkind = "recorder_kill"\nt = 10.0\n'
    f = tmp_path / "reckill.toml"
    f.write_text(sc_text)
    p = fleet("run", str(f), "--out", str(tmp_path / "runs"), "--quiet", check=False)
    d = run_dir(tmp_path / "runs")
    broken = d / "run.mcap"
    with open(broken, "rb") as fh, pytest.raises(McapError):
        make_reader(fh).get_summary()  # no footer: the indexed reader refuses it
    rep = fleet("report", str(broken), check=False)
    assert rep.returncode == 0, rep.stderr
    assert "in slot (0.1 m) at" in rep.stdout and "no valid footer" in rep.stderr
    fixed = tmp_path / "fixed.mcap"
    rec = fleet("recover", str(broken), "-o", str(fixed))
    with open(fixed, "rb") as fh:
        summ = make_reader(fh).get_summary()
    n = summ.statistics.message_count
    assert f"wrote {n} messages" in rec.stdout
    # The recorder died at step 1000 (the plant waits for the kill in lockstep): every state, cmd,
    # guidance and clock message up to then was received; at most one 32 KiB chunk of them is lost.
    per_step = 3 * 3 + 1  # state, cmd, guidance per ship, clock
    expected = 1000 * per_step + 100  # and the fleet's Foxglove poses at 10 Hz
    max_chunk_msgs = 32768 // 60 + 1  # no message is smaller than 60 bytes
    assert expected - max_chunk_msgs <= n <= expected + 2 * per_step + 20, (n, expected)
    data = read_run(fixed)
    assert data.recovered is False and data.scenario.timing.duration == 20.0
    _ = p


def test_spawn_without_a_display_writes_the_file_instead(short_run):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    p = subprocess.run([sys.executable, "-m", "launch.cli", "replay", str(short_run / "run.mcap"), "--spawn"],
                       cwd=ROOT, capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "no display here" in p.stderr
    assert "/map/ship1/hull" in entity_paths(short_run / "run.rrd")
