"""A member with valid credentials (vessel 1's, as a buggy or compromised controller holds them, or
the formation leader's) against the record and the fleet: every reader recognizes a message only on
its exact key and from the member that may send it (fleet.topics), the hub grants vessel 1 exactly
its four keys and the leader its two and drops oversized puts, the plant's and the recorder's
budgets bound a flood, and the run's end tells the truth.

Files first (every reader at once: read_run, the report, the figure, the replay), then a real run
on a real authenticated hub with a rogue session holding vessel 1's credentials.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
from fleetrun import ROOT, assert_same_bytes, inprocess_bytes, paper_scenario, run_dir, summary
from mcap.records import Attachment, Channel, Metadata, Schema
from mcap.writer import Writer

from fleet import messages as m
from fleet.topics import KEY_BURST
from launch.security import configure_node, load_credentials
from launch.zsession import BLOCK, free_port, make_config
from logging_tools.mcap_io import RunWriter, read_file, read_run
from logging_tools.mcap_reader import RawMessage

V = m.SCHEMA_VERSION


def _forged(run: str, steps: int) -> list[tuple[str, bytes]]:
    """What vessel 1 could put, on its own keys and (without the exact grants) under ship/1/**:
    every kind of message, each one that would change what a reader says."""
    r = f"fleet/{run}"
    ev = lambda kind, ship, step=100, detail="": m.encode(m.Event(V, 1.0, kind, ship, detail, step))  # noqa: E731
    far = m.encode(m.ShipState(V, 2, 50, 0.5, (500.0, 500.0, 0.0), (0.0, 0.0, 0.0)))
    return [
        (f"{r}/ship/1/x/state", far), (f"{r}/ship/1/state/x", far), (f"{r}/ship/01/state", far),
        (f"{r}/ship/1/leader", m.encode(m.Leader(V, 10, 0.1, 99.0, 5.0, 0.0, 5.0, 0.0, [1]))),
        (f"{r}/leader", m.encode(m.Leader(V, 10, 0.1, 99.0, 5.0, 0.0, 5.0, 0.0, [1]))),  # tracking: no leader
        (f"{r}/ship/1/stats", m.encode(m.StepStats(V, 10, 0.1, True, [2], [3], [999.0], [2]))),
        (f"{r}/ship/1/clock", m.encode(m.Clock(V, 10**6, 1e4, "lockstep"))),
        (f"{r}/ship/1/events", ev("run_ended", None, steps, {"steps": steps})),
        (f"{r}/ship/1/events", ev("member_lost", 2, 50)),
        (f"{r}/ship/1/events", ev("leader_lost", 2, 50)),  # a vessel's own kind, about another ship
        (f"{r}/ship/1/events", ev("fault_applied", 2, 50, {"action": "kill", "index": 0})),
        (f"{r}/ship/1/guidance", m.encode(m.Guidance(V, 2, 50, 0.5, *[9.0] * 6, (9.0,) * 3, (9.0,) * 3,
                                                     *[9.0] * 4, (9.0,) * 3))),
        (f"{r}/ship/1/cmd", m.encode(m.Command(V, 2, 50, 0.5, (40.0, 0.0, 0.0)))),
        (f"{r}/events", ev("leader_lost", 2, 50)),  # a vessel's kind on the run's key
    ]


def _copy_with(src: Path, dst: Path, extra: list[tuple[str, bytes]], run: str) -> None:
    """`src` rewritten with `extra` messages added on their own channels (as a recorder that took
    every key under the run would have written them)."""
    reading = read_file(src)
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        sids, cids = {}, {}
        for rec in reading.records:
            if isinstance(rec, Schema) and rec.id not in sids:
                sids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in cids:
                cids[rec.id] = w.register_channel(rec.topic, rec.message_encoding, sids.get(rec.schema_id, 0))
        for rec in reading.records:
            if type(rec) is RawMessage and rec.channel_id in cids:
                w.add_message(cids[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
        prefix = f"fleet/{run}/"
        chans: dict[str, int] = {}
        for n, (key, data) in enumerate(extra * 3):
            topic = key[len(prefix):]
            ch = chans.get(topic)
            if ch is None:
                ch = chans[topic] = w.register_channel(topic, "json", 0)
            w.add_message(ch, 10**8 * (n + 1), data, 0, n)
        w.finish()


def _record(path: Path, sc, text: str, run: str, steps: int | None = None) -> None:
    from launch.inprocess import run_inprocess
    from launch.runinfo import run_metadata

    w = RunWriter.for_scenario(path, sc, text, run_metadata(sc, run, "inprocess", "lockstep"))
    run_inprocess(sc, run, lambda k, b, ns: w.write(k, b, ns, ns), steps=steps, progress=False)
    w.close()


_VOLATILE = {"messages", "misplaced_in_log", "undecodable_in_log"}


@pytest.mark.timeout(300)
def test_forgeries_in_a_file_change_no_reader(tmp_path):
    """Every kind of message on every key vessel 1 reaches (or would, under ship/1/**) is in the file,
    and the report, the figure and the replay are those of the clean file."""
    from rrd_read import temporal_rows

    from fleet.scenario_toml import load_scenario
    from launch.inprocess import fault_free_eta
    from logging_tools.figure import run_svg
    from logging_tools.replay import replay
    from logging_tools.report import summarize

    run = "forged"
    sc, text = load_scenario(paper_scenario(tmp_path, 5.0, name=run))
    clean, dirty = tmp_path / "clean" / "run.mcap", tmp_path / "dirty" / "run.mcap"
    clean.parent.mkdir()
    dirty.parent.mkdir()
    _record(clean, sc, text, run)
    _copy_with(clean, dirty, _forged(run, sc.steps), run)
    a, b = read_run(clean, quiet=True), read_run(dirty, quiet=True)
    assert len(b.topics) > len(a.topics)  # the forgeries are in the file
    assert [e.kind for e in b.events] == [e.kind for e in a.events]
    assert b.stats == a.stats and b.clock_steps == a.clock_steps and sorted(b.ships) == sorted(a.ships)
    # each forgery three times: vessel 1's four events, the run-key leader_lost, ship 2's guidance and command
    assert sum(b.misplaced.values()) == 3 * (4 + 1 + 1 + 1)
    sa, sb = summarize(a, fault_free_eta), summarize(b, fault_free_eta)
    assert {k: v for k, v in sb.items() if k not in _VOLATILE} == {k: v for k, v in sa.items() if k not in _VOLATILE}
    assert sb["completed"] is True and all(r["status"] == "ok" for r in sb["ships"])
    assert run_svg(b) == run_svg(a)
    ra, rb = tmp_path / "clean.rrd", tmp_path / "dirty.rrd"
    replay(clean, ra, quiet=True)
    replay(dirty, rb, quiet=True)
    assert temporal_rows(rb) == temporal_rows(ra)


@pytest.mark.timeout(120)
def test_a_forged_end_does_not_complete_an_interrupted_run(tmp_path):
    from fleet.scenario_toml import load_scenario
    from logging_tools.report import summarize

    run = "cut"
    sc, text = load_scenario(paper_scenario(tmp_path, 5.0, name=run))
    cut, dirty = tmp_path / "cut.mcap", tmp_path / "d" / "run.mcap"
    dirty.parent.mkdir()
    _record(cut, sc, text, run, steps=sc.steps // 2)
    r = f"fleet/{run}"
    end = m.encode(m.Event(V, sc.timing.duration, "run_ended", None, {"steps": sc.steps}, sc.steps))
    _copy_with(cut, dirty, [(f"{r}/ship/1/events", end)], run)
    s = summarize(read_run(dirty, quiet=True))
    assert s["completed"] is False and s["file_holds_every_step"] is False
    # the plant's own end on the run's key, with the file still missing steps: not complete either
    _copy_with(cut, dirty.with_name("b.mcap"), [(f"{r}/events", end)], run)
    s = summarize(read_run(dirty.with_name("b.mcap"), quiet=True))
    assert s["completed"] is False and s["steps"] == sc.steps // 2


PF = '\n[formation]\nstrategy = "path_following"\n'


def _record_pf(path: Path, run: str, tmp_path: Path, legacy: bool = False, cut: bool = True):
    """A short path-following run recorded by the in-process engine, `cut` at half its steps (an
    interrupted run, which a forged end would complete). `legacy`: as a recorder wrote it
    before the leader had its own events key: the leader's events on the run's events key, and no
    LEADER_EVENTS_META in the metadata."""
    from fleet import topics
    from fleet.scenario_toml import load_scenario
    from launch.inprocess import run_inprocess
    from launch.runinfo import run_metadata

    sc, text = load_scenario(paper_scenario(tmp_path, 2.0, PF, name=run))
    meta = run_metadata(sc, run, "inprocess", "lockstep")
    moved = {f"fleet/{run}/{topics.LEADER_EVENTS}": f"fleet/{run}/events"} if legacy else {}
    if legacy:
        del meta[topics.LEADER_EVENTS_META]
    w = RunWriter.for_scenario(path, sc, text, meta)
    run_inprocess(sc, run, lambda k, b, ns: w.write(moved.get(k, k), b, ns, ns), progress=False,
                  steps=sc.steps // 2 if cut else None)
    w.close()
    return sc


@pytest.mark.timeout(120)
def test_a_leader_with_valid_credentials_can_neither_end_the_run_nor_speak_for_it(tmp_path):
    """Path following, interrupted at half its steps: what the leader may put on its own events key (the
    run's kinds: run_ended, member_lost, a fault applied, the plant's counts; a vessel's kind) is
    counted and dropped, the report is the clean one (not complete); the leader's own events on the
    run's key of a new file are no events of the run either; a file written before the leader had its
    own key reads its leader events from the run's key, as written."""
    from launch.inprocess import fault_free_eta
    from logging_tools.report import summarize

    run = "lf"
    clean, dirty = tmp_path / "clean" / "run.mcap", tmp_path / "dirty" / "run.mcap"
    clean.parent.mkdir()
    dirty.parent.mkdir()
    sc = _record_pf(clean, run, tmp_path)
    r = f"fleet/{run}"
    ev = lambda kind, ship=None, detail="", step=sc.steps: m.encode(m.Event(V, 1.0, kind, ship, detail, step))  # noqa: E731
    forged = [(f"{r}/leader/events", ev("run_ended", None, {"steps": sc.steps})),
              (f"{r}/leader/events", ev("member_lost", 2, "", 50)),
              (f"{r}/leader/events", ev("fault_applied", 2, {"action": "kill", "index": 0}, 50)),
              (f"{r}/leader/events", ev(m.NODE_COUNTS, None, {"node": "plant", "published": {}})),
              (f"{r}/leader/events", ev("leader_lost", 2, "", 50)),
              (f"{r}/events", ev("leader_member_dropped", 2, "", 50)),  # the leader's kind, not on its key
              (f"{r}/events", ev(m.NODE_COUNTS, None, {"node": "leader", "published": {}}))]
    _copy_with(clean, dirty, forged, run)
    a, b = read_run(clean, quiet=True), read_run(dirty, quiet=True)
    own = [e for e in a.events if e.kind.startswith("leader_")]
    assert own and a.misplaced == {}  # the leader's own events are read, from its key
    assert [(e.kind, e.ship, e.step) for e in b.events] == [(e.kind, e.ship, e.step) for e in a.events]
    assert b.misplaced == {f"{r}/leader/events": 3 * 5, f"{r}/events": 3 * 2}  # each forgery three times
    sa, sb = summarize(a, fault_free_eta), summarize(b, fault_free_eta)
    assert {k: v for k, v in sb.items() if k not in _VOLATILE} == {k: v for k, v in sa.items() if k not in _VOLATILE}
    assert sa["completed"] is False and sb["completed"] is False and not sb.get("faults_applied")
    # a file of before: the same run, the leader's events on the run's key, read as they were written
    old = tmp_path / "old" / "run.mcap"
    old.parent.mkdir()
    _record_pf(old, run, tmp_path, legacy=True)
    c = read_run(old, quiet=True)
    assert f"{r}/leader/events" not in c.topics and c.misplaced == {}
    assert Counter((e.kind, e.ship, e.step) for e in c.events) == Counter((e.kind, e.ship, e.step) for e in a.events)
    sc_ = summarize(c, fault_free_eta)
    assert {k: v for k, v in sc_.items() if k not in _VOLATILE} == {k: v for k, v in sa.items() if k not in _VOLATILE}


def test_each_vessel_is_granted_exactly_its_four_keys():
    from launch.security import acl_config, run_roles

    acl = acl_config("r", run_roles([[1], [2, 3]]))
    puts = {p["id"].rsplit("-pub", 1)[0]: p["key_exprs"] for p in acl["rules"]
            if p["messages"] == ["put"] and p["permission"] == "allow"}
    assert sorted(puts["vessel-1"]) == sorted(f"fleet/r/ship/1/{k}" for k in ("cmd", "guidance", "feedback", "events"))
    assert sorted(puts["vessel-2-3"]) == sorted(f"fleet/r/ship/{i}/{k}" for i in (2, 3)
                                                for k in ("cmd", "guidance", "feedback", "events"))
    assert not any("*" in k for u, keys in puts.items() if u.startswith("vessel") for k in keys)


def _client(hub: str, creds: Path) -> zenoh.Session:
    c = make_config("client", connect=[hub])
    configure_node(c, load_credentials(creds))
    return zenoh.open(c)


def _run_beside_rogue(scen: str, out: Path, run: str,
                      rogue_loop: Callable[[zenoh.Session, threading.Event], None]) -> tuple[int, str, str]:
    """`fleet run` of the scenario (authenticated) and, once vessel 1's credentials exist, a rogue
    session holding them: `rogue_loop(rogue, stop)` runs on a thread until the run ends. Returns the
    run's exit code, stdout and stderr."""
    hub = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen([sys.executable, "-m", "launch.cli", "run", scen, "--out", str(out), "--quiet",
                          "--listen", hub, "--run-name", run], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    stop = threading.Event()
    rogue = None
    try:
        deadline = time.monotonic() + 60
        creds: list[Path] = []
        while not creds:
            assert time.monotonic() < deadline and p.poll() is None, "no credentials appeared"
            creds = list(out.glob("*/.auth/vessel-1.json")) if out.exists() else []
            time.sleep(0.05)
        while rogue is None:  # the file is written before the hub opens: retry until the hub takes it
            assert time.monotonic() < deadline and p.poll() is None, "the hub never admitted vessel 1's credentials"
            try:
                rogue = _client(hub, creds[0])
            except Exception:  # not up yet, or the file half written: try again
                time.sleep(0.05)
        t = threading.Thread(target=rogue_loop, args=(rogue, stop), daemon=True)
        t.start()
        stdout, stderr = p.communicate(timeout=240)
        stop.set()
        t.join(5)
    finally:
        stop.set()
        if rogue is not None:
            rogue.close()
        if p.poll() is None:
            p.kill()
            p.wait()
    return p.returncode, stdout, stderr


