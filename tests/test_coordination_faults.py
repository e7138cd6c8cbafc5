"""Faults on the coordination of strategic path following in real processes: link faults in
realtime (every broadcast through its ship's link once), a frozen leader in lockstep, and the
composition error of a formation that loses a member."""

import json
import math
import re

import numpy as np
import pytest
from fleetrun import (
    decoded,
    fleet,
    node_counts,
    paper_scenario,
    realtime_run,
    run_dir,
    run_events,
    skip_unless_kept_up,
    summary,
)

from fleet.scenario_toml import parse_scenario
from logging_tools.mcap_io import raw_messages

PF = '\n[formation]\nstrategy = "path_following"\n'
HALF = 1e-9  # a fault window [t, t + duration) in simulation time, as fleet/links.py judges it


def _p1(varpi_1: float) -> tuple[float, float]:
    """The paper's path, x = 10 sin(0.1 w), y = w (docs/guided-law.md section 6), written out."""
    return 10.0 * math.sin(0.1 * varpi_1), varpi_1


RT_LINKS = '''
[comms]
range = 6.0

[[faults]]
kind = "leader_loss"
ship = 2
t = 2.0
duration = 3.0
probability = 1.0
seed = 1
'''
LOSS_T0, LOSS_T1, RANGE = 2.0, 5.0, 6.0


@pytest.mark.timeout(240)  # a 7 s realtime run (the launcher is given 120 s)
def test_realtime_leader_loss_and_range_judge_every_broadcast_once(tmp_path):
    # Ship 2 starts 4.5 m from p_1(0) and closes on its slot at p_1 (slot 0): always in range; ships 1
    # and 3 start 7.6 m and 7.1 m away (beyond 6 m) and reach their slots 2.8 m away.
    f = paper_scenario(tmp_path, 7.0, PF + RT_LINKS, name="rtl", mode="realtime")
    sc = parse_scenario(open(f).read())
    realtime_run(tmp_path / "runs", f, "--quiet", "--run-name", "rtl")
    skip_unless_kept_up(summary(run_dir(tmp_path / "runs")))  # broadcasts judged on the wall clock
    _check_realtime_links(sc, run_dir(tmp_path / "runs"))


