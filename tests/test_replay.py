"""Replay in Rerun, the report, Foxglove channels, crash recovery, bad input."""

import io
import os
import struct
import subprocess
import sys

import numpy as np
import pytest
from fleetrun import ROOT, fleet, paper_scenario, run_dir, summary
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import Writer

from fleet.metrics import formation_error, leader_track
from logging_tools.mcap_io import SCENARIO_ATTACHMENT, read_run
from logging_tools.replay import MAP_RATE_HZ, colour, to_map
from logging_tools.rrd_read import colours_by_entity, entity_paths, read_component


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
                  f"/errors/z_psi/{n}", f"/errors/z_nu_norm/{n}", f"/errors/log10_V/{n}", f"/estimate/b/{n}",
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


# The CLF (7) of the sampled loop. Continuous time gives V_dot = -k_psi z_psi^2 - z_nu^T (D + K_nu) z_nu
# <= 0; the simulator holds tau over a step and steps b_hat and varpi_c by forward Euler, so it settles
# at an O(dt) distance from z = 0, b~ = 0 and V stops falling at a floor of order dt^2. Measured on the
# whole 200 s case study at dt = 0.01: V falls at every step until 177 s (ship 3) / 180 s (ship 1),
# where V = 1.7e-9 / 2.5e-9 V(0); below that it rises at up to 1.9e-3 of V per step, to V(200 s) =
# 2.3e-6 (ship 3). At dt = 0.005 the same floor is 4x lower (5.7e-7): a sampling effect.
GUST = '[[faults]]\nkind = "disturbance"\nt = 10.0\nmagnitude = 2.0\nfrom_deg = 90.0\n'  # b = [0, -2, 0]
SAMPLING_FLOOR = 1e-6  # of V(0); V may rise only below it (the first rise came at 1.7e-9 V(0))
MAX_REL_RISE = 1e-2  # of V per step, below the floor (measured at most 1.9e-3)


def _clf_numpy(sc, gd: dict, b: np.ndarray) -> np.ndarray:
    """(7) from read_run's arrays, by another route than the replay's: V_g + b~^T Gamma^-1 b~ / 2."""
    bt = gd["b_hat"] - b
    w = np.linalg.solve(np.array(sc.gains.Gamma, dtype=float), bt.T).T
    return gd["V_g"] + 0.5 * np.sum(bt * w, axis=1)


def _largest_rise(V: np.ndarray, skip: tuple[int, ...] = ()) -> float:
    """The largest relative change of V per step (skipping the steps into `skip`), after checking
    that V rises only below the sampling floor and never by more than MAX_REL_RISE."""
    dV = np.diff(V)
    keep = np.ones(len(dV), bool)
    keep[[k - 1 for k in skip]] = False
    rel = dV[keep] / V[:-1][keep]
    above = V[:-1][keep] > SAMPLING_FLOOR * V[0]
    assert not np.any((dV[keep] > 0) & above), np.nonzero((dV[keep] > 0) & above)[0][:10]
    assert rel.max() <= MAX_REL_RISE, rel.max()
    return float(rel.max())


def test_clf_series_is_the_full_7_and_never_increases(short_run):
    """log10 V in the replay is (7) with the adaptation term, from the telemetry and the true b."""
    data = read_run(short_run / "run.mcap")
    sc = data.scenario
    for sid in sc.ship_ids:
        gd = data.ships[sid].guidance
        steps, logv = read_component(short_run / "run.rrd", f"/errors/log10_V/ship{sid}", "Scalars:scalars")
        assert np.array_equal(steps, gd["step"])
        V = _clf_numpy(sc, gd, np.tile(sc.b(), (len(steps), 1)))
        assert np.allclose(logv[:, 0], np.log10(V), rtol=0, atol=1e-12)
        # the b~ term is in: b_hat(0) = 0 and Gamma = I, so V(0) - V_g(0) = |b|^2 / 2 = 0.5
        assert V[0] - gd["V_g"][0] == pytest.approx(0.5 * sc.b() @ sc.b(), abs=1e-12)
        assert np.all(V >= gd["V_g"])
        # 40 s: far above the floor, V falls at every step (measured: largest change -3.2e-4 of V
        # per step, ship 2; the vessel's V_g alone rises at over 800 steps per ship, by up to 3.8e-3)
        assert _largest_rise(V) < 0.0
        assert np.any(np.diff(gd["V_g"]) > 0)