@pytest.mark.timeout(300)
def test_vessel_1s_credentials_neither_forge_the_record_nor_flood_the_fleet(tmp_path):
    """A rogue with vessel 1's credentials sprays every forgery and floods ship 1's guidance and
    events as fast as it can while a real authenticated run goes: the run is complete, its report
    is the clean one, ships 2 and 3 are byte for byte the in-process engine's, and what the flood
    got into the file is what the recorder's budget lets through."""
    run = "insider"
    scen = paper_scenario(tmp_path, 3.0, name=run)
    out = tmp_path / "runs"
    sent = {"n": 0}
    forged = _forged(run, 300)
    cmd_key = f"fleet/{run}/ship/1/cmd"

    def spray(rogue: zenoh.Session, stop: threading.Event) -> None:
        pubs = {k: rogue.declare_publisher(k, congestion_control=BLOCK) for k, _ in forged}
        flood = [(pubs[f"fleet/{run}/ship/1/guidance"], forged[11][1]),
                 (pubs[f"fleet/{run}/ship/1/events"], forged[7][1])]
        pubs[cmd_key].put(dict(forged)[cmd_key])  # once: a stream of them would spend ship 1's budget
        while not stop.is_set():
            for k, data in forged:
                if k != cmd_key:
                    pubs[k].put(data)
            for _ in range(50):
                for pub, data in flood:
                    pub.put(data)
                    sent["n"] += 1
            # the rogue shares the machine's two cores with the run: its flood is bounded here so that
            # the test tells what the hub and the readers believe, not how a saturated host copes
            # (bench/bench_flood.py measures that)
            time.sleep(0.005)

    code, stdout, stderr = _run_beside_rogue(scen, out, run, spray)
    assert code == 0, f"{stdout}\n{stderr}"
    d = run_dir(out)
    s = summary(d)
    assert s["completed"] and s["file_holds_every_step"] and all(r["status"] == "ok" for r in s["ships"])
    assert not s.get("faults_applied")
    assert all(999.0 not in v.values() for v in [s.get("timing", {}).get("latency_ms", {})])  # no forged stats
    from fleet.scenario_toml import load_scenario

    sc, _ = load_scenario(scen)
    clean = inprocess_bytes(sc, run)
    got = assert_same_bytes(d / "run.mcap", clean, run, [2, 3])
    assert_same_bytes(d / "run.mcap", clean, run, [1], kinds=("state", "cmd"))  # its guidance is flooded
    # the flood spent ship 1's own budget of one guidance per step (and a burst): that much of it was
    # recorded, and what is read back as ship 1's guidance is its own (the flood is about ship 2)
    from fleet.topics import KEY_BURST

    assert len(got[f"fleet/{run}/ship/1/guidance"]) <= sc.steps + 1 + KEY_BURST
    g1 = read_run(d / "run.mcap", quiet=True).ships[1].guidance
    assert set(g1["step"].tolist()) <= set(range(sc.steps + 1))
    # only the run's exact keys were recorded: nothing under ship/1/ but its four keys and its state
    ship1 = {k for k in got if k.startswith(f"fleet/{run}/ship/1/")}
    assert ship1 <= {f"fleet/{run}/ship/1/{k}" for k in ("state", "cmd", "guidance", "events")}, ship1
    assert sent["n"] > 0