def _check_realtime_links(sc, d):
    got = raw_messages(d / "run.mcap")
    counts = node_counts(d)
    lead = {x["step"]: x for x in decoded(got, "fleet/rtl/leader")}
    assert len(lead) > 600  # the leader broadcast (nearly) every step of the 7 s
    fb = {s: {x["step"]: x for x in decoded(got, f"fleet/rtl/ship/{s}/feedback")} for s in (1, 2, 3)}
    state = {s: {x["step"]: x for x in decoded(got, f"fleet/rtl/ship/{s}/state")} for s in (1, 2, 3)}

    # leader_loss with probability 1: every broadcast of the window that reached vessel 2 is lost on its
    # link, once (the recorder heard the same broadcasts), none outside it, and no other ship loses any
    in_window = sum(1 for x in lead.values() if LOSS_T0 - HALF <= x["t"] < LOSS_T1 - HALF)
    assert counts["vessel-2"]["leader_links"]["dropped"] == {"2": in_window}
    for s in (1, 3):
        assert counts[f"vessel-{s}"]["leader_links"]["dropped"] == {}

    # Through the window vessel 2 dead-reckons from the last broadcast before it, U* held at that
    # broadcast's target: U = U* + (U_0 - U*) e^{-k_L t} (the leader's speed ODE, closed form)
    k_L, dt = sc.formation.speed_rate, sc.timing.dt
    k0 = max(k for k in lead if lead[k]["t"] < LOSS_T0 - HALF)
    U0, Us = lead[k0]["U"], lead[k0]["U_target"]
    k_a, k_b = int(round(LOSS_T0 / dt)) + 20, int(round(LOSS_T1 / dt))  # 0.2 s in: k0 has surely arrived
    window = [k for k in range(k_a, k_b) if k in fb[2]]
    assert len(window) > 200
    for k in window:
        expect = Us + (U0 - Us) * math.exp(-k_L * (k - k0) * dt)
        assert abs(fb[2][k]["U"] - expect) < 1e-9, k
    # ... while the leader itself changed its target (so the copy is not the broadcast: the check bites)
    assert max(abs(lead[k]["U"] - fb[2][k]["U"]) for k in window if k in lead) > 100 * 1e-9
    # After the window it takes the broadcasts again: its copy is a broadcast at most 0.25 s old (the
    # leader's own period is 10 ms) carried forward, within twice what the leader's speed can change
    # over that, |dU/dt| <= k_L kappa U_1 ...
    slack = 2 * k_L * sc.formation.kappa * sc.leader.speed * 0.25
    after = [k for k in range(int(round((LOSS_T1 + 0.5) / dt)), max(fb[2])) if k in fb[2] and k in lead]
    assert len(after) > 100
    assert max(abs(lead[k]["U"] - fb[2][k]["U"]) for k in after) <= slack
    # ... and where the broadcast of the step itself was in before the state, it is that broadcast
    # to the bit: at some step after the window, at none inside it
    def same(k):
        return fb[2][k]["U"] == lead[k]["U"] and fb[2][k]["varpi_1"] == lead[k]["varpi_1"]

    assert not any(same(k) for k in window if k in lead)
    assert any(same(k) for k in after)

    # Range, feedback direction: each feedback carries the ship's position and its copy of varpi_1,
    # so the leader's count is exact: the ones farther than the range from p_1
    fl = counts["leader"]["feedback_links"]
    for s in (1, 2, 3):
        far = sum(1 for x in fb[s].values() if math.dist(x["p"], _p1(x["varpi_1"])) > RANGE)
        assert fl["out_of_range"].get(str(s), 0) == far, s
    assert fl["out_of_range"].get("2", 0) == 0 and fl["out_of_range"]["1"] > 0 and fl["out_of_range"]["3"] > 0
    # Range, leader direction: a broadcast of step j is judged as it arrives, with the ship where it last
    # was (a state of a step in [j - 50, j]: the broadcast is at most 0.5 s late, the ship's state not
    # newer than the broadcast's step plus one). Surely out: out of range at all of those.
    for s in (1, 3):
        sure_out = sure_in = 0
        for j, x in lead.items():
            dists = [math.dist(state[s][i]["eta"][:2], _p1(x["varpi_1"])) for i in range(j - 50, j + 2)
                     if i in state[s]]
            if len(dists) == 52:
                sure_out += all(r > RANGE for r in dists)
                sure_in += all(r <= RANGE for r in dists)
        cut = counts[f"vessel-{s}"]["leader_links"]["out_of_range"][str(s)]
        assert sure_out > 0
        assert sure_out <= cut <= len(lead) - sure_in, s


def _chi_1(varpi_1: np.ndarray) -> np.ndarray:
    """The course of the paper's path, x = 10 sin(0.1 w), y = w: atan2(y', x') = atan2(1, cos(0.1 w))."""
    return np.arctan2(1.0, np.cos(0.1 * varpi_1))


def _pair_error(eta_i, eta_j, slot_i, slot_j, chi):
    """|(p_i - p_j) - R(chi_1)(eps_f,i - eps_f,j)| at each step, written out."""
    ds, de = slot_i[0] - slot_j[0], slot_i[1] - slot_j[1]
    return np.hypot(eta_i[:, 0] - eta_j[:, 0] - (np.cos(chi) * ds - np.sin(chi) * de),
                    eta_i[:, 1] - eta_j[:, 1] - (np.sin(chi) * ds + np.cos(chi) * de))


