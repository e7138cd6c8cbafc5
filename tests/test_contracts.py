"""Contracts observed on real runs, not trusted from the code: a vessel hears only its own ship's key,
every recorded message matches its channel's schema, every shipped scenario says what its file says."""

from __future__ import annotations

import json
import os
import time
import tomllib
from collections.abc import Callable

import jsonschema
import msgspec
import pytest
import zenoh
from fleetrun import (
    ROOT,
    assert_same_bytes,
    bad_message_reasons,
    inprocess_bytes,
    node_counts,
    paper_scenario,
    run_dir,
    run_with_side_session,
    summary,
    wait_until,
)
from mcap.reader import make_reader

from fleet import messages as m
from fleet.faults import CommandLossFault, FreezeFault, KillFault, RestartFault, ThrustLimitFault, process_faults
from fleet.scenario import LinePath
from fleet.scenario_toml import load_scenario
from launch.zsession import BLOCK

pytestmark = pytest.mark.timeout(120)  # no child processes: seconds, even under load

SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))


def wait_for_step(clock_step: Callable[[], int], step: int, timeout: float = 60.0) -> int:
    deadline = time.monotonic() + timeout
    while clock_step() < step:
        assert time.monotonic() < deadline, f"the run never reached step {step} (at {clock_step()})"
        time.sleep(0.001)
    return clock_step()


# -- 1. decentralization, observed ----------------------------------------------------------------

DECENTRAL_STEPS = 3000  # 30 s at dt = 0.01 s


def test_vessel_1_never_reacts_to_states_published_on_ship_2s_key(tmp_path, paper):
    """A lockstep run while a separate Zenoh session publishes extra, well-formed ShipState messages
    on ship 2's state key: ship 2's own states shifted, future steps, and states that claim to be
    ship 1. Vessel 2 hears them (and its answers change); vessels 1 and 3 do not: their state,
    command and guidance bytes equal the in-process engine's to the last bit, and they never even
    receive a sample they would have to drop."""
    sc, _ = paper
    run = f"decentral{os.getpid()}"
    keys = m.Keys(run)
    sent = inprocess_bytes(sc, run, DECENTRAL_STEPS)
    clean2 = [m.decode("state", b) for b in sent[keys.state(2)]]
    clean1 = [m.decode("state", b) for b in sent[keys.state(1)]]
    bogus_for_2: list[bytes] = []
    claims_1: list[bytes] = []

    def shifted(st: m.ShipState, ship: int, step: int) -> bytes:
        eta = (st.eta[0] + 0.5, st.eta[1] - 0.3, st.eta[2] + 0.05)  # a plausible state, half a metre off
        return m.encode(m.ShipState(m.SCHEMA_VERSION, ship, step, step * sc.timing.dt, eta, st.nu))

    def inject(s: zenoh.Session, clock_step: Callable[[], int]) -> None:
        for at in (300, 1200, 2100):
            k = wait_for_step(clock_step, at)
            msgs = [shifted(clean2[k], 2, k), shifted(clean2[k + 3], 2, k + 3)]
            wrong = shifted(clean1[k], 1, k)  # says "ship 1", sent on ship 2's key
            for data in (*msgs, wrong):
                s.put(keys.state(2), data, congestion_control=BLOCK)
            bogus_for_2.extend(msgs)
            claims_1.append(wrong)
        time.sleep(0.3)  # delivered before the session closes

    run_with_side_session(["--duration", "30"], tmp_path / "runs", run, inject)
    d = run_dir(tmp_path / "runs")
    n = DECENTRAL_STEPS + 1
    # Ships 1 and 3: every state, command and guidance message byte for byte the in-process run's.
    got = assert_same_bytes(d / "run.mcap", sent, run, (1, 3))
    # The injected messages really travelled on ship 2's key, through the hub, to its subscribers:
    # the recorder has each of them, on that channel, once.
    s2 = got[keys.state(2)]
    assert len(s2) == n + len(bogus_for_2) + len(claims_1)
    assert all(s2.count(b) == 1 for b in bogus_for_2 + claims_1)
    # ... and vessel 2 answered each well-formed state of its own ship (one extra command and
    # guidance each), dropped those claiming another ship, and its law changed course.
    assert len(got[keys.guidance(2)]) == len(got[keys.cmd(2)]) == n + len(bogus_for_2)
    assert got[keys.cmd(2)][: 300] == sent[keys.cmd(2)][: 300]  # identical before the first injection
    assert got[keys.cmd(2)] != sent[keys.cmd(2)]
    counts = node_counts(d)
    assert counts["vessel-2"]["bad"] == len(claims_1)
    # Vessels 1 and 3 never got a sample on ship 2's key, not even one they would drop.
    for v in ("vessel-1", "vessel-3"):
        sid = int(v.split("-")[1])
        assert counts[v]["bad"] == 0, counts[v]
        assert counts[v]["published"] == {keys.cmd(sid): n, keys.guidance(sid): n}, counts[v]
    assert summary(d)["exit_codes"] == dict.fromkeys(summary(d)["exit_codes"], 0)