@pytest.mark.timeout(300)
def test_a_member_flooding_its_own_command_key_costs_the_others_no_deadline(tmp_path):
    """A rogue with vessel 1's credentials floods ship 1's command key for the whole run, while the
    honest vessel 1 answers too. The flood spends ship 1's budget of one command a step: ship 1 is
    stale wherever its key overran, and the plant does not wait for it there. The run has a 20 s
    deadline, so a step that waited on ship 1 would cost 20 s (the test's timeout is the witness):
    every stale step of ship 1 is one it was not waited for, ships 2 and 3 are never stale and are
    byte for byte the in-process engine's."""
    run = "cmdflood"
    scen = paper_scenario(tmp_path, 2.0, name=run)
    text = Path(scen).read_text()
    Path(scen).write_text(text.replace('mode = "lockstep"', 'mode = "lockstep"\ndeadline_ms = 20000.0'))
    out = tmp_path / "runs"
    sent = {"n": 0}
    junk = m.encode(m.Command(V, 1, 10**6, 0.0, (0.0, 0.0, 0.0)))  # a step never published: refused

    def flood(rogue: zenoh.Session, stop: threading.Event) -> None:
        pub = rogue.declare_publisher(f"fleet/{run}/ship/1/cmd", congestion_control=BLOCK)
        while not stop.is_set():
            for _ in range(KEY_BURST + 50):  # more than the budget holds, at every burst
                pub.put(junk)
            sent["n"] += KEY_BURST + 50
            time.sleep(0.002)  # bounded, so that the test tells the plant's rule, not the host's CPU

    code, stdout, stderr = _run_beside_rogue(scen, out, run, flood)
    assert code == 0, f"{stdout}\n{stderr}"
    d = run_dir(out)
    s = summary(d)
    assert s["completed"] and s["file_holds_every_step"]
    plant = s["plant"]
    flooded = plant.get("flooded_steps", {})
    assert set(flooded) == {"1"} and flooded["1"] > 0, (flooded, plant["stale_commands"], plant["bad_messages"], sent)
    assert plant["stale_commands"] == flooded["1"], plant  # no step waited for ship 1's deadline
    assert plant["bad_messages"]["rate_limited"] > 0
    stale_ships = {e.ship for e in read_run(d / "run.mcap", quiet=True).events if e.kind == "stale"}
    assert stale_ships == {1}, stale_ships
    from fleet.scenario_toml import load_scenario

    sc, _ = load_scenario(scen)
    assert_same_bytes(d / "run.mcap", inprocess_bytes(sc, run), run, [2, 3])
    assert sent["n"] > 0


