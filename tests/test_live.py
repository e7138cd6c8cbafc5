"""The live view (`fleet run --rerun`): the replay's layout, streamed while the run goes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from fleetrun import fleet, paper_scenario, run_dir
from rrd_read import entity_paths, read_component, temporal_rows
from test_replay import GUST, KILL

from fleet.metrics import formation_error, leader_track
from fleet.scenario_toml import parse_scenario
from logging_tools.live import LIVE_RATE_HZ, LiveView
from logging_tools.mcap_io import read_run
from logging_tools.replay import hull_world, to_map

STATE_MAP = ("hull", "position", "heading", "trail", "slot")  # map layers drawn from states alone
GUIDANCE_MAP = ("collaborator", "mediator", "desired_velocity")
GUIDANCE_SERIES = ("/errors/along_cross", "/errors/omega_tilde", "/errors/z_psi", "/errors/z_nu_norm",
                   "/errors/log10_V", "/disturbance/x", "/disturbance/y", "/disturbance/N")
THRUST = ("/thrust/X", "/thrust/Y", "/thrust/N")
WHOLE_FORMATION = "/formation/"  # drawn by the replay from the whole run, not live


def _every(sc) -> int:
    return int(round(1.0 / (LIVE_RATE_HZ * sc.timing.dt)))


def _live_rows_are_the_replays(live_rrd: Path, replay_rrd: Path, every: int) -> int:
    """Every row of the live view is the replay's row of the same entity at the same step and time
    (the replay has one at every step the live view draws); returns how many rows were compared."""
    live, rep = temporal_rows(live_rrd), temporal_rows(replay_rrd)
    # the whole formation's series (composition error, leader U, lag) need the whole run: replay only
    rep = {k: v for k, v in rep.items() if not k[0].startswith(WHOLE_FORMATION)}
    assert set(live) == set(rep), set(live) ^ set(rep)
    n = 0
    for key, rows in live.items():
        if key[1].startswith("Clear:"):
            continue  # breaks: where the drawn rows skip one, compared on their own (test below)
        want = rep[key] if "/events" in key[0] else [r for r in rep[key] if r[0] % every == 0]
        assert sorted(rows, key=repr) == sorted(want, key=repr), key
        n += len(rows)
    return n


def test_fleet_run_rerun_save_streams_the_replay_layout(tmp_path):
    """`fleet run --rerun-save` (the distributed engine, real processes): the live .rrd holds the map
    and the series at the live rate, positions equal to the run's MCAP."""
    out, rrd = tmp_path / "runs", tmp_path / "live.rrd"
    fleet("run", "scenarios/paper.toml", "--duration", "5", "--quiet", "--out", str(out), "--rerun-save", str(rrd),
          timeout=300)
    d = run_dir(out)
    data = read_run(d / "run.mcap")
    sc = data.scenario
    every = _every(sc)
    ents = entity_paths(rrd)
    assert {"/map/path", "/map/leader"} <= ents
    leader = leader_track(sc, sc.steps + 1)
    for sid in sc.ship_ids:
        s, n = data.ships[sid], f"ship{sid}"
        assert {f"/map/{n}/{x}" for x in STATE_MAP} | {f"/errors/formation/{n}"} <= ents
        rows = s.state_step % every == 0
        steps, eta = s.state_step[rows], s.eta[rows]
        assert steps[-1] == sc.steps and len(steps) == sc.steps // every + 1
        got_steps, pos = read_component(rrd, f"/map/{n}/position", "Points2D:positions")
        assert np.array_equal(got_steps, steps)
        assert np.array_equal(pos, to_map(eta[:, 0], eta[:, 1]).astype(np.float32))  # Rerun keeps float32
        got_steps, hull = read_component(rrd, f"/map/{n}/hull", "LineStrips2D:strips")
        assert np.array_equal(got_steps, steps)
        assert np.array_equal(np.array(hull.tolist(), dtype=np.float32), hull_world(eta))
        got_steps, err = read_component(rrd, f"/errors/formation/{n}", "Scalars:scalars")
        assert np.array_equal(got_steps, steps)
        assert np.array_equal(err[:, 0], formation_error(sc, sid, steps, eta, leader))
    # The guidance, command and event layers: the launcher feeds the view every kind it draws
    # (LiveView.subscribe), so all of them are there, row for row the replay's.
    drawn = {e for e, _ in temporal_rows(rrd)}  # entities with rows (the series' styles are static)
    fed = {f"{p}/ship{sid}" in drawn for sid in sc.ship_ids for p in GUIDANCE_SERIES + THRUST}
    fed |= {f"/map/ship{sid}/collaborator" in drawn for sid in sc.ship_ids} | {"/events" in drawn}
    assert fed == {True}, "the live view is missing guidance, thrust or events"
    fleet("replay", str(d / "run.mcap"), "-o", str(d / "run.rrd"))
    _live_rows_are_the_replays(rrd, d / "run.rrd", every)