@pytest.mark.timeout(300)
def test_a_killed_member_leaves_the_composition_error_from_the_step_it_is_dropped(tmp_path):
    import rerun as rr

    from fleet.metrics import composition_error, run_leader
    from logging_tools.mcap_io import read_run
    from logging_tools.replay import whole_formation_layers

    f = paper_scenario(tmp_path, 16.0, PF + '\n[[faults]]\nkind = "kill"\nship = 3\nt = 8.0\n', name="ck")
    sc = parse_scenario(open(f).read())
    fleet("run", f, "--out", str(tmp_path / "runs"), "--quiet", "--run-name", "ck")
    d = run_dir(tmp_path / "runs")
    got = raw_messages(d / "run.mcap")
    (drop,) = run_events(got, "ck", "leader_member_dropped")
    assert drop["ship"] == 3 and 800 <= drop["step"] <= 802  # the kill at 8 s; the leader drops it at once
    k_out = drop["step"]
    n = sc.steps + 1
    eta = {s: np.array([x["eta"] for x in decoded(got, f"fleet/ck/ship/{s}/state")]) for s in (1, 2, 3)}
    assert all(len(e) == n for e in eta.values())  # the dead ship's hull is still simulated (and drifts)
    lead = {x["step"]: x["varpi_1"] for x in decoded(got, "fleet/ck/leader")}
    w1 = np.array([lead[k] for k in range(n)])  # lockstep: a broadcast every step
    chi = _chi_1(w1)
    slot = {s: sc.ship(s).slot for s in (1, 2, 3)}
    pair = {(i, j): _pair_error(eta[i], eta[j], slot[i], slot[j], chi) for i, j in ((1, 2), (1, 3), (2, 3))}
    every = np.maximum.reduce(list(pair.values()))
    expect = np.where(np.arange(n) < k_out, every, pair[(1, 2)])  # ship 3 out of the pairs from k_out
    # the dead hull drifts: counting it would give another figure (so the checks below bite)
    assert every[-1] > pair[(1, 2)][-1] + 0.1

    data = read_run(d / "run.mcap", quiet=True)
    leader, leader_U = run_leader(sc, data.leader, n)
    ce = composition_error(sc, leader, {s: data.ships[s].eta[:, :2] for s in (1, 2, 3)}, np.arange(n), data.events)
    np.testing.assert_allclose(ce, expect, rtol=0, atol=1e-9)
    # the report (summary.json) and the replay's series are the same function's
    fm = json.loads((d / "summary.json").read_text())["formation"]
    assert fm["composition_error_final_m"] == pytest.approx(pair[(1, 2)][-1], abs=1e-9)
    assert fm["composition_error_max_m"] == pytest.approx(expect.max(), abs=1e-9)
    (layer,) = [x for x in whole_formation_layers(rr.RecordingStream("ck-test"), rr, data, leader, leader_U, n - 1)
                if x.entity == "/formation/composition"]
    np.testing.assert_allclose(layer.fields["scalars"], expect, rtol=0, atol=1e-9)
    # ... and the figure's dashed line: its last point, read back through the panel's log axis
    from logging_tools.figure import run_svg

    svg = run_svg(data)
    ax = dict(re.findall(r'data-(log-lo|log-hi|y|h)="([^"]+)"', svg[svg.index('<g id="errors"'):])[:4])
    pts = re.search(r'<polyline id="composition"[^>]* points="([^"]+)"', svg).group(1).split()
    y_last = float(pts[-1].split(",")[1])
    lo, hi, y0, h = float(ax["log-lo"]), float(ax["log-hi"]), float(ax["y"]), float(ax["h"])
    assert 10.0 ** (lo + (y0 + h - y_last) / h * (hi - lo)) == pytest.approx(pair[(1, 2)][-1], rel=1e-3)

    # After the kill the composition is bounded by the living members' own formation errors
    # (triangle inequality: |(p_1 - p_2) - R(eps_1 - eps_2)| <= e_1 + e_2, e_i = |R^T(p_i - p_1) - eps_i|)
    def slot_error(s):
        p1 = np.stack([10.0 * np.sin(0.1 * w1), w1], axis=1)
        dx, dy = (eta[s][:, :2] - p1).T
        c, sn = np.cos(chi), np.sin(chi)
        return np.hypot(c * dx + sn * dy - slot[s][0], -sn * dx + c * dy - slot[s][1])

    bound = slot_error(1) + slot_error(2)
    assert np.all(ce[k_out:] <= bound[k_out:] + 1e-9)


@pytest.mark.timeout(30)
def test_membership_follows_the_events_of_the_strategy_and_a_member_re_enters_when_it_rejoins():
    from fleetrun import PAPER

    from fleet import messages as m
    from fleet.metrics import composition_error, membership

    def ev(kind, ship, step):
        return m.Event(m.SCHEMA_VERSION, step * 0.01, kind, ship, "", step)

    steps = np.arange(10)
    pf = parse_scenario(PAPER + PF)
    events = [ev("member_lost", 3, 2), ev("leader_member_dropped", 3, 3), ev("member_rejoined", 3, 5),
              ev("leader_member_included", 3, 7)]
    # path following: the leader's membership; the plant's own events do not move it
    assert membership(pf, events, steps)[3].tolist() == [1, 1, 1, 0, 0, 0, 0, 1, 1, 1]
    assert membership(pf, events, steps)[1].all()
    # trajectory tracking (no leader): the plant's
    tt = parse_scenario(PAPER)
    assert membership(tt, events, steps)[3].tolist() == [1, 1, 0, 0, 0, 1, 1, 1, 1, 1]
    # the leader held at varpi_1 = 0, where the paper's path heads atan2(1, cos 0) = 45 deg; ships 1-2
    # in their slots, ship 3 off its own by 5 m east: the composition is 5 m exactly while it is a member
    w1 = np.zeros(10)
    chi = math.atan2(1.0, 1.0)
    c, s = math.cos(chi), math.sin(chi)
    slot_pos = {i: np.array([c * pf.ship(i).slot[0] - s * pf.ship(i).slot[1],
                             s * pf.ship(i).slot[0] + c * pf.ship(i).slot[1]]) for i in (1, 2, 3)}
    pos = {i: np.tile(slot_pos[i], (10, 1)) for i in (1, 2, 3)}
    pos[3] = pos[3] + [0.0, 5.0]
    ce = composition_error(pf, w1, pos, steps, events)
    np.testing.assert_allclose(ce, [5, 5, 5, 0, 0, 0, 0, 5, 5, 5], atol=1e-12)
    np.testing.assert_allclose(composition_error(pf, w1, pos), 5.0, atol=1e-12)  # no events: all count


