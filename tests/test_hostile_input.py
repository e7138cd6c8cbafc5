"""Hostile input: malformed, oversized, nested, wrong-typed, non-finite, forged and out-of-place
messages on every key of a real run are counted and dropped, never a crash and never obeyed; bad
files and names get one line naming the rule; runs never write over an earlier run; signals at any
moment stop the whole fleet."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest
from fleetrun import (
    ROOT,
    children,
    fleet,
    gone,
    inprocess_bytes,
    paper_scenario,
    publish_once_under_way,
    run_dir,
    run_with_side_session,
    wait_for_progress,
)

from fleet import messages as m
from fleet.model import CYBERSHIP_II, command_bound
from fleet.scenario import ScenarioError
from fleet.scenario_toml import load_scenario, parse_scenario
from fleet.validation import MAX_SHIPS, first_duplicate_slot
from plant.core import PlantCore

KINDS = tuple(m.MESSAGE_TYPES)


def nested(depth: int) -> bytes:
    return b"[" * depth + b"]" * depth


def deep_object(depth: int) -> bytes:
    return b'{"a":' * depth + b"1" + b"}" * depth


def valid(kind: str) -> bytes:
    """One valid message of each kind, as a node would send it."""
    msgs = {
        "state": m.ShipState(1, 1, 0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        "cmd": m.Command(1, 1, 0, 0.0, (1.0, 0.0, 0.0)),
        "guidance": m.Guidance(1, 1, 0, 0.0, *([0.0] * 6), (0.0,) * 3, (0.0,) * 3, 0.0, 0.0, 0.0, 0.0, (0.0,) * 3),
        "clock": m.Clock(1, 0, 0.0, "lockstep"),
        "events": m.Event(1, 0.0, "note", None, {"a": {"b": [1, 2]}}),
        "stats": m.StepStats(1, 0, 0.0, False, [], [], [], []),
        "leader": m.Leader(1, 0, 0.0, 0.0, 0.25, 0.0, 0.25, 0.0, [1, 2, 3]),
        "feedback": m.Feedback(1, 1, 0, 0.0, 0.0, 0.0, 0.0, 0.25, (0.0, 0.0)),
    }
    return m.encode(msgs[kind])


def hostile_payloads(kind: str) -> dict[str, bytes]:
    """Payloads a hostile participant would craft for a channel of this kind, by the reason the
    decoder must give."""
    good = json.loads(valid(kind))
    out = {
        "undecodable": b"\xff\xfe garbage",
        "oversized": b" " * (m.max_payload(kind) + 1),
    }
    first_field = next(iter(good))
    out["wrong_schema"] = json.dumps({**good, first_field: "a string"}).encode()
    out["non_finite"] = valid(kind).replace(b'"t":0.0', b'"t":1e999') if b'"t":0.0' in valid(kind) else None
    # nesting, at every field: deep arrays and deep objects
    for name in good:
        for depth in (100, 1000, 5000):
            for body in (nested(depth), deep_object(depth)):
                field = b'"%s":' % name.encode()
                data = json.dumps({**good, name: 0}, separators=(",", ":")).encode().replace(field + b"0", field + body)
                assert body in data
                if len(data) <= m.max_payload(kind):
                    out[f"nested {name} {depth} {body[:1].decode()}"] = data
    return {k: v for k, v in out.items() if v is not None}


@pytest.mark.timeout(60)
@pytest.mark.parametrize("kind", KINDS)
def test_every_hostile_payload_of_every_kind_raises_bad_message_and_nothing_else(kind):
    assert m.decode(kind, valid(kind)) is not None
    for what, data in hostile_payloads(kind).items():
        with pytest.raises(m.BadMessage) as info:
            m.decode(kind, data)
        assert info.value.reason in m.BAD_REASONS, what
        if what in m.BAD_REASONS:
            assert info.value.reason == what, (what, info.value.reason)
        got, bad = m.decode_all(kind, [valid(kind), data, valid(kind)])
        assert bad == 1 and len(got) == 2, what


@pytest.mark.timeout(30)
def test_an_event_detail_nested_past_the_limit_is_too_deep_and_one_at_the_limit_decodes():
    def event(detail: object) -> bytes:
        return msgspec.json.encode({"version": 1, "t": 0.0, "kind": "x", "ship": None, "detail": detail})

    at_limit: object = 1
    for _ in range(m.MAX_DETAIL_DEPTH):
        at_limit = {"k": at_limit}
    assert m.decode("events", event(at_limit)).detail == at_limit
    with pytest.raises(m.BadMessage) as info:
        m.decode("events", event({"k": at_limit}))
    assert info.value.reason == "too_deep"


@pytest.mark.timeout(30)
def test_the_command_bound_is_the_hulls_100_g_and_far_above_what_the_law_asks(paper_run):
    """|X| <= 100 g (m - X_udot), |Y| <= 100 g (m - Y_vdot), |N| <= 100 g (Iz - N_rdot) / (L/2), from the
    published Cybership II coefficients written out here; the case study's largest command is far below."""
    g100 = 100 * 9.81
    expected = (g100 * (23.8 + 2.0), g100 * (23.8 + 10.0), g100 * (1.76 + 1.0) / (1.255 / 2))
    assert command_bound(CYBERSHIP_II) == pytest.approx(expected, rel=1e-12)
    _, res, _, _ = paper_run
    assert (abs(res.tau).max(axis=(0, 1)) < 0.1 * abs(__import__("numpy").array(expected))).all()
    core = PlantCore(paper_run[0])
    assert core.plausible(expected) and not core.plausible((expected[0] * 1.0001, 0.0, 0.0))
    assert not core.plausible((0.0, 0.0, -1e6))