# -- 2. every recorded message against its channel's schema ---------------------------------------

SCHEMA_FAULTS = """
[[faults]]
kind = "command_loss"
ship = 1
t = 1.0
duration = 1.0
probability = 0.3
seed = 3

[[faults]]
kind = "kill"
ship = 3
t = 1.5

[[faults]]
kind = "freeze"
ship = 2
t = 2.0
duration = 2.0

[[faults]]
kind = "restart"
ship = 3
t = 3.0

[[faults]]
kind = "command_delay"
ship = 1
t = 4.0
duration = 1.0
delay_ms = 50.0

[[faults]]
kind = "disturbance"
t = 5.0
magnitude = 1.5
from_deg = 45.0

[[faults]]
kind = "thrust_limit"
ship = 1
t = 6.0
limit = [5.0, 5.0, 5.0]
"""

# Bad commands the plant counts and drops, yet well-formed Command messages (the recorder keeps the
# bytes as received, so schema-breaking garbage would rightly fail this contract test).
SCHEMA_VALID_BAD = {
    "stale_step": (1, {"version": 1, "ship": 1, "step": 0, "t": 0.0, "tau": [5.0, 0.0, 0.0]}),
    "future_step": (1, {"version": 1, "ship": 1, "step": 10 ** 9, "t": 1e7, "tau": [5.0, 0.0, 0.0]}),
    "unknown_ship": (99, {"version": 1, "ship": 99, "step": 10, "t": 0.1, "tau": [5.0, 0.0, 0.0]}),
    "wrong_key": (1, {"version": 1, "ship": 2, "step": 10, "t": 0.1, "tau": [5.0, 0.0, 0.0]}),
}

EXPECTED_SCHEMA = {kind: f"fleetsim.{t.__name__}" for kind, t in m.MESSAGE_TYPES.items()}


def _schema_name_for(topic: str) -> str:
    if topic.startswith("foxglove/"):
        return {"foxglove/tf": "foxglove.FrameTransform", "foxglove/scene": "foxglove.SceneUpdate"}.get(
            topic, "foxglove.PoseInFrame")
    kind = m.kind_of_key(topic)
    assert kind is not None, topic
    return EXPECTED_SCHEMA[kind]


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_every_message_of_a_faulty_run_validates_against_its_channel_schema(tmp_path, mode):
    run = f"schema{mode}{os.getpid()}"
    keys = m.Keys(run)
    f = paper_scenario(tmp_path, 8.0, SCHEMA_FAULTS, name="schemas")

    # counted and dropped (in realtime an old step is a late answer, older than what the ship holds:
    # ignored, not counted)
    counted = [k for k in SCHEMA_VALID_BAD if not (mode == "realtime" and k == "stale_step")]

    def inject(s: zenoh.Session, clock_step: Callable[[], int]) -> None:
        wait_for_step(clock_step, 50)
        said, _sub = bad_message_reasons(s, run)
        for ship, msg in SCHEMA_VALID_BAD.values():
            s.put(keys.cmd(ship), json.dumps(msg).encode(), congestion_control=BLOCK)
        wait_until(lambda: set(counted) <= said, "the plant to take every bad message in")

    run_with_side_session([f, "--mode", mode], tmp_path / "runs", run, inject)
    d = run_dir(tmp_path / "runs")
    bad = summary(d)["bad_messages"]
    assert bad == {**dict.fromkeys(bad, 0), **dict.fromkeys(counted, 1)}
    validators: dict[int, jsonschema.Draft202012Validator] = {}
    first: dict[int, dict] = {}
    per_topic: dict[str, int] = {}
    kinds: set[str] = set()
    with open(d / "run.mcap", "rb") as fh:
        reader = make_reader(fh)
        summ = reader.get_summary()
        for schema, ch, msg in reader.iter_messages():  # every message, not a sample
            assert schema.encoding == "jsonschema" and ch.message_encoding == "json", ch.topic
            assert schema.name == _schema_name_for(ch.topic), (ch.topic, schema.name)
            v = validators.get(schema.id)
            if v is None:
                s = json.loads(schema.data)
                jsonschema.Draft202012Validator.check_schema(s)
                v = validators[schema.id] = jsonschema.Draft202012Validator(s)
            doc = json.loads(msg.data)
            errors = sorted(v.iter_errors(doc), key=str)
            assert not errors, (ch.topic, msg.data, errors[0].message)
            first.setdefault(schema.id, doc)
            per_topic[ch.topic] = per_topic.get(ch.topic, 0) + 1
            if ch.topic == "events":  # topics are relative to the run
                kinds.add(doc["kind"])
    # all of them were seen: the file's own statistics count no message we did not validate
    assert sum(per_topic.values()) == summ.statistics.message_count
    assert {summ.channels[c].topic: n for c, n in summ.statistics.channel_message_counts.items()} == per_topic
    # ... and the run had every kind of message this contract is about
    assert {"fault", "fault_due", "fault_applied", "member_lost", "member_rejoined", "stale", "bad_message",
            "run_started", "run_ended"} <= kinds, kinds
    assert per_topic["stats"] > 0 and per_topic["ship/99/cmd"] == 1 and per_topic["foxglove/ship/1/pose"]
    assert per_topic["foxglove/scene"] and per_topic["foxglove/tf"]
    if mode == "realtime":
        assert per_topic["stats"] == 801  # one per step
    # The schemas have teeth: each rejects its own first message with a required field removed.
    for sid, v in validators.items():
        doc = dict(first[sid])
        required = v.schema.get("required", [])
        assert required, v.schema
        doc.pop(required[0])
        assert not v.is_valid(doc), (v.schema.get("title"), required[0])