LEADER_FREEZE = '\n[[faults]]\nkind = "freeze"\ntarget = "leader"\nt = 5.0\nduration = 4.0\n'


@pytest.mark.timeout(300)
def test_a_frozen_leader_every_vessel_falls_back_in_sync_and_takes_the_leader_again_after_the_thaw(tmp_path):
    f = paper_scenario(tmp_path, 14.0, PF + LEADER_FREEZE, name="lfz")
    sc = parse_scenario(open(f).read())
    fleet("run", f, "--out", str(tmp_path / "runs"), "--quiet", "--run-name", "lfz")
    got = raw_messages(run_dir(tmp_path / "runs") / "run.mcap")
    dt, U_1, k_L = sc.timing.dt, sc.leader.speed, sc.formation.speed_rate
    k_freeze, k_thaw = int(round(5.0 / dt)), int(round(9.0 / dt))
    lost = run_events(got, "lfz", "leader_lost")
    assert sorted(e["ship"] for e in lost) == [1, 2, 3]
    # lockstep: each step waits at most the deadline (0.5 s) for the leader while its token is there,
    # and a frozen process's token goes within about one lease (1 s) of the freeze: a few steps at most.
    # Each vessel hears the token go on its own; on a loaded machine not always during the same step
    k_lost = max(e["step"] for e in lost)
    assert all(k_freeze <= e["step"] <= k_freeze + 6 for e in lost), lost
    back = run_events(got, "lfz", "leader_back")
    assert sorted(e["ship"] for e in back) == [1, 2, 3]
    (k_back,) = {e["step"] for e in back}
    assert k_back > k_thaw  # the fallback lasts until the thaw at least
    # thawed, the leader finds the fleet far past its own step and rejoins as a restarted one does:
    # rebuilt from the members' copies, its first broadcast a step ahead
    (behind,) = run_events(got, "lfz", "leader_left_behind")
    assert behind["detail"]["fleet_at"] >= k_thaw
    (rb,) = run_events(got, "lfz", "leader_rebuilt")
    assert rb["detail"]["step"] == k_back
    n = sc.steps + 1
    guid = {s: decoded(got, f"fleet/lfz/ship/{s}/guidance") for s in (1, 2, 3)}
    fb = {s: decoded(got, f"fleet/lfz/ship/{s}/feedback") for s in (1, 2, 3)}
    assert all(len(guid[s]) == len(fb[s]) == n for s in (1, 2, 3))
    for k in range(n):  # one virtual leader for all, to the bit, throughout
        assert guid[1][k]["varpi_1"] == guid[2][k]["varpi_1"] == guid[3][k]["varpi_1"], k
        assert fb[1][k]["U"] == fb[2][k]["U"] == fb[3][k]["U"], k
    lead = {x["step"]: x for x in decoded(got, "fleet/lfz/leader")}
    assert not any(k_lost < k < k_back for k in lead)  # no stale broadcast from the thawed leader
    # the fallback is the paper's open-loop leader from the last broadcast before the freeze:
    # U* = U_1, so U = U_1 - (U_1 - U_0) e^{-k_L t}
    base = max(k for k in lead if k <= k_freeze)
    U0 = lead[base]["U"]
    assert U0 < 0.99 * U_1  # the leader was slowed for the assembling fleet: the fallback shows
    for k in range(k_lost + 1, k_back):
        assert abs(fb[1][k]["U"] - (U_1 - (U_1 - U0) * math.exp(-k_L * (k - base) * dt))) < 1e-9, k
    # after the thaw every vessel takes the leader again: its broadcast of each step, to the bit
    for k in range(k_back, n):
        assert (fb[1][k]["varpi_1"], fb[1][k]["U"]) == (lead[k]["varpi_1"], lead[k]["U"]), k