@pytest.mark.timeout(60)
def test_the_hub_gives_the_leader_and_a_vessel_exactly_their_keys_and_drops_oversized_puts(tmp_path):
    """A real authenticated hub (the run's ACL and size limits): with the leader's credentials, a put
    on the run's events key (a forged run_ended), on a vessel's keys or on the plant's reaches no one;
    on its own two keys it does. With vessel 1's, a guidance one byte over its kind's largest payload
    is dropped at the hub, one of exactly that size passes."""
    from launch.security import generate, run_roles
    from launch.zsession import open_hub

    run = "grants"
    r = f"fleet/{run}"
    auth = generate(tmp_path / "auth", run, run_roles([[1], [2]], leader=True))
    hub_at = f"tcp/127.0.0.1:{free_port()}"
    hub = open_hub(hub_at, auth=auth)
    got: dict[str, list[int]] = {}
    lock = threading.Lock()

    def hear(s: zenoh.Sample) -> None:
        with lock:
            got.setdefault(str(s.key_expr), []).append(len(s.payload.to_bytes()))

    sub = hub.declare_subscriber(f"{r}/**", hear)
    leader = _client(hub_at, auth.credentials["leader"])
    vessel = _client(hub_at, auth.credentials["vessel-1"])
    end = m.encode(m.Event(V, 1.0, "run_ended", None, {"steps": 10}, 10))
    limit = m.max_payload("guidance")
    try:
        deadline = time.monotonic() + 30  # both have heard of the hub's subscriber: a probe each arrives
        while not ({f"{r}/leader", f"{r}/ship/1/cmd"} <= set(got)):
            assert time.monotonic() < deadline, "the hub never heard both sessions"
            leader.put(f"{r}/leader", b"probe")
            vessel.put(f"{r}/ship/1/cmd", b"probe")
            time.sleep(0.05)
        denied = [f"{r}/events", f"{r}/clock", f"{r}/stats", f"{r}/ship/1/state", f"{r}/ship/1/cmd",
                  f"{r}/ship/2/feedback", f"{r}/ship/1/events", f"{r}/leader/x", f"{r}/scenario",
                  "fleet/other/events"]
        for key in denied:
            leader.put(key, end)
        vessel.put(f"{r}/ship/1/guidance", b" " * (limit + 1))
        vessel.put(f"{r}/ship/1/guidance", b" " * limit)
        leader.put(f"{r}/leader/events", end)  # its own key: passes the hub (the readers refuse the kind)
        vessel.put(f"{r}/ship/1/events", b"last")  # after everything above on each link: all of it is in
        while not ({f"{r}/leader/events", f"{r}/ship/1/events"} <= set(got)):
            assert time.monotonic() < deadline, "the last puts never arrived"
            time.sleep(0.02)
    finally:
        sub.undeclare()
        for s in (leader, vessel, hub):
            s.close()
    # (vessel 1's own probes are on two of these keys: the leader's forgery is the one of its size)
    assert not [k for k in denied if len(end) in got.get(k, [])], {k: got.get(k) for k in denied}
    assert got[f"{r}/ship/1/guidance"] == [limit]
    assert got[f"{r}/leader/events"] == [len(end)]


def test_the_leader_is_granted_exactly_its_two_keys():
    from launch.security import acl_config, run_roles

    acl = acl_config("r", run_roles([[1], [2, 3]], leader=True))
    puts = [k for p in acl["rules"] if p["id"].startswith("leader-") and "put" in p["messages"]
            and "ingress" in p["flows"] and p["permission"] == "allow" for k in p["key_exprs"]]
    assert sorted(puts) == ["fleet/r/leader", "fleet/r/leader/events"]
