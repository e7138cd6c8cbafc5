"""The live view (`fleet run --rerun`): the replay's layout, streamed while the run goes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from fleetrun import fleet, paper_scenario, run_dir
from test_replay import GUST

from fleet.metrics import formation_error, leader_track
from fleet.scenario import parse_scenario
from logging_tools.live import LIVE_RATE_HZ, LiveView
from logging_tools.mcap_io import read_run
from logging_tools.replay import hull_world, to_map
from logging_tools.rrd_read import entity_paths, read_component, temporal_rows

STATE_MAP = ("hull", "position", "trail", "slot")  # map layers drawn from states alone
GUIDANCE_MAP = ("collaborator", "mediator", "desired_velocity")
GUIDANCE_SERIES = ("/errors/along_cross", "/errors/omega_tilde", "/errors/z_psi", "/errors/z_nu_norm",
                   "/errors/log10_V", "/estimate/b")


def _every(sc) -> int:
    return int(round(1.0 / (LIVE_RATE_HZ * sc.timing.dt)))


def _live_rows_are_the_replays(live_rrd: Path, replay_rrd: Path, every: int) -> int:
    """Every row of the live view is the replay's row of the same entity at the same step and time
    (the replay has one at every step the live view draws); returns how many rows were compared."""
    live, rep = temporal_rows(live_rrd), temporal_rows(replay_rrd)
    assert set(live) == set(rep), set(live) ^ set(rep)
    n = 0
    for key, rows in live.items():
        want = rep[key] if key[0].endswith("events") else [r for r in rep[key] if r[0] % every == 0]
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
    fed = {f"{p}/ship{sid}" in drawn for sid in sc.ship_ids for p in GUIDANCE_SERIES + ("/thrust",)}
    fed |= {f"/map/ship{sid}/collaborator" in drawn for sid in sc.ship_ids} | {"/events" in drawn}
    assert fed == {True}, "the live view is missing guidance, thrust or events"
    fleet("replay", str(d / "run.mcap"), "-o", str(d / "run.rrd"))
    _live_rows_are_the_replays(rrd, d / "run.rrd", every)


def test_live_view_fed_every_message_draws_what_the_replay_draws(tmp_path):
    """Fed every message the fleet publishes (the in-process engine's bytes are the distributed
    fleet's, byte for byte), the live view has the replay's entities (but the whole-run tracks) and
    each of its rows is the replay's row at that step; a disturbance change included."""
    import rerun as rr

    from launch.inprocess import run_inprocess
    from launch.runinfo import run_metadata
    from logging_tools.mcap_io import RunWriter
    from logging_tools.replay import APP_ID, blueprint, replay

    text = Path(paper_scenario(tmp_path, 20.0, GUST, name="gust")).read_text()
    sc = parse_scenario(text)
    run = "livetest"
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
    ents_live, ents_replay = entity_paths(tmp_path / "live.rrd"), entity_paths(tmp_path / "run.rrd")
    assert ents_live == ents_replay - {f"/map/ship{sid}/track" for sid in sc.ship_ids}
    for sid in sc.ship_ids:
        n = f"ship{sid}"
        assert {f"/map/{n}/{x}" for x in STATE_MAP + GUIDANCE_MAP} <= ents_live
        assert {f"{p}/{n}" for p in GUIDANCE_SERIES + ("/errors/formation", "/thrust")} <= ents_live
    assert {"/map/path", "/map/leader", "/events", "/errors/formation/events"} <= ents_live
    rows = _live_rows_are_the_replays(tmp_path / "live.rrd", tmp_path / "run.rrd", _every(sc))
    assert rows > 8000  # measured 8493: 101 rows of 84 entity components, and the events
    # the true b in the live view switched at the fault, as in the replay
    steps, b = read_component(tmp_path / "live.rrd", "/estimate/b/ship1", "Scalars:scalars")
    assert np.array_equal(b[steps < 1000, 3:], np.tile(sc.b(), ((steps < 1000).sum(), 1)))
    assert np.allclose(b[steps >= 1000, 3:], [0.0, -2.0, 0.0], rtol=0, atol=1e-12)