# -- 3. the shipped scenarios ------------------------------------------------------------------------

def _same_as_file(decoded: object, raw: object, where: str) -> None:
    """Everything the TOML file says (read independently with tomllib) is in the decoded scenario."""
    if isinstance(raw, dict):
        assert isinstance(decoded, dict), where
        for k, v in raw.items():
            assert k in decoded, f"{where}.{k} dropped"
            _same_as_file(decoded[k], v, f"{where}.{k}")
    elif isinstance(raw, list):
        assert isinstance(decoded, list | tuple) and len(decoded) == len(raw), where
        for i, (a, b) in enumerate(zip(decoded, raw, strict=True)):
            _same_as_file(a, b, f"{where}[{i}]")
    else:
        assert decoded == raw and type(decoded) in (type(raw), float), (where, decoded, raw)


@pytest.mark.parametrize("path", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_every_shipped_scenario_loads_validates_and_means_what_its_file_says(path):
    sc, text = load_scenario(path)
    assert text == path.read_text()
    assert sc.name == path.stem
    _same_as_file(msgspec.to_builtins(sc), tomllib.loads(text), "$")
    assert sc.steps * sc.timing.dt == pytest.approx(sc.timing.duration)
    assert len(set(sc.ship_ids)) == len(sc.ships) >= 3


def test_fault_examples_inject_what_their_files_say(paper):
    """The shipped fault examples: the paper's case with ship 3 killed at 60 s and restarted at 90 s, a frozen
    member, 30 % command loss, a thrust-limited member; the first three are the paper's case study
    otherwise, and each fault reaches the process side or the plant side as written."""
    base, _ = paper
    # fault_study.toml is the base of the kill/restart sweep (tests/test_fault_study.py), not an example
    by_name = {p.stem: load_scenario(p)[0] for p in SCENARIOS
               if p.stem.startswith("fault_") and p.stem != "fault_study"}
    assert set(by_name) == {"fault_kill_restart", "fault_freeze", "fault_command_loss", "fault_thrust_limit"}

    kr = by_name["fault_kill_restart"]
    assert kr.faults == [KillFault(ship=3, t=60.0), RestartFault(ship=3, t=90.0)]
    assert process_faults(kr) == [(60.0, "kill", 3, 0), (90.0, "restart", 3, 1)]

    fr = by_name["fault_freeze"]
    assert fr.faults == [FreezeFault(ship=2, t=60.0, duration=10.0)]
    assert process_faults(fr) == [(60.0, "freeze", 2, 0), (70.0, "thaw", 2, 0)]

    cl = by_name["fault_command_loss"]
    assert cl.faults == [CommandLossFault(ship=1, t=60.0, duration=100.0, probability=0.3, seed=7)]
    assert process_faults(cl) == []  # applied by the plant on the link, not by the launcher

    tl = by_name["fault_thrust_limit"]
    assert tl.faults == [ThrustLimitFault(ship=3, t=30.0, limit=(0.02, 100.0, 100.0))]
    assert process_faults(tl) == []
    assert isinstance(tl.path, LinePath) and tl.path.heading_deg == 45.0

    # apart from name, description, faults (and the freeze's shorter run), the paper's case study
    for sc in (kr, fr, cl):
        assert sc.ships == base.ships and sc.path == base.path and sc.leader == base.leader
        assert sc.gains == base.gains and sc.disturbance == base.disturbance
        assert sc.lost_command == base.lost_command == "zero"
        assert sc.timing.dt == base.timing.dt and sc.timing.mode == "lockstep"
    assert kr.timing.duration == cl.timing.duration == 200.0 and fr.timing.duration == 120.0
    # each fault's ship exists and its time is inside the run (the loader's rules, re-checked)
    for sc in by_name.values():
        for f in sc.faults:
            assert 0.0 <= f.t < sc.timing.duration and f.ship in sc.ship_ids
