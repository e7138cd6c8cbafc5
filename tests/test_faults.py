"""Fault injection in distributed runs: kill/restart, freeze, link loss and delay, thrust limit,
bad messages. Real processes, signals and Zenoh links."""

import json
import random
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh
from fleetrun import (
    PAPER,
    ROOT,
    assert_same_bytes,
    bad_message_reasons,
    by_ship,
    fleet,
    inprocess_bytes,
    paper_scenario,
    run_dir,
    run_with_side_session,
    summary,
    undocumented_report_fields,
    wait_until,
)
from mcap.reader import make_reader

from fleet.metrics import formation_error, leader_track, time_to_slot
from fleet.scenario_toml import parse_scenario
from launch.inprocess import fault_free_eta, run_inprocess
from launch.zsession import free_port
from logging_tools.mcap_io import read_run

scenario = paper_scenario


@pytest.fixture(scope="module")
def kill_restart(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("kill")
    f = scenario(tmp, 100.0, '[[faults]]\nkind = "kill"\nship = 3\nt = 10.0\n\n'
                             '[[faults]]\nkind = "restart"\nship = 3\nt = 20.0\n')
    fleet("run", f, "--out", str(tmp / "runs"), "--quiet", "--run-name", "kr")
    return run_dir(tmp / "runs")


def test_killing_ship_3_leaves_ships_1_and_2_bit_identical(kill_restart, paper):
    sc, _ = paper
    sent = inprocess_bytes(sc, "kr", 10000)
    # ships 1 and 2 to the last bit, through the kill and restart of ship 3
    got = assert_same_bytes(kill_restart / "run.mcap", sent, "kr", (1, 2), ("state", "cmd"))
    assert got["fleet/kr/ship/3/state"] != sent["fleet/kr/ship/3/state"]


def test_killed_ship_is_lost_fast_and_rejoins_its_slot(kill_restart):
    s = summary(kill_restart)
    r = by_ship(s["fault_report"]["ships"])[3]
    assert r["lost_at"] == [10.0] and r["rejoined_at"] == [20.0]
    (notice,) = r["noticed"]
    assert notice["lost_after_ms"] < 100.0  # measured 2-5 ms: the socket closes
    # Back within 0.1 m of its slot after the restart: measured 41 s (it drifted 2.9 m with zero
    # thrust for 10 s and must catch up with the leader at most (1 + sigma) U_1).
    assert r["back_in_slot_after_s"] is not None and r["back_in_slot_after_s"] < 60.0
    assert r["error_during_max_m"] > 1.0
    assert not any(u["disturbed"] for u in s["fault_report"]["unfaulted"])
    rows = by_ship(s["ships"])
    assert (rows[3]["status"], rows[3]["status_detail"]) == ("rejoined", "lost at 10.00 s, rejoined at 20.00 s")
    assert rows[1]["status"] == "ok" and rows[1]["status_detail"] == ""
    rep = fleet("report", str(kill_restart / "run.mcap")).stdout
    assert "ship 3: kill at 10 s, restart at 20 s" in rep and "undisturbed" in rep
    # the JSON: one shape for ships everywhere, every field documented (the launcher's too)
    assert not undocumented_report_fields(s)
    from_log = json.loads(fleet("report", str(kill_restart / "run.mcap"), "--json").stdout)
    assert not undocumented_report_fields(from_log) and from_log["fault_report"] == s["fault_report"]
    assert [r["ship"] for r in s["fault_report"]["ships"]] == [3] and [r["ship"] for r in s["ships"]] == [1, 2, 3]
    # in lockstep the plant waits for the kill and for the restarted vessel: no step goes unanswered
    assert r["stale_steps"] == 0 and s["late_answers_dropped"] == 0


def test_a_vessel_killed_and_restarted_in_one_step_answers_that_step(tmp_path):
    """Kill and restart at the same time (lockstep): the plant marks ship 3 lost and takes the new
    process back before it publishes that step's states, so the new life's answer to that step is
    its first, on time, not an answer from before its loss."""
    f = scenario(tmp_path, 4.0, '[[faults]]\nkind = "kill"\nship = 3\nt = 2.0\n\n'
                                '[[faults]]\nkind = "restart"\nship = 3\nt = 2.0\n')
    fleet("run", f, "--out", str(tmp_path / "runs"), "--quiet")
    d = run_dir(tmp_path / "runs")
    s = summary(d)
    r = by_ship(s["fault_report"]["ships"])[3]
    assert r["lost_at"] == [2.0] and r["rejoined_at"] == [2.0]
    assert r["stale_steps"] == 0 and s["late_answers_dropped"] == 0
    data = read_run(d / "run.mcap")
    assert list(data.ships[3].cmd_step) == list(range(401))  # the first life to 199, the second from 200


def test_frozen_vessel_is_noticed_within_a_second_and_the_run_goes_on(tmp_path):
    f = scenario(tmp_path, 20.0, '[[faults]]\nkind = "freeze"\nship = 2\nt = 5.0\nduration = 5.0\n')
    fleet("run", f, "--out", str(tmp_path / "runs"), "--quiet")
    d = run_dir(tmp_path / "runs")
    s = summary(d)
    r = by_ship(s["fault_report"]["ships"])[2]
    assert r["stale_steps"] >= 1  # the plant waited its deadline and went on without it
    assert r["lost_at"] and r["lost_at"][0] >= 5.0
    (notice,) = r["noticed"]
    assert 300.0 < notice["lost_after_ms"] < 2500.0  # "about a second": the 1 s lease, measured 0.75-1.2 s
    assert s["steps"] == 2000 and s["plant"]["steps"] == 2000  # the run completed
    data = read_run(d / "run.mcap")
    stale = [e for e in data.events if e.kind == "stale"]
    assert all(e.ship == 2 for e in stale)
    # whatever the thawed vessel sent for the states it slept over is a late answer, not a bad message
    assert s["bad_messages"] == dict.fromkeys(s["bad_messages"], 0)


def test_answers_to_steps_the_plant_went_on_without_are_late_once_and_bounded():
    """The plant's command gate: a member marked stale at one step and lost for the next ones may
    answer all of them when it thaws. Each is a late answer once (dropped, not bad); the same step
    again, or a step the plant never went on without, is a stale message; a member that never
    answers again costs at most KEEP_PUBLISH_TIMES remembered steps."""
    from fleet import messages as m
    from plant.core import PlantCore
    from plant.gate import KEEP_PUBLISH_TIMES, LATE_ANSWER, CommandGate

    sc = parse_scenario(PAPER)
    gate = CommandGate(sc, PlantCore(sc).plausible)
    keys = m.Keys("gate")

    def cmd(ship: int, step: int) -> tuple[str, bytes]:
        return keys.cmd(ship), m.encode(m.Command(m.SCHEMA_VERSION, ship, step, step * 0.01, (1.0, 0.0, 0.0)))

    for step in range(100, 110):  # stale at 100, lost from 101 on
        gate.went_on_without(2, step)
    reasons = [gate.check(*cmd(2, k), step=110)[1] for k in (100, 105, 109, 105, 99)]
    assert reasons == [LATE_ANSWER, LATE_ANSWER, LATE_ANSWER, "stale_step", "stale_step"]
    assert gate.late_answers == 3 and gate.bad["stale_step"] == 2
    assert gate.check(*cmd(1, 105), step=110)[1] == "stale_step"  # ship 1 was never gone
    c, why = gate.check(*cmd(2, 110), step=110)
    assert why is None and c is not None and c.step == 110
    for step in range(200, 200 + 3 * KEEP_PUBLISH_TIMES):
        gate.went_on_without(3, step)
    assert len(gate.awaited[3]) == KEEP_PUBLISH_TIMES
    last = 200 + 3 * KEEP_PUBLISH_TIMES
    assert gate.check(*cmd(3, last - 1), step=last)[1] == LATE_ANSWER
    assert gate.check(*cmd(3, last - KEEP_PUBLISH_TIMES - 1), step=last)[1] == "stale_step"  # forgotten


def test_command_loss_and_delay_counts_match_the_seed_and_the_formation_converges(tmp_path):
    faults = ('[[faults]]\nkind = "command_loss"\nship = 1\nt = 5.0\nduration = 20.0\nprobability = 0.3\nseed = 7\n\n'
              '[[faults]]\nkind = "command_delay"\nship = 2\nt = 5.0\nduration = 20.0\ndelay_ms = 100.0\n')
    f = scenario(tmp_path, 80.0, faults)
    fleet("run", f, "--out", str(tmp_path / "runs"), "--quiet")
    d = run_dir(tmp_path / "runs")
    s = summary(d)
    dt = 0.01
    window = [k for k in range(8001) if 5.0 <= k * dt < 25.0]  # one command per step in lockstep
    rng = random.Random(7)
    expected_drops = sum(rng.random() < 0.3 for _ in window)
    assert s["link_faults"]["dropped"] == {"1": expected_drops}
    assert s["link_faults"]["delayed"] == {"2": len(window)}
    rows = {row["ship"]: row for row in s["ships"]}
    sc = parse_scenario(PAPER)
    clean = run_inprocess(sc, "clean", lambda *a: None, steps=8000, progress=False)
    leader = leader_track(sc, 8001)
    for i, sid in enumerate((1, 2, 3)):
        nominal = formation_error(sc, sid, clean.steps, clean.eta[:, i], leader)[-1]
        assert rows[sid]["time_to_slot_s"] is not None
        # 55 s after the faults the formation is back where a fault-free run is (measured: within
        # 2 micrometres). 100 ms is about the most delay this loop takes: 200 ms threw ship 2 15 m
        # out of formation in the same scenario.
        assert abs(rows[sid]["final_formation_error_m"] - nominal) < 1e-3, (rows[sid], nominal)
    # The faults cost something, and only the faulted ships: their paths leave the fault-free run's
    # (measured: by 0.7 mm for the lossy ship 1, 5.1 mm for the delayed ship 2), ship 3's not at all.
    data = read_run(d / "run.mcap")
    dev = {sid: np.abs(data.ships[sid].eta[:, :2] - clean.eta[:, i, :2]).max() for i, sid in enumerate((1, 2, 3))}
    assert dev[1] > 1e-4 and dev[2] > 1e-3, dev
    assert dev[3] == 0.0, dev


def test_thrust_limited_ship_falls_behind_yet_keeps_its_offset_path(tmp_path):
    # the in-process engine: the same bytes as the distributed fleet (tests/test_distributed.py), and
    # the plant node's thrust limit is the same PlantCore (a distributed faulty run with one is in
    # tests/test_contracts.py); the physics needs 100 s
    fleet("run", str(ROOT / "scenarios" / "fault_thrust_limit.toml"), "--duration", "100", "--out",
          str(tmp_path / "runs"), "--quiet", "--engine", "inprocess")
    d = run_dir(tmp_path / "runs")
    data = read_run(d / "run.mcap")
    sc = data.scenario
    leader = leader_track(sc, 10001)
    s3 = data.ships[3]
    err = formation_error(sc, 3, s3.state_step, s3.eta, leader)
    assert err[-1] > 2.0 and err[-1] > err[6000]  # falls further and further behind its slot
    assert np.abs(s3.guidance["omega_tilde"][-1]) > 2.0  # its collaborator lags the leader
    late = s3.guidance["t"] >= 60.0
    assert np.abs(s3.guidance["e_tilde"][late]).max() < 0.02  # cross-track to its offset path: measured 13 mm
    assert np.abs(s3.guidance["s_tilde"][late]).max() < 0.01  # and along-track to its collaborator
    assert np.abs(s3.tau[s3.cmd_t >= 30.5, 0]).max() > 0.02  # it asks for more than it gets
    for sid in (1, 2):
        s = data.ships[sid]
        e = formation_error(sc, sid, s.state_step, s.eta, leader)
        assert e[-1] < 0.01 and time_to_slot(s.state_t, e) is not None
    # the report: the table shows the thrust ship 3 got, not what it asked for; ships 1 and 2 were
    # not disturbed (they move exactly as alone), although ship 1 is still assembling at 30 s
    rep = summary(d)
    row3 = next(r for r in rep["ships"] if r["ship"] == 3)
    (fault,) = sc.faults
    limited = (s3.cmd_t >= fault.t - 0.005)[:, None]
    got = np.where(limited, np.clip(s3.tau, -np.array(fault.limit), fault.limit), s3.tau)
    X, Y, N = np.abs(got).max(axis=0)  # labelled by axis: surge force, sway force, yaw moment
    assert row3["max_abs_tau"] == pytest.approx({"X": X, "Y": Y, "N": N}, rel=1e-12)
    X, Y, N = np.abs(s3.tau).max(axis=0)
    assert row3["max_abs_tau_commanded"] == pytest.approx({"X": X, "Y": Y, "N": N}, rel=1e-12)
    assert row3["thrust_saturated"] is True and not any(r["thrust_saturated"] for r in rep["ships"] if r["ship"] != 3)
    assert np.abs(got[s3.cmd_t >= 30.0, 0]).max() <= fault.limit[0]
    unf = rep["fault_report"]["unfaulted"]
    assert {u["ship"]: u["disturbed"] for u in unf} == {1: False, 2: False}
    assert all(u["deviation_from_fault_free_m"] == 0.0 for u in unf)
    table = fleet("report", str(d / "run.mcap")).stdout.splitlines()
    head = next(ln for ln in table if ln.lstrip().startswith("ship "))
    assert head.split()[-2:] == ["membership", "notes"]  # the table's last column, beside the membership
    assert [ln.split()[0] for ln in table if ln.rstrip().endswith("thrust saturated")] == ["3"]
    assert not undocumented_report_fields(rep)


def test_a_member_moved_by_something_else_is_reported_disturbed(tmp_path):
    """The detector itself: a ship nudged 5 mm off its fault-free track for one step is disturbed."""
    from logging_tools.report import summarize

    f = scenario(tmp_path, 20.0, '[[faults]]\nkind = "thrust_limit"\nship = 3\nt = 5.0\nlimit = [2.0, 2.0, 2.0]\n')
    fleet("run", f, "--engine", "inprocess", "--out", str(tmp_path / "runs"), "--quiet")
    data = read_run(run_dir(tmp_path / "runs") / "run.mcap")
    assert by_ship(summarize(data, fault_free_eta)["fault_report"]["unfaulted"])[1]["disturbed"] is False
    data.ships[1].eta[1500, 1] += 0.005
    u = by_ship(summarize(data, fault_free_eta)["fault_report"]["unfaulted"])
    assert u[1]["disturbed"] is True and u[1]["deviation_from_fault_free_m"] == pytest.approx(0.005, rel=1e-6)
    assert u[2]["disturbed"] is False


def test_an_inprocess_fault_run_prints_the_fault_report(tmp_path):
    f = scenario(tmp_path, 20.0, '[[faults]]\nkind = "disturbance"\nt = 5.0\nmagnitude = 2.0\nfrom_deg = 90.0\n')
    out = fleet("run", f, "--engine", "inprocess", "--out", str(tmp_path / "runs"), "--quiet").stdout
    assert "faults:" in out and "ship 1 (no fault): undisturbed" in out
    # the sea changed for every ship alike: each moved exactly as in its own run with that change
    d = run_dir(tmp_path / "runs")
    from_log = json.loads(fleet("report", str(d / "run.mcap"), "--json").stdout)
    assert summary(d)["fault_report"] == from_log["fault_report"]  # the engine's arrays and the file agree
    unf = summary(d)["fault_report"]["unfaulted"]
    assert [u["ship"] for u in unf] == [1, 2, 3]
    assert all(u["deviation_from_fault_free_m"] == 0.0 and u["disturbed"] is False for u in unf)


BAD_MESSAGES = {
    "undecodable": (1, b"\x00\xffnot json at all"),
    "wrong_schema": (1, b'{"version": 1, "ship": 1, "speed": "fast"}'),
    "non_finite": (1, b'{"version":1,"ship":1,"step":5,"t":0.05,"tau":[1e999,0.0,0.0]}'),
    "stale_step": (1, b'{"version":1,"ship":1,"step":0,"t":0.0,"tau":[5.0,0.0,0.0]}'),
    "future_step": (1, b'{"version":1,"ship":1,"step":1000000000,"t":1e7,"tau":[5.0,0.0,0.0]}'),
    "unknown_ship": (99, b'{"version":1,"ship":99,"step":10,"t":0.1,"tau":[5.0,0.0,0.0]}'),
    "wrong_key": (1, b'{"version":1,"ship":2,"step":10,"t":0.1,"tau":[5.0,0.0,0.0]}'),
    "oversized": (1, b'{"version":1,"ship":1,"step":10,"t":0.1,"tau":[5.0,0.0,0.0]}' + b" " * 2048),
    "implausible_thrust": (1, b'{"version":1,"ship":1,"step":10,"t":0.1,"tau":[1e6,0.0,0.0]}'),
}


def test_bad_messages_are_counted_and_dropped_and_change_nothing(tmp_path, paper):
    f = scenario(tmp_path, 30.0, "")

    def inject(s: zenoh.Session, clock_step) -> None:
        deadline = time.monotonic() + 60
        while clock_step() < 200:
            assert time.monotonic() < deadline, "the run never got to step 200"
            time.sleep(0.01)
        said, _sub = bad_message_reasons(s, "bad")
        for _, (ship, payload) in BAD_MESSAGES.items():
            s.put(f"fleet/bad/ship/{ship}/cmd", payload, congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: set(BAD_MESSAGES) <= said, "the plant to take every bad message in")

    p = run_with_side_session([f], tmp_path / "runs", "bad", inject)  # asserts the plant lived (exit 0)
    out = p.stdout
    d = run_dir(tmp_path / "runs")
    s = summary(d)
    # (too_deep needs a field of free form: a command has none, so nesting there is a wrong schema)
    assert s["bad_messages"] == {**{k: 1 for k in BAD_MESSAGES}, "too_deep": 0}
    assert "bad messages counted and dropped by the plant" in out
    with open(d / "run.mcap", "rb") as fh:  # a valid file, with the bad messages in it as received
        summ = make_reader(fh).get_summary()
    topics = {ch.topic for ch in summ.channels.values()}
    assert "ship/99/cmd" in topics  # topics are relative to the run
    # the last valid commands were held: every ship's states are those of a clean run
    sc, _ = paper
    assert_same_bytes(d / "run.mcap", inprocess_bytes(sc, "bad", 3000), "bad", (1, 2, 3), ("state",))
    # garbage, wrong schema and the overflowing number do not decode as commands when read back either;
    # the oversized one the recorder kept out of the file
    assert json.loads(fleet("report", str(d / "run.mcap"), "--json").stdout)["undecodable_in_log"] == 3


def test_an_answer_after_the_deadline_is_a_late_answer_not_a_bad_message(tmp_path):
    """Lockstep with a 1 s deadline; the plant is a real process, this test is the hub and the
    three vessels. Vessel 3 answers state 50 only after 1.5 s: the plant marks it stale, holds its
    last command for that step, and when the answer comes counts it as a late answer (dropped, not a
    bad message). The same command sent again is a stale message."""
    import threading

    from fleet import messages as m
    from launch.zsession import open_hub

    # A 1 s deadline and answers 1.5 s and 2 s late: this test's own hub answers from Python
    # callbacks, which a loaded machine can hold back for over 100 ms (a shorter deadline then
    # marks extra steps stale); the rule checked is the same at any deadline.
    text = PAPER.replace('mode = "lockstep"', 'mode = "lockstep"\ndeadline_ms = 1000.0')
    f = paper_scenario(tmp_path, 40.0, name="late", base=text)  # long enough to be going when the repeat comes
    run = "late"
    keys = m.Keys(run)
    hub_ep = f"tcp/127.0.0.1:{free_port()}"
    hub = open_hub(hub_ep)
    events: list = []
    late_step = 50
    timers: list[threading.Timer] = []
    plant = None
    try:
        tokens = [hub.liveliness().declare_token(keys.alive("vessel", i)) for i in (1, 2, 3)]

        def answer(st) -> None:
            cmd = m.encode(m.Command(m.SCHEMA_VERSION, st.ship, st.step, st.t, (1.0, 0.0, 0.0)))
            hub.put(keys.cmd(st.ship), cmd)

        def on_state(sample: zenoh.Sample) -> None:
            st = m.decode("state", sample.payload.to_bytes())
            if st.ship == 3 and st.step == late_step:
                for delay in (1.5, 2.0):  # the late answer, then the same command once more
                    timers.append(threading.Timer(delay, answer, args=(st,)))
                    timers[-1].start()
                return
            answer(st)

        subs = [hub.declare_subscriber(f"{keys.root}/ship/*/state", on_state),
                hub.declare_subscriber(keys.events, lambda s: events.append(m.decode("events", s.payload.to_bytes())))]
        plant = subprocess.Popen([sys.executable, "-m", "launch.cli", "plant", "--connect", hub_ep, "--run", run,
                                  "--scenario", f, "--no-recorder", "--quiet"], cwd=ROOT, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, text=True)
        out, _ = plant.communicate(timeout=60)
        assert plant.returncode == 0, out
        # its last samples are in this process; the subscribers' callbacks may still be taking them
        wait_until(lambda: any(e.kind == "run_ended" for e in events), "the plant's run_ended event")
        _ = (subs, tokens)
    finally:
        for t in timers:
            t.cancel()
        if plant is not None and plant.poll() is None:
            plant.kill()
            plant.wait()
        hub.close()
    stale = [(e.ship, e.detail["step"]) for e in events if e.kind == "stale"]
    assert stale == [(3, late_step)]
    (ended,) = [e for e in events if e.kind == "run_ended"]
    assert ended.detail["late_answers"] == 1
    assert ended.detail["bad_messages"] == {**dict.fromkeys(ended.detail["bad_messages"], 0), "stale_step": 1}
    bad = [e for e in events if e.kind == "bad_message"]
    assert [(e.ship, e.detail["reason"]) for e in bad] == [(3, "stale_step")]  # the repeat only


def test_the_report_judges_only_what_the_log_can_tell(tmp_path):
    """The report's verdicts on one in-process run, read back as if it had been made otherwise."""
    import msgspec

    from fleet.faults import DisturbanceFault, RecorderKillFault
    from logging_tools.report import summarize

    # ship 2 is in its slot for good from 40.4 s, ship 1 from 43.8 s: ship 3's fault comes in between
    f = scenario(tmp_path, 60.0, '[[faults]]\nkind = "thrust_limit"\nship = 3\nt = 42.0\nlimit = [2.0, 2.0, 2.0]\n')
    fleet("run", f, "--engine", "inprocess", "--out", str(tmp_path / "runs"), "--quiet")
    path = run_dir(tmp_path / "runs") / "run.mcap"

    def as_if(**changes):
        data = read_run(path)
        sc = data.scenario
        faults = list(sc.faults) + changes.pop("faults", [])
        timing = msgspec.structs.replace(sc.timing, **changes.pop("timing", {}))
        data.__dict__["scenario"] = msgspec.structs.replace(sc, faults=faults, timing=timing)
        for k, v in changes.items():
            setattr(data, k, v)
        return data

    # realtime: a ship settled before ship 3's fault is judged by its slot; with a change of the sea in
    # the run too, every ship moved and the report cannot tell
    rt = by_ship(summarize(as_if(timing={"mode": "realtime"}))["fault_report"]["unfaulted"])
    assert rt[2]["in_slot_before_faults_from_s"] < 42.0 and rt[2]["disturbed"] is False
    assert rt[1]["in_slot_before_faults_from_s"] is None and rt[1]["disturbed"] is None  # still assembling
    assert rt[2]["deviation_from_fault_free_m"] is None  # no reference for a realtime run
    sea = summarize(as_if(timing={"mode": "realtime"}, faults=[DisturbanceFault(t=50.0, magnitude=2.0, from_deg=0.0)]))
    assert [u["disturbed"] for u in sea["fault_report"]["unfaulted"]] == [None, None]
    assert sea["fault_report"]["fleet_wide"] == [{"kind": "disturbance", "t": 50.0}]
    # a run cut short with a recorder_kill still to come: not blamed on the recorder unless the file
    # lost its footer (as a killed recorder's does)
    cut = [e for e in read_run(path).events if e.kind != "run_ended"]
    kill = [RecorderKillFault(t=55.0)]
    assert summarize(as_if(faults=kill, events=cut))["log_cut_by_recorder_kill"] is None
    assert summarize(as_if(faults=kill, events=cut, recovered=True))["log_cut_by_recorder_kill"] == 55.0
    assert summarize(as_if(faults=kill, events=cut))["completed"] is False


def test_a_member_killed_for_good_is_faulted_to_the_end(tmp_path):
    f = scenario(tmp_path, 15.0, '[[faults]]\nkind = "kill"\nship = 2\nt = 5.0\n')
    out = fleet("run", f, "--out", str(tmp_path / "runs"), "--quiet").stdout
    r = by_ship(summary(run_dir(tmp_path / "runs"))["fault_report"]["ships"])[2]
    assert r["lost_at"] == [5.0] and r["rejoined_at"] == []
    assert r["error_during_max_m"] >= r["error_final_m"] > 0.1  # the window runs to the end of the run
    assert "stayed within" not in out and "ship 1 (no fault): undisturbed" in out


def test_a_member_restarted_after_the_recorder_was_killed_does_not_wait_for_it(tmp_path):
    """A restarted vessel waits for a recorder before declaring itself alive, unless a recorder_kill
    came first: then the launcher tells it there is none, and it rejoins at once."""
    faults = ('[[faults]]\nkind = "kill"\nship = 3\nt = 1.0\n\n[[faults]]\nkind = "recorder_kill"\nt = 2.0\n\n'
              '[[faults]]\nkind = "restart"\nship = 3\nt = 3.0\n')
    f = scenario(tmp_path, 6.0, faults)
    fleet("run", f, "--out", str(tmp_path / "runs"), "--quiet")
    d = run_dir(tmp_path / "runs")
    s = summary(d)
    assert s["completed"] and s["plant"]["steps"] == 600
    restart = next(a for a in s["faults_applied"] if a["action"] == "restart")
    log = (d / "logs" / "vessel-3.log").read_text()
    assert log.count("subscribed to") == 2  # the first life and the restarted one
    assert "no recorder seen" not in log
    # The restarted vessel did not wait for a recorder: a wait for one that never comes ends only
    # after RECORDER_WAIT_S, with "no recorder seen" in the vessel's log (checked above). That log
    # line is the evidence, not the run's wall time: on a loaded machine a 6 s run alone can take
    # longer than the wait.
    assert restart["t"] == 3.0
