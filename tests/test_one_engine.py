"""One engine: the distributed lockstep fleet (real processes, real Zenoh) and the in-process engine
(the same step machines on an in-memory bus) give the same run, to the last byte of every state,
command, guidance, leader and feedback message, and the same events by kind, ship and step, for
every fault kind under both strategies; and `fleet run --engine inprocess` runs every shipped
fault scenario."""

from __future__ import annotations

import collections
import json
import os
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest
from fleetrun import PAPER, ROOT, fleet, inprocess_bytes, paper_scenario, run_dir, summary

from fleet.faults import fault_step, lease_steps
from fleet.leader_machine import REJOIN_STEPS
from fleet.messages import NODE_COUNTS, Leader
from fleet.scenario_toml import load_scenario, parse_scenario
from logging_tools.mcap_io import raw_messages, read_run

PF = '\n[formation]\nstrategy = "path_following"\n'
PLANT_SIDE = '''
[[faults]]
kind = "command_loss"
ship = 1
t = 0.5
duration = 2.0
probability = 0.3
seed = 4

[[faults]]
kind = "command_delay"
ship = 2
t = 1.5
duration = 1.0
delay_ms = 50.0

[[faults]]
kind = "thrust_limit"
ship = 2
t = 2.5
limit = [1.0, 1.0, 0.5]

[[faults]]
kind = "disturbance"
t = 2.8
magnitude = 2.0
from_deg = 45.0
'''
MEMBER_RESTART = '''
[[faults]]
kind = "kill"
ship = 3
t = 1.0

[[faults]]
kind = "restart"
ship = 3
t = 2.0
'''
PROCESS = MEMBER_RESTART + '''
[[faults]]
kind = "freeze"
ship = 1
t = 1.2
duration = 1.5
'''
COORDINATION = '''
[[faults]]
kind = "kill"
ship = 3
t = 1.0

[[faults]]
kind = "leader_loss"
ship = 2
t = 0.5
duration = 2.0
probability = 0.4
seed = 5

[[faults]]
kind = "leader_delay"
ship = 1
t = 2.5
duration = 1.0
delay_ms = 30.0

[[faults]]
kind = "feedback_loss"
ship = 2
t = 1.5
duration = 1.0
probability = 0.5
seed = 6

[[faults]]
kind = "feedback_delay"
ship = 1
t = 0.2
duration = 1.0
delay_ms = 40.0
'''
MEMBER_FREEZE = '\n[[faults]]\nkind = "freeze"\nship = 1\nt = 1.2\nduration = 1.5\n'
LEADER_RESTART = '''
[[faults]]
kind = "kill"
target = "leader"
t = 0.8

[[faults]]
kind = "restart"
target = "leader"
t = 1.5
'''
LEADER_FREEZE = '\n[[faults]]\nkind = "freeze"\ntarget = "leader"\nt = 0.6\nduration = 1.0\n'
RECORDER_KILL = '\n[[faults]]\nkind = "recorder_kill"\nt = 3.0\n'
# A lockstep fleet is deterministic while every answer beats its deadline: a long one keeps a loaded
# machine's stall from passing for a stale member (the lease then lapses during the freeze's own step)
PATIENT = PAPER.replace('mode = "lockstep"', 'mode = "lockstep"\ndeadline_ms = 5000.0')

# (name, strategy and faults): every fault kind, under both strategies where it applies. A path-
# following fleet's kill of a member, and every coordination-link fault; the kill, restart and freeze
# of a vessel and every plant-side fault under trajectory tracking; under path following a member's
# restart and freeze, and the leader's own kill with restart, and freeze (each lands on the step
# fleet.faults.landings gives it, docs/faults.md).
TABLE = [
    ("tt", PROCESS + PLANT_SIDE),
    ("pf", PF + COORDINATION + PLANT_SIDE),
    ("rk", RECORDER_KILL),
    ("pfr", PF + MEMBER_RESTART),
    ("pff", PF + MEMBER_FREEZE),
    ("lr", PF + LEADER_RESTART),
    ("lf", PF + LEADER_FREEZE),
]
COMPARED = ("state", "cmd", "guidance", "feedback")


def events_by_kind_ship_step(msgs: dict[str, list[bytes]], run: str) -> collections.Counter:
    out: collections.Counter = collections.Counter()
    for key, payloads in msgs.items():
        if key.startswith(f"fleet/{run}/") and key.endswith("/events"):  # the run's, the leader's, a vessel's
            for b in payloads:
                e = json.loads(b)
                if e["kind"] != NODE_COUNTS:  # what each process counted as it left: processes only
                    out[(e["kind"], e["ship"], e["step"])] += 1
    return out


def counts_by_node(msgs: dict[str, list[bytes]], run: str) -> dict[str, dict]:
    """Each node's node_counts event detail, by node."""
    out = {}
    for key, payloads in msgs.items():
        if key.startswith(f"fleet/{run}/") and key.endswith("/events"):  # the run's, the leader's, a vessel's
            for b in payloads:
                e = json.loads(b)
                if e["kind"] == NODE_COUNTS:
                    out[e["detail"]["node"]] = e["detail"]
    return out


