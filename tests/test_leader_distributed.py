"""Strategic path following as a distributed system: a leader process, real Zenoh, real faults."""

import math
import statistics

import pytest
from fleetrun import ROOT, decoded, fleet, inprocess_bytes, node_counts, paper_scenario, run_dir, run_events, summary

from fleet.faults import fault_step
from fleet.scenario_toml import parse_scenario
from logging_tools.mcap_io import raw_messages

PF = '\n[formation]\nstrategy = "path_following"\n'


@pytest.mark.timeout(300)
def test_lockstep_with_a_leader_equals_inprocess_in_every_byte(tmp_path):
    f = paper_scenario(tmp_path, 20.0, PF, name="pf")
    fleet("run", f, "--out", str(tmp_path / "runs"), "--quiet", "--run-name", "pf")
    d = run_dir(tmp_path / "runs")
    sc = parse_scenario(open(f).read())
    sent = inprocess_bytes(sc, "pf")
    got = raw_messages(d / "run.mcap")
    keys = [f"fleet/pf/ship/{s}/{k}" for s in sc.ship_ids for k in ("state", "cmd", "guidance", "feedback")]
    for key in [*keys, "fleet/pf/leader"]:
        assert len(got[key]) == 2001, key
        assert got[key] == sent[key], key
    assert "leader" in summary(d)["pids"]
    assert summary(d)["formation"]["strategy"] == "path_following"


@pytest.mark.timeout(600)
def test_leader_kill_every_vessel_falls_back_in_sync_and_a_restart_rebuilds_from_the_median(tmp_path):
    text = (ROOT / "scenarios" / "leader_kill_restart.toml").read_text().replace("duration = 200.0", "duration = 60.0")
    f = tmp_path / "lkr.toml"
    f.write_text(text)
    sc = parse_scenario(text)
    fleet("run", str(f), "--out", str(tmp_path / "runs"), "--quiet", "--run-name", "lkr")
    got = raw_messages(run_dir(tmp_path / "runs") / "run.mcap")
    lost = run_events(got, "lkr", "leader_lost")
    assert sorted(e["ship"] for e in lost) == [1, 2, 3]
    # lockstep: the kill at 20 s (step 2000) lands before the plant sends state(2000), once the
    # leader's token is gone, so every vessel's last answer with the leader is to step 1999
    assert {e["step"] for e in lost} == {1999}
    guid = {s: decoded(got, f"fleet/lkr/ship/{s}/guidance") for s in (1, 2, 3)}
    fb = {s: decoded(got, f"fleet/lkr/ship/{s}/feedback") for s in (1, 2, 3)}
    for k in range(6001):  # one virtual leader for all, to the bit, all run long
        assert guid[1][k]["varpi_1"] == guid[2][k]["varpi_1"] == guid[3][k]["varpi_1"], k
        assert fb[1][k]["U"] == fb[2][k]["U"] == fb[3][k]["U"], k
    (rb,) = run_events(got, "lkr", "leader_rebuilt")
    k0, k1 = 2000, rb["detail"]["from_step"]  # k0: the first step answered without the leader
    k_back = rb["detail"]["step"]  # its first broadcast: a step ahead, carried forward open-loop
    assert 4000 <= k1 < 4600 and k_back > k1  # restarted at 40 s; rebuilt from the first round it heard
    # Without the leader, U relaxes to U_1 as the open-loop ODE says: U_1 - (U_1 - U_0) e^{-k_L t}
    U_1, k_L, dt = sc.leader.speed, sc.formation.speed_rate, sc.timing.dt
    lead = {x["step"]: x for x in decoded(got, "fleet/lkr/leader")}
    last = max(k for k in lead if k < k0)
    U0 = lead[last]["U"]
    assert U0 < 0.99 * U_1  # the leader was slowed when it died: the fallback has something to show
    for k in range(last + 1, k_back, 50):
        expect = U_1 - (U_1 - U0) * math.exp(-k_L * (k - last) * dt)
        assert abs(fb[1][k]["U"] - expect) < 1e-9, k
    # the rebuild: the median of the members' copies of that step, as recorded on their feedback
    copies = {c[0]: (c[1], c[2]) for c in rb["detail"]["copies"]}
    assert copies == {s: (fb[s][k1]["varpi_1"], fb[s][k1]["U"]) for s in (1, 2, 3)}
    assert statistics.median(c[0] for c in copies.values()) == fb[1][k1]["varpi_1"]
    # its first broadcast is what every vessel holds at that step, so they take it back together
    assert lead[k_back]["varpi_1"] == fb[1][k_back]["varpi_1"] and lead[k_back]["U"] == fb[1][k_back]["U"]
    assert all(e["step"] == k_back for e in run_events(got, "lkr", "leader_back"))
    assert sorted(e["ship"] for e in run_events(got, "lkr", "leader_back")) == [1, 2, 3]