# -- names, sizes, files -----------------------------------------------------------------------

PAPER = (ROOT / "scenarios" / "paper.toml").read_text()


@pytest.mark.timeout(30)
@pytest.mark.parametrize("name,rule", [
    ("../../etc/x", "may hold only"), ("st*r", "may hold only"), ("a/b", "may hold only"), ("", "1 to 64"),
    ("x" * 65, "1 to 64"), ("a..b", "'..'"), (".hidden", "start with"), ("tab\there", "may hold only"),
    ("key$expr", "may hold only"), ("sp ace", "may hold only"),
])
def test_a_scenario_name_that_could_leave_its_directory_or_its_keys_is_refused(name, rule):
    text = PAPER.replace('name = "paper"', f"name = {json.dumps(name)}")
    with pytest.raises(ScenarioError) as info:
        parse_scenario(text, "x.toml")
    assert "$.name" in str(info.value) and rule in str(info.value)


@pytest.mark.timeout(60)
def test_a_run_name_breaking_the_rule_is_one_line_and_no_directory(tmp_path):
    for bad in ("../escape", "st*r", "a..b"):
        p = fleet("run", "--engine", "inprocess", "--duration", "0.1", "--out", str(tmp_path / "runs"),
                  "--run-name", bad, "--quiet", check=False)
        assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
        assert p.stderr.strip().count("\n") == 0 and "--run-name" in p.stderr
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())
    assert not (tmp_path / "escape").exists()


def fleet_of(n: int, per_row: int = 100) -> str:
    head = PAPER[:PAPER.index("[[ships]]")]
    ships = "".join(f"[[ships]]\nid = {i}\nslot = [{-2.0 * (i // per_row)}, {2.0 * (i % per_row)}]\n"
                    f"eta0 = [0.0, {2.0 * i}, 0.0]\n\n" for i in range(n))
    return head + ships


@pytest.mark.timeout(60)
def test_a_fleet_beyond_the_cap_is_refused_at_once_and_slots_are_checked_in_linear_time():
    t0 = time.perf_counter()
    with pytest.raises(ScenarioError) as info:
        parse_scenario(fleet_of(MAX_SHIPS + 1), "big.toml")
    assert "$.ships" in str(info.value) and str(MAX_SHIPS) in str(info.value)
    sc = parse_scenario(fleet_of(MAX_SHIPS), "cap.toml")
    assert len(sc.ships) == MAX_SHIPS
    # the duplicate finder against the brute-force rule, on slots that are near one another
    import random

    rng = random.Random(3)
    for _ in range(200):
        slots = [(rng.choice([0.0, 1e-9, 2e-9, 1.0]) + rng.choice([0.0, 5e-10]), rng.choice([0.0, 3e-9, 7.0]))
                 for _ in range(rng.randint(2, 6))]
        brute = next(((i, j) for i in range(len(slots)) for j in range(i)
                      if abs(slots[i][0] - slots[j][0]) <= 1e-9 and abs(slots[i][1] - slots[j][1]) <= 1e-9), None)
        assert (first_duplicate_slot(slots) is None) == (brute is None), slots
        if brute is not None:
            assert first_duplicate_slot(slots)[0] == brute[0]
    assert time.perf_counter() - t0 < 50  # the cap itself is what bounds the time; no timing is measured here