@pytest.mark.timeout(900)
@pytest.mark.parametrize(("name", "faults"), TABLE, ids=[r[0] for r in TABLE])
def test_distributed_lockstep_equals_inprocess_in_every_byte_for_every_fault(tmp_path, name, faults):
    f = paper_scenario(tmp_path, 4.0, faults, name=name, base=PATIENT)
    sc = parse_scenario(open(f).read())
    fleet("run", f, "--out", str(tmp_path / "runs"), "--quiet", "--run-name", name)
    got = raw_messages(run_dir(tmp_path / "runs") / "run.mcap")
    sent = inprocess_bytes(sc, name)
    keys = [f"fleet/{name}/ship/{s}/{k}" for s in sc.ship_ids for k in COMPARED]
    keys += [f"fleet/{name}/leader"] if sc.path_following else []
    if name == "rk":
        # the recording ends where the recorder was killed (its last chunk lost with it): what it
        # holds is the in-process run's, message for message, up to that step
        cut = fault_step(3.0, sc.timing.dt)
        for key in keys:
            if key.endswith(("feedback", "leader")):
                continue
            n = len(got[key])
            assert 0 < n <= cut + 1 and got[key] == sent[key][:n], key
        return
    for key in keys:
        assert got.get(key) == sent.get(key), key
    assert events_by_kind_ship_step(got, name) == events_by_kind_ship_step(sent, name)
    # each node's counts: the same fields, and the plant's and the leader's the same counts of what
    # both engines send alike (the states, the leader's broadcasts, the link faults, the refusals;
    # not under a freeze, whose thawed process may send the plant answers its in-process twin lost)
    dist, inproc = counts_by_node(got, name), counts_by_node(sent, name)
    for node in ("plant", "leader") if sc.path_following else ("plant",):
        assert set(dist[node]) == set(inproc[node]), node
        for field in () if '"freeze"' in faults else ("bad", "dropped_by_fault", "delayed_by_fault",
                                                         "feedback_links"):
            assert dist[node].get(field) == inproc[node].get(field), (node, field)
        for key in [k for k in keys if k.endswith("/state")] + [f"fleet/{name}/leader"]:
            assert dist[node]["published"].get(key) == inproc[node]["published"].get(key), (node, key)
    vessels = [n for n in inproc if n.startswith("vessel-")]
    assert vessels and all(set(inproc[n]) == set(next(d for v, d in dist.items() if v.startswith("vessel-")))
                           for n in vessels)
    ev = events_by_kind_ship_step(sent, name)
    if name in ("pfr", "pff"):  # the leader took the member's loss and return at the plant's steps
        lost, back = (fault_step(1.0, sc.timing.dt), fault_step(2.0, sc.timing.dt)) if name == "pfr" else \
            (fault_step(1.2, sc.timing.dt) + lease_steps(sc.timing.deadline_ms) - 1, fault_step(2.7, sc.timing.dt))
        ship = 3 if name == "pfr" else 1
        assert ev[("member_lost", ship, lost)] == ev[("member_rejoined", ship, back)] == 1
        assert ev[("leader_member_dropped", ship, lost)] == ev[("leader_member_included", ship, back)] == 1
        after = [msgspec.json.decode(b, type=Leader) for b in got[f"fleet/{name}/leader"]]
        assert ship not in next(lm for lm in after if lm.step == lost + 1).members
        assert ship in next(lm for lm in after if lm.step == back + 1).members
    if name in ("lr", "lf"):  # every vessel fell back at the leader's loss; it came back rebuilt
        gone = fault_step(0.8 if name == "lr" else 0.6, sc.timing.dt)
        back = fault_step(1.5 if name == "lr" else 1.6, sc.timing.dt)
        steps = [msgspec.json.decode(b, type=Leader).step for b in got[f"fleet/{name}/leader"]]
        assert steps == [*range(gone + 1), *range(back + REJOIN_STEPS, sc.steps + 1)]
        assert ev[("leader_rebuilt", None, back + REJOIN_STEPS)] == 1 and back + REJOIN_STEPS < sc.steps
        assert sum(1 for k in ev if k[0] == "leader_lost") == len(sc.ship_ids)
        assert sum(1 for k in ev if k[0] == "leader_back" and k[2] == back + REJOIN_STEPS) == len(sc.ship_ids)
    if name == "tt":  # the faults did act: the freeze lapsed on its step, the restart came back
        frozen, lease = fault_step(1.2, sc.timing.dt), lease_steps(sc.timing.deadline_ms)
        assert ev[("member_lost", 1, frozen + lease - 1)] == 1
        assert ev[("member_rejoined", 1, fault_step(2.7, sc.timing.dt))] == 1
        assert ev[("member_lost", 3, 100)] == 1 and ev[("member_rejoined", 3, 200)] == 1
        assert sum(1 for k in ev if k[0] == "stale") == lease - 1


