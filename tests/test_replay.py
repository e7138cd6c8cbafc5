"""Replay in Rerun, the report, Foxglove channels, crash recovery, bad input."""

import io
import os
import struct
import subprocess
import sys

import numpy as np
import pytest
from fleetrun import PAPER, ROOT, fleet, paper_scenario, run_dir, summary
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import Writer
from rrd_read import (
    blueprint_views,
    clear_steps,
    colours_by_entity,
    entity_paths,
    properties,
    read_component,
    read_static,
    recording_name,
    text_log,
)

from fleet.metrics import formation_error, leader_track
from launch import exitcodes
from logging_tools.mcap_io import REORDER_S, SCENARIO_ATTACHMENT, read_run
from logging_tools.replay import MAP_RATE_HZ, SHADE, to_map
from logging_tools.style import PALETTE, colour, shade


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
        for e in (f"/map/{n}/hull", f"/map/{n}/position", f"/map/{n}/heading", f"/map/{n}/trail", f"/map/{n}/slot",
                  f"/map/{n}/collaborator", f"/map/{n}/mediator", f"/map/{n}/desired_velocity",
                  f"/errors/formation/{n}", f"/errors/log10_formation/{n}", f"/errors/along_cross/{n}",
                  f"/errors/omega_tilde/{n}", f"/errors/z_psi/{n}", f"/errors/z_nu_norm/{n}", f"/errors/log10_V/{n}",
                  *(f"/disturbance/{a}/{n}" for a in "xyN"), *(f"/thrust/{a}/{n}" for a in "XYN")):
            assert e in ents, e
    assert {"/map/path", "/map/grid", "/map/scale", "/map/leader", "/events"} <= ents
    assert {f"/disturbance/{a}/true" for a in "xyN"} <= ents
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
        steps, _ = read_component(d / "run.rrd", f"/errors/log10_formation/{n}", "Scalars:scalars")
        assert np.array_equal(steps, s.state_step)
        for j, a in enumerate("xyN"):
            steps, b = read_component(d / "run.rrd", f"/disturbance/{a}/{n}", "Scalars:scalars")
            assert np.array_equal(steps, s.guidance["step"]) and np.array_equal(b[:, 0], s.guidance["b_hat"][:, j])
            # no fault, no loss, no thrust limit: the plant applied every command over its own step
            # (the last, answering the last state, is never integrated: there is no step after it)
            steps, tau = read_component(d / "run.rrd", f"/thrust/{'XYN'[j]}/{n}", "Scalars:scalars")
            assert np.array_equal(steps, s.cmd_step[:-1]) and np.array_equal(tau[:, 0], s.tau[:-1, j])
        assert len(clear_steps(d / "run.rrd", f"/errors/z_psi/{n}")) == 0  # nothing was lost: no break
    for j, a in enumerate("xyN"):  # the true b once per axis, from the first step to the last
        steps, b = read_component(d / "run.rrd", f"/disturbance/{a}/true", "Scalars:scalars")
        assert steps[0] == 0 and steps[-1] == 4000 and np.all(b[:, 0] == sc.b()[j])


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
        steps, bb = read_component(d / "run.rrd", f"/disturbance/y/ship{sid}", "Scalars:scalars")
        assert np.array_equal(steps, gd["step"]) and np.array_equal(bb[:, 0], gd["b_hat"][:, 1])
    for j, a in enumerate("xyN"):  # a step at the fault: rows on both sides of it, so no ramp is drawn
        steps, bt = read_component(d / "run.rrd", f"/disturbance/{a}/true", "Scalars:scalars")
        assert {ev.step - 1, ev.step} <= set(steps.tolist()) and steps[0] == 0 and steps[-1] == 2000
        assert np.array_equal(bt[:, 0], np.where(steps >= ev.step, ev.detail["b"][j], sc.b()[j]))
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
    """c is base mixed towards white (hue kept), to rounding; never towards black."""
    c, base = c[:3].astype(float), base[:3].astype(float)
    room = 255.0 - base
    f = float((c - base) @ room / (room @ room)) if room @ room > 0 else 0.0  # least squares
    return 0.0 <= f <= 1.0 and np.abs(np.round(base + f * room) - c).max() <= 1.0