def live_and_replay(tmp_path: Path, text: str, run: str):
    """The in-process run of this scenario fed to a live view saved to tmp_path/live.rrd as it goes,
    recorded to run.mcap and replayed to run.rrd; returns the scenario."""
    import rerun as rr

    from launch.inprocess import run_inprocess
    from launch.runinfo import run_metadata
    from logging_tools.mcap_io import RunWriter
    from logging_tools.replay import APP_ID, blueprint, replay

    sc = parse_scenario(text)
    w = RunWriter.for_scenario(tmp_path / "run.mcap", sc, text, run_metadata(sc, run, "inprocess", "lockstep"))
    rec = rr.RecordingStream(APP_ID, recording_id=f"{run}-live")
    rec.save(str(tmp_path / "live.rrd"), default_blueprint=blueprint())
    live = LiveView(rec, sc)

    def sink(key: str, data: bytes, ns: int) -> None:
        w.write(key, data, ns, ns)
        live.on_sample(key, data)

    run_inprocess(sc, run, sink, progress=False)
    w.close()
    live.close()
    replay(tmp_path / "run.mcap", tmp_path / "run.rrd", quiet=True)
    return sc


def test_live_view_fed_every_message_draws_what_the_replay_draws(tmp_path):
    """Fed every message the fleet publishes (the in-process engine's bytes are the distributed
    fleet's, byte for byte), the live view has the replay's entities (but the whole-run tracks) and
    each of its rows is the replay's row at that step; a disturbance change included."""
    text = Path(paper_scenario(tmp_path, 20.0, GUST, name="gust")).read_text()
    sc = live_and_replay(tmp_path, text, "livetest")
    ents_live, ents_replay = entity_paths(tmp_path / "live.rrd"), entity_paths(tmp_path / "run.rrd")
    assert ents_live == {e for e in ents_replay if not e.startswith(WHOLE_FORMATION)} - {
        f"/map/ship{sid}/track" for sid in sc.ship_ids}
    for sid in sc.ship_ids:
        n = f"ship{sid}"
        assert {f"/map/{n}/{x}" for x in STATE_MAP + GUIDANCE_MAP} <= ents_live
        assert {f"{p}/{n}" for p in GUIDANCE_SERIES + THRUST + ("/errors/formation",)} <= ents_live
    assert {"/map/path", "/map/grid", "/map/leader", "/events", "/errors/formation/events/fault"} <= ents_live
    rows = _live_rows_are_the_replays(tmp_path / "live.rrd", tmp_path / "run.rrd", _every(sc))
    assert rows > 8000  # 101 rows of over 80 entity components, and the events
    # the true b in the live view switched at the fault, as in the replay
    for j, a in enumerate("xyN"):
        steps, b = read_component(tmp_path / "live.rrd", f"/disturbance/{a}/true", "Scalars:scalars")
        assert np.all(b[steps < 1000, 0] == sc.b()[j])
        assert np.allclose(b[steps >= 1000, 0], [0.0, -2.0, 0.0][j], rtol=0, atol=1e-12)


def test_live_view_of_a_killed_ship_breaks_and_shows_zero_thrust(tmp_path):
    """A real distributed run with ship 3 killed at 5 s and restarted at 9 s, its recorded messages
    fed to a live view in the recorder's order (the launcher feeds the view the same bytes as they
    arrive): the view breaks ship 3's guidance series at the first drawn step it lost, shows it zero
    thrust while lost, and every other row is the replay's."""
    import rerun as rr
    from mcap.reader import make_reader
    from rrd_read import clear_steps

    from logging_tools.replay import APP_ID, blueprint, replay

    f = paper_scenario(tmp_path, 12.0, KILL, name="killed")
    fleet("run", f, "--out", str(tmp_path / "runs"), "--quiet", timeout=300)
    d = run_dir(tmp_path / "runs")
    data = read_run(d / "run.mcap")
    sc, run = data.scenario, data.metadata["fleetsim"]["run"]
    every = _every(sc)
    rec = rr.RecordingStream(APP_ID, recording_id=f"{run}-live")
    rec.save(str(tmp_path / "live.rrd"), default_blueprint=blueprint(sc.timing.duration))
    live = LiveView(rec, sc, run)
    with open(d / "run.mcap", "rb") as fh:
        for _, ch, msg in make_reader(fh).iter_messages():
            key = ch.topic if ch.topic.startswith("fleet/") else f"fleet/{run}/{ch.topic}"
            live.on_sample(key, msg.data)
    live.close()
    replay(d / "run.mcap", tmp_path / "run.rrd", quiet=True)
    _live_rows_are_the_replays(tmp_path / "live.rrd", tmp_path / "run.rrd", every)
    (lost,) = [e.step for e in data.events if e.kind == "member_lost"]
    (back,) = [e.step for e in data.events if e.kind == "member_rejoined"]
    first_missing = (lost + every - 1) // every * every  # the first drawn step without guidance
    for p in GUIDANCE_SERIES:
        assert clear_steps(tmp_path / "live.rrd", f"{p}/ship3").tolist() == [first_missing], p
        assert len(clear_steps(tmp_path / "live.rrd", f"{p}/ship1")) == 0
    for p in THRUST:
        steps, tau = read_component(tmp_path / "live.rrd", f"{p}/ship3", "Scalars:scalars")
        assert np.array_equal(steps, np.arange(0, sc.steps, every))  # a row at every drawn step k < N: held over k
        assert np.all(tau[(steps >= lost) & (steps < back), 0] == 0.0)