SHIPPED_FAULTS = sorted(p.name for p in (ROOT / "scenarios").glob("*.toml")
                        if load_scenario(str(p))[0].faults)


def shipped_run_duration(sc) -> float:
    """Until 2 s past the scenario's last fault: every fault lands and acts."""
    return min(sc.timing.duration, max(f.t + getattr(f, "duration", 0.0) for f in sc.faults) + 2.0)


@pytest.fixture(scope="module")
def shipped_runs(request, tmp_path_factory) -> dict[str, Path]:
    """`fleet run --engine inprocess` of each shipped fault scenario the selected tests check, one
    process per core at a time (each run its own process and folder, as a user runs it)."""
    names = sorted({item.callspec.params["name"] for item in request.session.items
                    if item.module is request.module and item.originalname == "test_fleet_run_inprocess_runs_"
                    "every_shipped_fault_scenario"})
    out, pending, running = tmp_path_factory.mktemp("shipped"), list(names), {}
    while pending or running:
        while pending and len(running) < (os.cpu_count() or 1):
            name = pending.pop(0)
            sc, _ = load_scenario(str(ROOT / "scenarios" / name))
            running[name] = subprocess.Popen(
                [sys.executable, "-m", "launch.cli", "run", str(ROOT / "scenarios" / name), "--engine", "inprocess",
                 "--duration", str(shipped_run_duration(sc)), "--out", str(out / name), "--quiet"],
                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        name = next(iter(running))
        _, err = running[name].communicate(timeout=600)
        assert running.pop(name).returncode == 0, (name, err)
    return {name: run_dir(out / name) for name in names}


@pytest.mark.timeout(1800)
@pytest.mark.parametrize("name", SHIPPED_FAULTS)
def test_fleet_run_inprocess_runs_every_shipped_fault_scenario(shipped_runs, name):
    sc, _ = load_scenario(str(ROOT / "scenarios" / name))
    duration = shipped_run_duration(sc)
    d = shipped_runs[name]
    s = summary(d)
    data = read_run(d / "run.mcap")
    assert s["completed"] and s["steps"] == round(duration / sc.timing.dt)
    applied = [e for e in data.events if e.kind == "fault_applied"]
    announced = [e for e in data.events if e.kind == "fault"]
    # every fault of the scenario announced once at its step; each process fault carried out there
    assert sorted((e.detail["index"] if "index" in e.detail else -1, e.step) for e in announced if
                  isinstance(e.detail, dict) and "index" in e.detail) == \
        sorted((e.detail["index"], e.step) for e in applied)
    for e in applied:
        assert e.step == fault_step(e.detail["t"], sc.timing.dt)
    for e in data.events:
        if e.kind == "member_lost":
            f = next(f for f in sc.faults if getattr(f, "ship", None) == e.ship and f.__struct_config__.tag
                     in ("kill", "freeze"))
            assert e.step >= fault_step(f.t, sc.timing.dt)


@pytest.mark.timeout(300)
def test_fleet_report_on_an_inprocess_run_shows_each_nodes_counts(tmp_path):
    # a path-following fleet whose ship 3 is killed at 1 s: its process says no counts, the others
    # say theirs as they leave, and the report reads them back as it does a distributed run's
    kill = '\n[[faults]]\nkind = "kill"\nship = 3\nt = 1.0\n'
    f = paper_scenario(tmp_path, 2.0, PF + kill, name="nc")
    sc = parse_scenario(open(f).read())
    fleet("run", f, "--engine", "inprocess", "--out", str(tmp_path / "runs"), "--quiet", "--run-name", "nc")
    d = run_dir(tmp_path / "runs")
    from launch.runinfo import node_counts

    counts = node_counts(d)
    assert sorted(counts) == ["leader", "plant", "vessel-1-2"]  # the unfaulted ships share one machine
    n = sc.steps + 1  # states 0..N
    for s in (1, 2, 3):
        assert counts["plant"]["published"][f"fleet/nc/ship/{s}/state"] == n
    for s in (1, 2):
        for topic in ("cmd", "guidance", "feedback"):
            assert counts["vessel-1-2"]["published"][f"fleet/nc/ship/{s}/{topic}"] == n, topic
    assert not any("ship/3" in k for k in counts["vessel-1-2"]["published"])
    assert counts["leader"]["published"]["fleet/nc/leader"] == n  # leader(0..N)
    assert counts["vessel-1-2"]["bad"] == 0 and not any(counts["plant"]["bad"].values())
    rep = fleet("report", str(d / "run.mcap"), "--json")
    s = json.loads(rep.stdout)
    assert s["vessel_bad_messages"] == {} and s["lost_from_vessels"] == {}
    text = fleet("report", str(d / "run.mcap")).stdout
    assert "messages lost between the vessels and the recorder: none" in text