@pytest.mark.timeout(900)
def test_a_killed_member_leaves_at_once_and_the_leader_returns_to_U_1(tmp_path):
    # The shipped run with its faults brought forward: ship 3 limited from 10 s (not 60 s) and killed
    # at 40 s (not 120 s), when it holds the leader back as much (U about 0.44 U_1, against 0.46 in
    # the shipped run); then 30 s past the kill: U is back within 1 % of U_1 about 10 s after it
    text = (ROOT / "scenarios" / "tradeoff_path_following_kill.toml").read_text()
    text = text.replace("t = 60.0", "t = 10.0").replace("t = 120.0", "t = 40.0")
    src = tmp_path / "kl.toml"
    src.write_text(text)
    sc = parse_scenario(text)
    fleet("run", str(src), "--out", str(tmp_path / "runs"), "--quiet", "--run-name", "kl", "--duration", "70")
    got = raw_messages(run_dir(tmp_path / "runs") / "run.mcap")
    lead = decoded(got, "fleet/kl/leader")
    (drop,) = run_events(got, "kl", "leader_member_dropped")
    assert drop["ship"] == 3
    k_kill = fault_step(40.0, sc.timing.dt)
    first_without = next(x["step"] for x in lead if x["step"] > 1000 and 3 not in x["members"])
    # lockstep: the plant publishes the kill's step only once the token is gone, so the leader's very
    # next broadcast is without ship 3
    assert k_kill <= first_without <= k_kill + 2
    U_1, k_L, dt = sc.leader.speed, sc.formation.speed_rate, sc.timing.dt
    U_kill = lead[k_kill]["U"]
    assert U_kill < 0.6 * U_1  # the laggard held the leader back: its death has something to show
    # U* = U_1 once no member lags; U then relaxes at k_L: within 0.95 U_1 after ln((U_1 - U)/(0.05 U_1))/k_L,
    # plus 2 s for the lag of ships 1-2, which closed up behind ship 3's collaborator
    t95 = math.log((U_1 - U_kill) / (0.05 * U_1)) / k_L
    k95 = next(x["step"] for x in lead if x["step"] > k_kill and x["U"] >= 0.95 * U_1)
    assert (k95 - k_kill) * dt <= t95 + 2.0
    assert lead[-1]["U"] > 0.99 * U_1
    assert min(x["U"] for x in lead) >= (1 - sc.formation.kappa) * U_1


LINK_FAULTS = '''
[[faults]]
kind = "feedback_loss"
ship = 3
t = 5.0
duration = 10.0
probability = 0.5
seed = 3

[[faults]]
kind = "leader_loss"
ship = 2
t = 8.0
duration = 10.0
probability = 0.3
seed = 5

[[faults]]
kind = "leader_delay"
ship = 1
t = 12.0
duration = 5.0
delay_ms = 50.0

[[faults]]
kind = "feedback_delay"
ship = 2
t = 14.0
duration = 5.0
delay_ms = 30.0
'''