def _contrast(a, b) -> float:
    """WCAG 2 contrast ratio of two sRGB colours (1: the same luminance, 21: black on white)."""
    def lum(c):
        x = np.asarray(c[:3], float) / 255
        x = np.where(x <= 0.03928, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
        return 0.2126 * x[0] + 0.7152 * x[1] + 0.0722 * x[2]
    lo, hi = sorted([lum(a), lum(b)])
    return (hi + 0.05) / (lo + 0.05)


# Rerun's dark theme draws on near-black (the screenshots: about rgb(12, 12, 12)), its light theme on
# white. A line of contrast 1.6 against both is still told from the background at a glance (the
# team's floor, picked by looking; the old black leader had 1.0 on the dark theme, the old shades
# mixed to black 1.3).
DARK, LIGHT, MIN_CONTRAST = (18, 18, 18), (255, 255, 255), 1.6


def test_every_colour_reads_on_dark_and_light_themes(short_run):
    cols = colours_by_entity(short_run / "run.rrd")
    for e, cs in cols.items():
        for c in np.unique(cs, axis=0):
            assert min(_contrast(c, DARK), _contrast(c, LIGHT)) >= MIN_CONTRAST, (e, c)
    leader = np.unique(cols["/map/leader"], axis=0)
    assert len(leader) == 1 and _contrast(leader[0], DARK) > 4 and _contrast(leader[0], LIGHT) > 3
    # and every ship the palette could give, with every shade the replay uses
    for base in PALETTE:
        for f in SHADE.values():
            c = shade(base, f)
            assert min(_contrast(c, DARK), _contrast(c, LIGHT)) >= MIN_CONTRAST, (base, f)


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
        want |= {f"{p}/ship{sid}" for p in ("/errors/formation", "/errors/log10_formation", "/errors/along_cross",
                                             "/errors/omega_tilde", "/errors/z_psi", "/errors/z_nu_norm",
                                             "/errors/log10_V", "/disturbance/x", "/disturbance/N", "/thrust/X",
                                             "/thrust/N")}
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
            damaged: "scenario attachment"}


@pytest.mark.parametrize("command", ["report", "replay"])
def test_bad_input_files_get_a_clear_error(tmp_path, command):
    for path, message in _bad_inputs(tmp_path).items():
        p = fleet(command, str(path), check=False)
        assert p.returncode == exitcodes.BAD_INPUT, (path, p.stdout, p.stderr)
        assert message in p.stderr and "Traceback" not in p.stderr, p.stderr
    missing = fleet(command, str(tmp_path / "nope.mcap"), check=False)
    assert missing.returncode == exitcodes.BAD_INPUT
    assert "No such file" in missing.stderr and "Traceback" not in missing.stderr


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
    assert "in formation (0.1 m)" in rep.stdout and "no valid footer" in rep.stderr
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
    # guidance and clock message up to then was received; at most one 32 KiB chunk of them is lost, and
    # what the recorder held to write in order (REORDER_S of simulation time).
    per_step = 3 * 3 + 1  # state, cmd, guidance per ship, clock
    expected = 1000 * per_step + 600 + 1  # and per ship a Foxglove pose and frame at 10 Hz, the scene every 10 s
    max_chunk_msgs = 32768 // 60 + 1  # no message is smaller than 60 bytes
    held = int(REORDER_S / 0.01 + 1) * per_step
    assert expected - max_chunk_msgs - held <= n <= expected + 2 * per_step + 20, (n, expected)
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
    assert p.returncode == exitcodes.NO_VIEWER, p.stderr
    assert "no display here" in p.stderr and str(tmp_path / "run.rrd") in p.stderr
    assert "/map/ship1/hull" in entity_paths(tmp_path / "run.rrd")


KILL = ('[[faults]]\nkind = "kill"\nship = 3\nt = 5.0\n\n'
        '[[faults]]\nkind = "restart"\nship = 3\nt = 9.0\n')