BAD_COORDINATION_FAULTS = {
    # every coordination fault's fields, each with the error naming it
    "leader_loss probability": ('kind = "leader_loss"\nship = 1\nt = 1.0\nduration = 1.0\nprobability = 1.5',
                                r"\$\.faults\[0\]\.probability: must be in \[0, 1\], got 1\.5"),
    "feedback_loss probability": ('kind = "feedback_loss"\nship = 1\nt = 1.0\nduration = 1.0\nprobability = -0.1',
                                  r"\$\.faults\[0\]\.probability: must be in \[0, 1\], got -0\.1"),
    "leader_delay delay": ('kind = "leader_delay"\nship = 1\nt = 1.0\nduration = 1.0\ndelay_ms = 0.0',
                           r"\$\.faults\[0\]\.delay_ms: must be > 0"),
    "feedback_delay delay": ('kind = "feedback_delay"\nship = 2\nt = 1.0\nduration = 1.0\ndelay_ms = -5.0',
                             r"\$\.faults\[0\]\.delay_ms: must be > 0"),
    "leader_loss unknown ship": ('kind = "leader_loss"\nship = 9\nt = 1.0\nduration = 1.0\nprobability = 0.5',
                                 r"\$\.faults\[0\]\.ship: no ship with id 9"),
    "feedback_delay duration": ('kind = "feedback_delay"\nship = 1\nt = 1.0\nduration = 0.0\ndelay_ms = 5.0',
                                r"\$\.faults\[0\]\.duration: must be > 0"),
    "leader_loss past the end": ('kind = "leader_loss"\nship = 1\nt = 500.0\nduration = 1.0\nprobability = 0.5',
                                 r"\$\.faults\[0\]\.t: must be within the run"),
    "leader_loss no probability": ('kind = "leader_loss"\nship = 1\nt = 1.0\nduration = 1.0',
                                   r"missing required field `probability` - at `\$\.faults\[0\]`"),
    "leader freeze with a ship": ('kind = "freeze"\ntarget = "leader"\nship = 1\nt = 1.0\nduration = 1.0',
                                  r"\$\.faults\[0\]\.ship: a fault with target = \"leader\" takes no `ship`"),
    "unknown target": ('kind = "kill"\ntarget = "plant"\nt = 1.0', r"Invalid enum value 'plant'.*target"),
    "leader restart without kill": ('kind = "restart"\ntarget = "leader"\nt = 1.0',
                                    r"restart of the leader without an earlier kill"),
}


@pytest.mark.timeout(30)
@pytest.mark.parametrize("case", BAD_COORDINATION_FAULTS)
def test_a_bad_coordination_fault_names_its_field(case):
    from fleetrun import PAPER

    from fleet.scenario import ScenarioError

    body, pattern = BAD_COORDINATION_FAULTS[case]
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(PAPER + PF + "\n[[faults]]\n" + body + "\n", "bad.toml")
    assert re.search(pattern, str(exc.value)), str(exc.value)
    assert str(exc.value).startswith("bad.toml")


@pytest.mark.timeout(30)
@pytest.mark.parametrize("body", ['kind = "leader_loss"\nship = 1\nt = 1.0\nduration = 1.0\nprobability = 0.5',
                                  'kind = "feedback_delay"\nship = 1\nt = 1.0\nduration = 1.0\ndelay_ms = 5.0',
                                  'kind = "freeze"\ntarget = "leader"\nt = 1.0\nduration = 1.0'])
def test_a_coordination_fault_without_a_leader_is_refused(body):
    from fleetrun import PAPER

    from fleet.scenario import ScenarioError

    with pytest.raises(ScenarioError, match=r"\$\.faults\[0\]\.(kind|target): .*path_following"):
        parse_scenario(PAPER + "\n[[faults]]\n" + body + "\n", "bad.toml")