@pytest.mark.timeout(30)
def test_a_scenario_that_is_not_utf8_names_the_file_the_byte_and_the_line(tmp_path):
    f = tmp_path / "latin1.toml"
    f.write_bytes(PAPER.encode().replace(b"# ", b"# \x83 ", 1))
    with pytest.raises(ScenarioError) as info:
        load_scenario(f)
    text = str(info.value)
    assert str(f) in text and "0x83" in text and "UTF-8" in text and "line 1" in text
    p = fleet("run", str(f), "--engine", "inprocess", "--out", str(tmp_path / "runs"), check=False)
    assert p.returncode == 4 and "Traceback" not in p.stderr and "0x83" in p.stderr


# -- runs never overwrite runs -----------------------------------------------------------------

@pytest.mark.timeout(180)
def test_a_relative_out_from_another_directory_lands_there_and_touches_no_earlier_run(tmp_path):
    """`fleet run` from a directory that is not the checkout, with the default relative --out: the
    run lands under that directory; an earlier run of the same name elsewhere is untouched."""
    f = paper_scenario(tmp_path, 1.0, name="reloc")
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    decoy = ROOT / "runs" / "reloc-run"
    created = not decoy.exists()
    decoy.mkdir(parents=True, exist_ok=True)
    (decoy / "run.mcap").write_bytes(b"an earlier run")
    try:
        for _ in range(2):  # the same run name twice: the second picks a new name and says so
            p = subprocess.run([sys.executable, "-m", "launch.cli", "run", f, "--quiet", "--run-name", "reloc-run"],
                               cwd=elsewhere, capture_output=True, text=True, timeout=150)
            assert p.returncode == 0, p.stdout + p.stderr
        assert (decoy / "run.mcap").read_bytes() == b"an earlier run"
        runs = sorted(d.name for d in (elsewhere / "runs").iterdir())
        assert runs == ["reloc-run", "reloc-run-2"]
        assert "'reloc-run' is taken" in p.stdout and "'reloc-run-2'" in p.stdout
        for r in runs:
            assert (elsewhere / "runs" / r / "run.mcap").stat().st_size > 1000
    finally:
        if created:
            (decoy / "run.mcap").unlink()
            decoy.rmdir()


# -- a real run under hostile traffic ------------------------------------------------------------

def attack(keys: m.Keys, ships: list[int]) -> list[tuple[str, bytes]]:
    """Every hostile payload of every kind on every key of the run, then forged orders: a run_ended
    before the end, fault orders the scenario never gave, an implausible thrust on ship 2's key,
    a state of ship 2 on ship 1's key."""
    targets = {"events": [keys.events], "clock": [keys.clock], "stats": [keys.stats],
               "state": [keys.state(s) for s in ships], "cmd": [keys.cmd(s) for s in ships],
               "guidance": [keys.guidance(s) for s in ships]}
    out = []
    for kind, ks in targets.items():
        for data in hostile_payloads(kind).values():
            out.extend((k, data) for k in ks)
    bound = command_bound(CYBERSHIP_II)
    forged = [
        (keys.events, m.encode(m.Event(1, 0.5, "run_ended", None, {"steps": 50}, 50))),
        (keys.events, m.encode(m.Event(1, 0.5, "fault_due", None, {"action": "recorder_kill", "index": 0}, 50))),
        (keys.events, m.encode(m.Event(1, 0.5, "fault_due", 2, {"action": "kill", "index": 0}, 50))),
        (keys.cmd(2), m.encode(m.Command(1, 2, 0, 0.0, (2 * bound[0], 0.0, 0.0)))),
        (keys.cmd(2), m.encode(m.Command(1, 2, 0, 0.0, (1e6, 1e6, 1e6)))),
        (keys.state(1), m.encode(m.ShipState(1, 2, 0, 0.0, (50.0, 50.0, 0.0), (0.0, 0.0, 0.0)))),
    ]
    return out + forged