def test_clf_follows_a_disturbance_change(tmp_path):
    """A `disturbance` fault: the true b, and with it b~ and V, change at the step the plant applies it."""
    from logging_tools.replay import true_disturbance

    f = paper_scenario(tmp_path, 20.0, GUST.replace("t = 10.0", "t = 10.004"), name="gust")
    fleet("run", f, "--engine", "inprocess", "--out", str(tmp_path / "runs"), "--quiet")
    d = run_dir(tmp_path / "runs")
    fleet("replay", str(d / "run.mcap"), "-o", str(d / "run.rrd"))
    data = read_run(d / "run.mcap")
    sc = data.scenario
    (ev,) = [e for e in data.events if e.kind == "fault"]
    assert ev.step == 1000 and ev.detail["b"] == pytest.approx([0.0, -2.0, 0.0], abs=1e-12)
    for sid in sc.ship_ids:
        gd = data.ships[sid].guidance
        b = np.where((gd["step"] >= ev.step)[:, None], np.array(ev.detail["b"]), sc.b())
        assert np.array_equal(true_disturbance(sc, [], gd["step"]), b)  # from the scenario alone, too
        steps, bb = read_component(d / "run.rrd", f"/estimate/b/ship{sid}", "Scalars:scalars")
        assert np.array_equal(steps, gd["step"]) and np.array_equal(bb[:, 3:], b)
        _, logv = read_component(d / "run.rrd", f"/errors/log10_V/ship{sid}", "Scalars:scalars")
        V = _clf_numpy(sc, gd, b)
        assert np.allclose(logv[:, 0], np.log10(V), rtol=0, atol=1e-12)
        k = int(np.searchsorted(gd["step"], ev.step))
        # V jumps by the change of its b~ term (Gamma = I here) plus one ordinary step's decrease
        # (measured: jumps 0.94, 0.23, ... against steps of -3e-4, -4e-4)
        bt_old, bt_new = gd["b_hat"][k] - sc.b(), gd["b_hat"][k] - b[k]
        jump = 0.5 * (bt_new @ bt_new - bt_old @ bt_old)
        assert jump > 0.1 and abs(V[k] - V[k - 1] - jump) <= 2 * abs(V[k - 1] - V[k - 2])
        assert _largest_rise(V, skip=(k,)) < 0.0  # measured: V falls at every other step


def _is_shade(c: np.ndarray, base: np.ndarray) -> bool:
    """c is base mixed towards white or towards black (hue kept), to rounding."""
    c, base = c[:3].astype(float), base[:3].astype(float)
    for target in (255.0, 0.0):
        room = target - base
        f = float((c - base) @ room / (room @ room)) if room @ room > 0 else 0.0  # least squares
        if 0.0 <= f <= 1.0 and np.abs(np.round(base + f * room) - c).max() <= 1.0:
            return True
    return False


def test_each_ship_has_one_colour_everywhere(short_run):
    sc = read_run(short_run / "run.mcap").scenario
    cols = colours_by_entity(short_run / "run.rrd")
    bases = {}
    for i, sid in enumerate(sc.ship_ids):
        hull = np.unique(cols[f"/map/ship{sid}/hull"], axis=0)
        assert hull.tolist() == [list(colour(i)) + [255]]
        bases[sid] = hull[0]
    assert len({tuple(b) for b in bases.values()}) == len(bases)
    for sid, base in bases.items():
        mine = [e for e in cols if f"ship{sid}" in e.split("/")]
        want = {f"/map/ship{sid}/{x}" for x in ("hull", "position", "trail", "track", "slot", "collaborator",
                                                "mediator", "desired_velocity")}
        want |= {f"{p}/ship{sid}" for p in ("/errors/formation", "/errors/along_cross", "/errors/omega_tilde",
                                             "/errors/z_psi", "/errors/z_nu_norm", "/errors/log10_V",
                                             "/estimate/b", "/thrust")}
        assert want <= set(mine), want - set(mine)
        for e in mine:
            for c in np.unique(cols[e], axis=0):
                assert _is_shade(c, base), (e, c, base)
                assert not any(_is_shade(c, other) for o, other in bases.items() if o != sid), (e, c)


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
    # a run's file whose scenario attachment says it holds 10 MB more than the file has
    damaged = tmp_path / "damaged.mcap"
    buf = io.BytesIO()
    w = Writer(buf)
    w.start()
    w.add_attachment(0, 0, SCENARIO_ATTACHMENT, "application/toml", (ROOT / "scenarios" / "paper.toml").read_bytes())
    sid = w.register_schema("x", "jsonschema", b"{}")
    w.add_message(w.register_channel("fleet/r/clock", "json", sid), log_time=0, data=b"{}", publish_time=0)
    w.finish()
    data = bytearray(buf.getvalue())
    at = data.index(SCENARIO_ATTACHMENT.encode()) + len(SCENARIO_ATTACHMENT) + 4 + len("application/toml")
    struct.pack_into("<Q", data, at, struct.unpack_from("<Q", data, at)[0] + 10**7)
    damaged.write_bytes(bytes(data))
    return {empty: "empty file", text: "not an MCAP file", other: "no fleet channels",
            damaged: "cut or damaged before its first channel"}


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
    # an intended fault, not a failed run: the run went on to its end and says why the log stops early
    assert p.returncode == 0, p.stderr
    assert "the recorder was killed by a recorder_kill fault" in p.stdout
    assert "the recorder was killed by a recorder_kill fault" in rep.stdout and "before its end" not in rep.stdout
    assert summary(d)["completed"] is True and summary(d)["plant"]["steps"] == 2000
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


@pytest.mark.timeout(180)
def test_spawn_without_a_display_writes_the_file_instead(short_run, tmp_path):
    """In a directory of its own, so the .rrd checked is the one --spawn wrote, not the fixture's."""
    import shutil

    mcap = tmp_path / "run.mcap"
    shutil.copyfile(short_run / "run.mcap", mcap)
    assert not (tmp_path / "run.rrd").exists()
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    p = subprocess.run([sys.executable, "-m", "launch.cli", "replay", str(mcap), "--spawn"],
                       cwd=ROOT, capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "no display here" in p.stderr and str(tmp_path / "run.rrd") in p.stderr
    assert "/map/ship1/hull" in entity_paths(tmp_path / "run.rrd")