@pytest.mark.timeout(300)
def test_hostile_leader_and_feedback_payloads_are_counted_and_the_run_equals_a_clean_one(tmp_path):
    """While a path-following run goes, a side session sends every hostile payload of the two new
    kinds on their keys (the leader's broadcast, every ship's feedback) and a feedback of ship 2 on
    ship 1's key. Every node counts and drops each one, and every state, command, guidance,
    feedback and leader message equals the in-process engine's clean run."""
    import os

    from fleetrun import inprocess_bytes, publish_once_under_way, run_with_side_session
    from test_hostile_input import hostile_payloads

    from fleet import messages as m
    from launch.runinfo import node_counts as counts_of

    f = paper_scenario(tmp_path, 12.0, PF, name="hostile_pf")
    sc = parse_scenario(open(f).read())
    run = f"hpf{os.getpid()}"
    keys = m.Keys(run)
    bad_leader = list(hostile_payloads("leader").values())
    bad_fb = list(hostile_payloads("feedback").values())
    sent = [(keys.leader, b) for b in bad_leader] + [(keys.feedback(s), b) for s in sc.ship_ids for b in bad_fb]
    forged = m.encode(m.Feedback(1, 2, 5, 0.05, -50.0, 0.0, 0.0, 0.25, (0.0, 0.0)))  # ship 2's, on ship 1's key
    sent.append((keys.feedback(1), forged))

    act = publish_once_under_way(sent, before=sc.steps - 200)  # the whole attack while the run goes on

    run_with_side_session([f, "--node-mode", "client"], tmp_path / "runs", run, act)
    d = run_dir(tmp_path / "runs")
    hostile = {data for _, data in sent}
    got = raw_messages(d / "run.mcap")
    clean = inprocess_bytes(sc, run)
    keys_clean = [f"fleet/{run}/ship/{s}/{k}" for s in sc.ship_ids for k in ("state", "cmd", "guidance", "feedback")]
    for key in [*keys_clean, f"fleet/{run}/leader"]:
        assert [b for b in got[key] if b not in hostile] == clean[key], key
    counts = counts_of(d / "logs")
    for s in sc.ship_ids:  # every vessel hears the leader's key: each bad broadcast counted once
        by = counts[f"vessel-{s}"]["bad_by_reason"]
        assert sum(v for k, v in by.items() if k.startswith("leader/")) == len(bad_leader), by
    lead_bad = counts["leader"]["bad"]
    assert sum(lead_bad.values()) == len(bad_fb) * len(sc.ship_ids) + 1, lead_bad
    assert lead_bad["wrong_key"] == 1


@pytest.mark.timeout(240)  # an 8 s realtime run (the launcher is given 120 s)
def test_realtime_a_thawed_leader_rejoins_and_every_vessel_takes_it_back_at_one_step(tmp_path):
    # frozen 3 s of the wall clock: longer than its token's lease (the vessels fall back) and than a
    # member's lease (the leader knows it was stopped)
    faults = '\n[[faults]]\nkind = "freeze"\ntarget = "leader"\nt = 2.0\nduration = 3.0\n'
    f = paper_scenario(tmp_path, 8.0, PF + faults, name="rlfz", mode="realtime")
    sc = parse_scenario(open(f).read())
    realtime_run(tmp_path / "runs", f, "--quiet", "--run-name", "rlfz")
    skip_unless_kept_up(summary(run_dir(tmp_path / "runs")))  # leases and fall-backs on the wall clock
    got = raw_messages(run_dir(tmp_path / "runs") / "run.mcap")
    dt = sc.timing.dt
    lost = run_events(got, "rlfz", "leader_lost")
    assert sorted(e["ship"] for e in lost) == [1, 2, 3]
    assert all(2.0 / dt <= e["step"] <= 2.0 / dt + 200 for e in lost)  # within about a lease of the freeze
    (rb,) = run_events(got, "rlfz", "leader_rebuilt")
    (behind,) = run_events(got, "rlfz", "leader_left_behind")
    assert behind["detail"]["stale_step"] < rb["detail"]["from_step"]
    k_back = rb["detail"]["step"]
    back = run_events(got, "rlfz", "leader_back")
    # the rebuilt broadcast is of a step ahead, held by each vessel until its step: all back at that step
    assert sorted(e["ship"] for e in back) == [1, 2, 3] and {e["step"] for e in back} == {k_back}
    assert 5.0 / dt < k_back < sc.steps
    lead = {x["step"]: x for x in decoded(got, "fleet/rlfz/leader")}
    k_lost = min(e["step"] for e in lost)
    assert not any(k_lost < k < k_back for k in lead)  # the thawed leader's stale state never went out
    for s in (1, 2, 3):  # and each took that very broadcast
        fb = {x["step"]: x for x in decoded(got, f"fleet/rlfz/ship/{s}/feedback")}
        assert (fb[k_back]["varpi_1"], fb[k_back]["U"]) == (lead[k_back]["varpi_1"], lead[k_back]["U"])