@pytest.fixture(scope="module")
def kill_run(tmp_path_factory):
    """Ship 3 killed at 5 s and restarted at 9 s, distributed (real processes), replayed."""
    tmp = tmp_path_factory.mktemp("killreplay")
    f = paper_scenario(tmp, 12.0, KILL, name="killed")
    fleet("run", f, "--out", str(tmp / "runs"), "--quiet", timeout=300)
    d = run_dir(tmp / "runs")
    fleet("replay", str(d / "run.mcap"), "-o", str(d / "run.rrd"))
    return d, read_run(d / "run.mcap")


def _loss(data) -> tuple[int, int]:
    (lost,) = [e.step for e in data.events if e.kind == "member_lost" and e.ship == 3]
    (back,) = [e.step for e in data.events if e.kind == "member_rejoined" and e.ship == 3]
    return lost, back


@pytest.mark.timeout(400)
def test_a_killed_ships_series_break_where_its_vessel_was_lost(kill_run):
    """Ship 3 sends no guidance from its kill to its restart: every series drawn from its guidance
    has a Clear (Rerun's hole in a line) at the first step missing and no row inside the gap; the
    other ships' series and every formation error (the plant keeps publishing states) are unbroken."""
    d, data = kill_run
    lost, back = _loss(data)
    g3 = data.ships[3].guidance["step"]
    gaps = np.nonzero(np.diff(g3) > 1)[0]
    assert len(gaps) == 1 and g3[gaps[0]] + 1 == lost == 500 and g3[gaps[0] + 1] == back == 900  # from the MCAP
    series = ["/errors/along_cross", "/errors/omega_tilde", "/errors/z_psi", "/errors/z_nu_norm", "/errors/log10_V",
              "/disturbance/x", "/disturbance/y", "/disturbance/N"]
    for p in series:
        assert clear_steps(d / "run.rrd", f"{p}/ship3").tolist() == [lost], p
        steps, _ = read_component(d / "run.rrd", f"{p}/ship3", "Scalars:scalars")
        assert not np.any((steps >= lost) & (steps < back)) and steps[-1] == 1200, p
        for sid in (1, 2):
            assert len(clear_steps(d / "run.rrd", f"{p}/ship{sid}")) == 0, (p, sid)
    for sid in (1, 2, 3):
        assert len(clear_steps(d / "run.rrd", f"/errors/formation/ship{sid}")) == 0


@pytest.mark.timeout(400)
def test_the_thrust_shown_is_what_the_plant_applied(kill_run):
    """Under `lost_command = "zero"` the plant gives a lost ship zero thrust: ship 3's tau is 0 from
    its loss to its rejoin, its own command (the MCAP's) at every other step; the other ships get
    their commands at every step. One row per plant step integrated (the thrust held over [k, k+1),
    as state k + 1 records it), not per command received."""
    d, data = kill_run
    lost, back = _loss(data)
    assert data.scenario.lost_command == "zero"
    for sid in (1, 2, 3):
        s = data.ships[sid]
        cmd = dict(zip(s.cmd_step.tolist(), map(tuple, s.tau), strict=True))
        for j, a in enumerate("XYN"):
            steps, tau = read_component(d / "run.rrd", f"/thrust/{a}/ship{sid}", "Scalars:scalars")
            assert np.array_equal(steps, np.arange(1200))
            for k, v in zip(steps.tolist(), tau[:, 0], strict=True):
                want = 0.0 if sid == 3 and lost <= k < back else cmd[k][j]
                assert v == want, (sid, a, k, v, want)
    _, tau_x = read_component(d / "run.rrd", "/thrust/X/ship3", "Scalars:scalars")
    assert np.all(tau_x[lost:back, 0] == 0.0) and np.any(tau_x[:lost, 0] != 0.0)


def test_a_file_without_tau_applied_has_its_thrust_rebuilt_from_the_commands_and_events():
    """Files recorded before states carried `tau_applied`: the replay derives the thrust from the
    commands, the stale and lost events and the scenario's policy (a lost ship: zero)."""
    from fleet import messages as m
    from fleet.scenario_toml import parse_scenario
    from logging_tools.replay import applied_thrust, membership

    sc = parse_scenario(PAPER)
    steps = np.arange(6)
    ev = [m.Event(1, 0.02, "member_lost", 1, {"step": 2}, 2), m.Event(1, 0.04, "member_rejoined", 1, {"step": 4}, 4),
          m.Event(1, 0.05, "stale", 1, {"step": 5}, 5)]
    cmd_step = np.array([0, 1, 4, 5])
    tau = np.array([[1.0, 0, 0], [2.0, 0, 0], [4.0, 0, 0], [5.0, 0, 0]])
    out = applied_thrust(sc, 1, steps, steps * 0.01, cmd_step, tau, membership(ev, 1, 0.01))
    assert out[:, 0].tolist() == [1.0, 2.0, 0.0, 0.0, 4.0, 4.0]  # lost: zero; stale at 5: the last held