def _expected_losses(times, t0, dur, p, seed):
    """An independent draw: one uniform number per message in the window, in order, from the seed."""
    import random

    rng = random.Random(seed)
    return sum(1 for t in times if t0 <= t < t0 + dur and rng.random() < p)


@pytest.mark.timeout(600)
def test_seeded_link_faults_count_exactly_and_lockstep_still_equals_inprocess(tmp_path):
    f = paper_scenario(tmp_path, 25.0, PF + LINK_FAULTS, name="lf")
    fleet("run", f, "--out", str(tmp_path / "runs"), "--quiet", "--run-name", "lf")
    d = run_dir(tmp_path / "runs")
    sc = parse_scenario(open(f).read())
    sent = inprocess_bytes(sc, "lf")
    got = raw_messages(d / "run.mcap")
    keys = [f"fleet/lf/ship/{s}/{k}" for s in sc.ship_ids for k in ("state", "cmd", "guidance", "feedback")]
    for key in [*keys, "fleet/lf/leader"]:
        assert got[key] == sent[key], key
    counts = node_counts(d)
    fb_t = [x["t"] for x in decoded(got, "fleet/lf/ship/3/feedback")]
    lead_t = [x["t"] for x in decoded(got, "fleet/lf/leader")]
    links = counts["leader"]["feedback_links"]
    assert links["dropped"] == {"3": _expected_losses(fb_t, 5.0, 10.0, 0.5, 3)}
    assert links["delayed"] == {"2": sum(1 for t in fb_t if 14.0 <= t < 19.0)}
    assert counts["vessel-2"]["leader_links"]["dropped"] == {"2": _expected_losses(lead_t, 8.0, 10.0, 0.3, 5)}
    assert counts["vessel-1"]["leader_links"]["delayed"] == {"1": sum(1 for t in lead_t if 12.0 <= t < 17.0)}
    assert 0 < links["dropped"]["3"] < 1000  # the faults did act


@pytest.mark.timeout(600)
def test_a_frozen_member_leaves_at_its_lease_and_comes_back_after_the_thaw(tmp_path):
    f = paper_scenario(tmp_path, 30.0, PF + '\n[[faults]]\nkind = "freeze"\nship = 2\nt = 10.0\nduration = 5.0\n',
                       name="fz")
    fleet("run", f, "--out", str(tmp_path / "runs"), "--quiet", "--run-name", "fz")
    got = raw_messages(run_dir(tmp_path / "runs") / "run.mcap")
    drops = [e for e in run_events(got, "fz", "leader_member_dropped") if e["ship"] == 2]
    back = [e for e in run_events(got, "fz", "leader_member_included") if e["ship"] == 2]
    assert drops, "the frozen member was never dropped"
    # at its lease: its token goes when its session's lease (LEASE_MS, 1 s) runs out, or the leader's
    # own MEMBER_LEASE_S without feedback (checked when a step's deadline passes) comes first; never
    # sooner than most of a lease (a session's keep-alives come every quarter lease)
    from launch.leader_node import MEMBER_LEASE_S
    from launch.zsession import LEASE_MS

    (frozen,) = [e for e in run_events(got, "fz", "fault_applied") if e["detail"]["action"] == "freeze"]
    after = drops[0]["detail"]["wall"] - frozen["detail"]["wall"]
    deadline_s = parse_scenario(open(f).read()).timing.deadline_ms / 1000.0
    assert 0.5 * LEASE_MS / 1000.0 <= after <= MEMBER_LEASE_S + deadline_s + 0.5, after
    assert len(back) >= 2  # in at the start, and again after the thaw
    lead = decoded(got, "fleet/fz/leader")
    # the formation went on without it: broadcasts without ship 2 during the freeze, with it at the end
    assert any(2 not in x["members"] for x in lead if 1000 < x["step"] < 1500)
    assert 2 in lead[-1]["members"]