@pytest.mark.timeout(300)
def test_a_run_under_every_hostile_payload_on_every_key_equals_a_clean_run_bit_for_bit(tmp_path):
    """While a real distributed run goes, a side session sends every hostile payload of every kind
    on every key of the run, and forged orders. Every node survives, no order is obeyed, the run
    exits 0, and every ship's states, commands and guidance equal the in-process engine's clean run."""
    f = paper_scenario(tmp_path, 40.0, name="hostile")
    sc, _ = load_scenario(f)
    run = f"hostile{os.getpid()}"
    keys = m.Keys(run)
    sent = attack(keys, sc.ship_ids)

    act = publish_once_under_way(sent, before=sc.steps - 200)  # the whole attack while the run goes on

    p = run_with_side_session([f, "--node-mode", "client"], tmp_path / "runs", run, act)
    d = run_dir(tmp_path / "runs")
    # the file holds the attack too (the recorder keeps what came, bad or not); the rest is the clean run
    from logging_tools.mcap_io import raw_messages

    hostile = {data for _, data in sent}
    got = raw_messages(d / "run.mcap")
    clean = inprocess_bytes(sc, run)
    for sid in sc.ship_ids:
        for kind in ("state", "cmd", "guidance"):
            key = f"fleet/{run}/ship/{sid}/{kind}"
            assert [b for b in got[key] if b not in hostile] == clean[key], key
    recorded_attack = sum(1 for msgs in got.values() for b in msgs if b in hostile)
    oversized = sum(1 for k, data in sent if len(data) > m.max_payload(m.kind_of_key(k)))
    # the recorder keeps out only the oversized
    assert recorded_attack == len(sent) - oversized, (recorded_attack, len(sent))
    summ = json.loads((d / "summary.json").read_text())
    assert summ["completed"] is True
    assert all(code == 0 for code in summ["exit_codes"].values()), summ["exit_codes"]
    assert not summ["faults_applied"], "a forged fault order was obeyed"
    assert summ["refused_events"].get("run_ended/early", 0) >= 1
    assert summ["refused_events"].get("fault_due/not_ordered", 0) == 2
    bad = summ["plant"]["bad_messages"]
    n_cmd = sum(1 for k, _ in sent if k.endswith("/cmd"))
    assert bad["implausible_thrust"] == 2
    assert sum(bad.values()) >= n_cmd - 4  # all but stale/future ordering are certain reasons; each one counted
    from launch.runinfo import node_counts

    counts = node_counts(d / "logs")
    n_bad_events = len(hostile_payloads("events"))
    for sid in sc.ship_ids:  # each vessel counted every bad state on its key, every bad event, the early end
        on_key = sum(1 for k, _ in sent if k == keys.state(sid))
        assert counts[f"vessel-{sid}"]["bad"] == on_key + n_bad_events + 1, counts[f"vessel-{sid}"]
    assert counts["vessel-1"]["bad_by_reason"]["state/wrong_key"] == 1
    assert "Traceback" not in p.stderr
    for log in (d / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(), log


# -- signals -------------------------------------------------------------------------------------

def start_run(tmp_path: Path, duration: float, name: str, *extra: str, quiet: bool = True) -> subprocess.Popen:
    f = paper_scenario(tmp_path, duration, name=name)
    return subprocess.Popen([sys.executable, "-m", "launch.cli", "run", f, "--out", str(tmp_path / "runs"),
                             *(["--quiet"] if quiet else []), *extra], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def under_way(tmp_path: Path, p: subprocess.Popen) -> Path:
    """The run directory once the run is stepping (its progress line is past t = 0: every ship has
    a state recorded); `p` runs without --quiet."""
    wait_for_progress(p, 0.01)
    (d,) = list((tmp_path / "runs").iterdir())
    return d


def no_fleet_left(d: Path) -> None:
    summ = json.loads((d / "summary.json").read_text())
    for name, pid in summ["pids"].items():
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        raise AssertionError(f"{name} (pid {pid}) outlived the launcher")


@pytest.mark.timeout(200)
@pytest.mark.parametrize("signals,code", [
    ((signal.SIGINT, signal.SIGINT), 130),
    ((signal.SIGINT, signal.SIGTERM, signal.SIGINT, signal.SIGINT, signal.SIGTERM), 130),
    ((signal.SIGTERM, signal.SIGTERM), 143),
])
def test_any_number_of_signals_a_few_ms_apart_stop_the_whole_fleet_and_exit(tmp_path, signals, code):
    p = start_run(tmp_path, 600.0, "sig", quiet=False)
    try:
        d = under_way(tmp_path, p)
        for sig in signals:
            p.send_signal(sig)
            time.sleep(0.003)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == code, out + err
    assert "Traceback" not in err, err
    no_fleet_left(d)
    from logging_tools.mcap_io import read_run

    data = read_run(d / "run.mcap")
    assert not data.recovered and data.ships[1].state_step.size > 0  # a valid file, finished


@pytest.mark.timeout(200)
def test_a_launcher_stopped_and_continued_reports_the_completed_run_as_completed(tmp_path):
    """SIGSTOP the launcher (it hosts the hub) for longer than the rest of the run, then SIGCONT:
    the fleet finishes meanwhile, and the launcher tells that completed run from a dead node. An open
    hub with peer nodes (`--no-auth`): an authenticated fleet's traffic all goes through the hub the
    launcher hosts, so it stops with the launcher (README, Who may join a run)."""
    f = paper_scenario(tmp_path, 40.0, name="stopcont")
    p = subprocess.Popen([sys.executable, "-m", "launch.cli", "run", f, "--out", str(tmp_path / "runs"), "--no-auth"],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # stopped once the launcher itself is in the run (its progress line: past waiting for the fleet)
        wait_for_progress(p, 0.0)
        d = next((tmp_path / "runs").iterdir())
        nodes = children(p.pid)
        assert len(nodes) >= 5, nodes  # plant, recorder, leader-less vessels 1-3
        p.send_signal(signal.SIGSTOP)
        # the fleet finishes while its launcher is stopped: every node exits (a zombie until reaped)
        deadline = time.monotonic() + 150
        while not all(gone(pid) for pid in nodes):
            assert time.monotonic() < deadline, {pid: gone(pid) for pid in nodes}
            time.sleep(0.05)
        p.send_signal(signal.SIGCONT)
        out, err = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, out + err
    assert "died unexpectedly" not in err, err
    summ = json.loads((d / "summary.json").read_text())
    assert summ["completed"] is True and summ["exit_codes"]["plant"] == 0
    no_fleet_left(d)


def test_encoding_a_batch_gives_each_message_s_bytes_and_refuses_what_one_at_a_time_refuses():
    """m.encode_many (the in-process engine's steps) checks for a null once per batch: its bytes are
    encode's of each message, an event's legitimate null stays, and a NaN anywhere in the batch is
    refused as encode refuses it."""
    st = m.ShipState(1, 1, 0, 0.0, (1.0, 2.0, 0.5), (0.1, 0.0, 0.0))
    cmd = m.Command(1, 1, 0, 0.0, (1.0, -2.0, 3.0))
    ev = m.Event(1, 0.0, "stale", None, {"step": 0}, None)  # ship and step null by design
    batch = [st, cmd, ev, st]
    assert m.encode_many(batch) == [m.encode(x) for x in batch]
    assert b"null" in m.encode_many(batch)[2]
    bad = m.Command(1, 2, 0, 0.0, (1.0, float("nan"), 3.0))
    with pytest.raises(m.NonFiniteError, match=r"Command\.tau\[1\]"):
        m.encode(bad)
    with pytest.raises(m.NonFiniteError, match=r"Command\.tau\[1\]"):
        m.encode_many([st, cmd, bad, st])


def test_the_array_fleet_refuses_a_thrust_beyond_the_bound_naming_the_first_ship_as_one_vessel_does():
    """fleet.vessel.FleetBatch checks the bound on the array; the ship it names and the words are
    answer_messages' for that ship (the vessel process's check)."""
    import numpy as np

    from fleet.vessel import BATCH_FLEET, FleetBatch

    sc, _ = load_scenario(Path(__file__).resolve().parent.parent / "scenarios" / "thirty_ships.toml")
    assert len(sc.ship_ids) >= BATCH_FLEET and not sc.path_following
    fb = FleetBatch(sc, sc.ship_ids)
    assert fb.alone is None  # the array path
    plant = PlantCore(sc)
    states = plant.states()
    x = np.array([s.eta + s.nu for s in states])
    _, cmds, _ = FleetBatch(sc, sc.ship_ids).answer(states, x)
    yaw = [abs(c.tau[2]) for c in cmds]
    limit = sorted(yaw)[len(yaw) // 2]  # half the fleet past it
    first = next(c.ship for c in cmds if abs(c.tau[2]) > limit)  # by hand, in ship order
    fb.bound = (1e12, 1e12, limit)
    with pytest.raises(m.ImplausibleThrust, match=rf"^ship {first} at step 0 asked for tau"):
        fb.answer(states, x)