@pytest.mark.timeout(400)
def test_events_are_one_readable_line_each_and_markers_say_what_they_mark(kill_run):
    import re

    d, data = kill_run
    lines = text_log(d / "run.rrd")
    texts = [t for _, _, t in lines]
    assert "t = 5.00 s  fault: kill ship 3" in texts
    assert "t = 5.00 s  member lost: ship 3, its thrust set to zero" in texts
    assert "t = 9.00 s  fault: restart ship 3" in texts and "t = 9.00 s  member rejoined: ship 3" in texts
    assert texts[-1] == "t = 12.00 s  run ended: 1200 steps"
    for step, level, t in lines:
        assert "\n" not in t and "{" not in t and "wall" not in t and "published" not in t, t
        assert not re.search(r"\d{7,}", t), t  # no epoch seconds, no raw counters
        assert level in ("INFO", "WARN")
        assert t.startswith(f"t = {step * data.scenario.timing.dt:.2f} s  "), (step, t)
    # one marker series per kind, named for it, each marker on ship 3's own formation error
    leader = leader_track(data.scenario, 1201)
    s3 = data.ships[3]
    err3 = formation_error(data.scenario, 3, s3.state_step, s3.eta, leader)
    lost, back = _loss(data)
    for kind, name, step in (("fault", "fault", [lost, back]), ("member_lost", "member lost", [lost]),
                             ("member_rejoined", "member rejoined", [back])):
        ent = f"/errors/formation/events/{kind}"
        assert read_static(d / "run.rrd", ent, "SeriesPoints:names").tolist() == [name]
        steps, y = read_component(d / "run.rrd", ent, "Scalars:scalars")
        assert steps.tolist() == step and np.array_equal(y[:, 0], err3[step])
        steps, ly = read_component(d / "run.rrd", f"/errors/log10_formation/events/{kind}", "Scalars:scalars")
        assert np.allclose(ly[:, 0], np.log10(err3[step]), rtol=0, atol=1e-12)


def test_the_recording_says_which_run_it_is(short_run):
    data = read_run(short_run / "run.mcap")
    meta = data.metadata["fleetsim"]
    p = properties(short_run / "run.rrd", "fleetsim")
    assert p["scenario"] == "paper" == data.scenario.name and p["engine"] == "inprocess" and p["mode"] == "lockstep"
    assert p["fleetsim"] == meta["fleetsim"] and p["run"] == meta["run"] and p["ships"] == "1, 2, 3"
    assert recording_name(short_run / "run.rrd") == meta["run"]


def test_every_series_view_shows_the_whole_run(short_run):
    """Each time series view's time axis spans the run (0 to its 40 s) and shows every row, whatever
    the cursor; the titles are the README's symbols, short."""
    views = blueprint_views(short_run / "run.rrd")
    series = {n: v for n, v in views.items() if v.get("class") == "TimeSeries"}
    # formation error (log, linear), the whole formation (composition, leader U, schedule lag), the
    # law, b per axis, tau per axis
    assert len(series) == 2 + 3 + 5 + 3 + 3
    for n, v in series.items():
        assert v["view_range"] == {"start": 0, "end": 40_000_000_000}, n
        assert {r["timeline"]: r["range"] for r in v["time_ranges"]} == {
            "sim_time": {"start": None, "end": None}, "step": {"start": None, "end": None}}, n  # infinite
        assert len(n) <= 24 and "~" not in n and "omega" not in n, n
    assert {"log₁₀ formation error", "formation error [m]", "s̃, ẽ [m]", "ω̃", "z_ψ [rad]", "|z_ν|",
            "log₁₀ V"} <= set(series)
    assert views["log₁₀ formation error"]["origin"] == "/errors/log10_formation"
