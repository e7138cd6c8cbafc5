"""The step machines of the plant, a vessel and the leader, driven by hand: no clock, no thread, no
network. Each input is typed (a decoded message, a token change, an order's acknowledgement, a
deadline); each expectation is worked out here from the rules, not read off the machine."""

from __future__ import annotations

import math

import pytest
from conftest import ROOT

from fleet import messages as m
from fleet.faults import fault_step, lease_steps, steps_held
from fleet.leader_machine import REJOIN_STEPS, LeaderMachine
from fleet.scenario_toml import parse_scenario
from fleet.topics import KeyBudget
from fleet.vessel_machine import VesselMachine
from launch.inprocess import run_inprocess
from plant.machine import PlantMachine

pytestmark = pytest.mark.timeout(120)
PAPER = (ROOT / "scenarios" / "paper.toml").read_text()
PF = '\n[formation]\nstrategy = "path_following"\n'
V = m.SCHEMA_VERSION


def scenario(extra: str = "", duration: float = 5.0):
    return parse_scenario(PAPER.replace("duration = 200.0", f"duration = {duration}") + extra)


def cmd(ship: int, step: int, tau=(1.0, 2.0, 0.5)) -> m.Command:
    return m.Command(V, ship, step, step * 0.01, tau)


def kinds(outs, topic="events"):
    return [(o.msg.kind, o.msg.ship, o.msg.step) for o in outs if o.topic == topic]


def up(pm: PlantMachine, *ships: int) -> None:
    for s in ships:
        pm.token("vessel", str(s), True)
    pm.take()


# -- the plant --------------------------------------------------------------------------------------
def test_the_plant_publishes_every_state_then_waits_for_every_live_member_and_holds_a_silent_ones_thrust():
    sc = scenario()
    pm = PlantMachine(sc)
    up(pm, 1, 2, 3)
    pm.publish()
    out = pm.take()
    assert [(o.topic, o.ship) for o in out] == [("state", 1), ("state", 2), ("state", 3), ("clock", None)]
    assert [list(o.msg.eta) for o in out[:3]] == [list(s.eta0) for s in sc.ships]
    assert pm.command(1, cmd(1, 0)) == "taken" and pm.command(2, cmd(2, 0, (3.0, 0.0, 0.0))) == "taken"
    assert not pm.complete()  # ship 3 has not answered
    assert pm.command(3, cmd(3, 0, (0.0, 0.0, 1.0))) == "taken" and pm.complete()
    assert pm.finish_step(lockstep=True) == [] and pm.take() == []  # nobody stale, nobody lost: no stats
    pm.advance()
    pm.publish()
    pm.take()
    pm.command(1, cmd(1, 1, (5.0, 0.0, 0.0)))
    assert pm.finish_step(lockstep=True) == [2, 3]  # 2 and 3 silent: stale, their thrust held
    out = pm.take()
    assert kinds(out) == [("stale", 2, 1), ("stale", 3, 1)]
    assert [list(r) for r in pm.core.tau] == [[5.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 0.0, 1.0]]


def test_a_ship_whose_command_key_overran_its_budget_is_not_waited_for_in_that_step_alone():
    # a member flooding its own command key: its step is stale at once (no deadline spent on it), the
    # others are waited for and applied as ever, and the next step waits for it again
    pm = PlantMachine(scenario())
    up(pm, 1, 2, 3)
    pm.publish()
    pm.take()
    pm.command(2, cmd(2, 0, (3.0, 0.0, 0.0)))
    pm.flooded(1)
    assert not pm.complete()  # ship 3 is still owed
    pm.flooded(99)  # no ship of the run: nothing
    pm.flooded(None)
    pm.command(3, cmd(3, 0, (0.0, 0.0, 1.0)))
    assert pm.complete()
    assert pm.finish_step(lockstep=True) == [1]
    assert kinds(pm.take()) == [("stale", 1, 0)]
    assert [list(r) for r in pm.core.tau] == [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    assert pm.counts()["flooded_steps"] == {"1": 1}
    pm.advance()
    pm.publish()
    pm.take()
    pm.command(2, cmd(2, 1))
    pm.command(3, cmd(3, 1))
    assert not pm.complete()  # a new step: ship 1 is owed again
    pm.flooded(1)
    assert pm.command(1, cmd(1, 1, (5.0, 0.0, 0.0))) == "taken"  # its answer got through after all
    assert pm.finish_step(lockstep=True) == [] and pm.counts()["flooded_steps"] == {"1": 1}
    assert "flooded_steps" not in PlantMachine(scenario()).counts()  # absent where nothing flooded


def test_a_key_budget_tells_a_keys_first_refusal_of_each_step():
    b = KeyBudget(["a", "b"], burst=2)
    assert b.judge("a") is None and b.judge("a") is None  # the burst
    assert b.judge("a") == 0 and b.judge("a") == -1 and b.judge("b") is None  # first refusal, then not
    b.step()
    assert b.judge("a") is None and b.judge("a") == 1 and b.judge("a") == -2
    assert b.dropped == 4 and not b.admit("a") and b.dropped == 5
    b.step()
    b.step()
    assert b.admit("a") and b.admit("a") and b.judge("a") == 3  # refilled by one a step, at most the burst


def test_the_plant_refuses_what_is_not_a_valid_answer_for_this_step_and_says_each_reason_once():
    pm = PlantMachine(scenario())
    up(pm, 1, 2, 3)
    pm.publish()
    pm.take()
    assert pm.command(2, cmd(1, 0)) is None  # ship 1's command on ship 2's key
    assert pm.command(2, cmd(1, 0)) is None
    assert pm.command(1, cmd(1, 1)) is None  # a step not published yet
    assert pm.command(1, cmd(1, 0, (1e9, 0.0, 0.0))) is None  # beyond any hull
    pm.bad_command("fleet/x/ship/1/cmd", "undecodable")
    assert pm.gate.bad["wrong_key"] == 2 and pm.gate.bad["future_step"] == 1
    assert pm.gate.bad["implausible_thrust"] == 1 and pm.gate.bad["undecodable"] == 1
    assert [k for k, *_ in kinds(pm.take())] == ["bad_message"] * 4  # once per reason
    assert not pm.got


def test_a_kill_lands_when_acknowledged_and_the_token_is_gone_and_the_member_gets_zero_thrust():
    sc = scenario('[[faults]]\nkind = "kill"\nship = 3\nt = 0.02\n')
    pm = PlantMachine(sc)
    up(pm, 1, 2, 3)
    for step in range(2):
        assert pm.due_orders() == []
        pm.publish()
        for s in (1, 2, 3):
            pm.command(s, cmd(s, step))
        pm.finish_step(lockstep=True)
        pm.advance()
    pm.take()
    (o,) = pm.due_orders()
    assert (o.action, o.ship, pm.step) == ("kill", 3, 2)
    assert kinds(pm.take()) == [("fault_due", 3, 2), ("fault", 3, 2)]
    assert not pm.landed(o)
    pm.ack("kill", 99)  # an order never given: void
    pm.ack("kill", o.index)
    assert not pm.landed(o)  # acknowledged, but its token is still up
    pm.token("vessel", "3", False)
    assert pm.landed(o) and kinds(pm.take()) == [("member_lost", 3, 2)]
    assert list(pm.core.tau[2]) == [0.0, 0.0, 0.0]
    pm.publish()
    pm.command(1, cmd(1, 2))
    pm.command(2, cmd(2, 2))
    assert pm.complete()  # a lost member is not waited for
    assert pm.command(3, cmd(3, 2)) is None and pm.gate.late_answers == 1  # its earlier life's answer


def test_a_frozen_members_token_lapses_on_its_lease_step_whatever_the_wall_clock_did():
    """deadline 500 ms, lease 1 s: the lapse lands during the 2nd step from the freeze's, after that
    step's states went out, even when the token went sooner; a thaw after it waits for the token."""
    sc = scenario('[[faults]]\nkind = "freeze"\nship = 2\nt = 0.01\nduration = 0.05\n')
    L = lease_steps(sc.timing.deadline_ms)
    assert L == math.ceil(1000 / 500)
    pm = PlantMachine(sc)
    up(pm, 1, 2, 3)
    pm.publish()
    for s in (1, 2, 3):
        pm.command(s, cmd(s, 0))
    pm.finish_step(lockstep=True)
    pm.advance()
    (o,) = pm.due_orders()
    pm.ack("freeze", o.index)
    assert pm.landed(o)
    pm.token("vessel", "2", False)  # the token went early (a slow step): it waits for its step
    assert kinds(pm.take()) == [("fault_due", 2, 1), ("fault", 2, 1)] and 2 in pm.members.live
    pm.publish()
    assert pm.awaits_lapse() == []  # step 1 is the freeze's own: the member is stale, not lost
    pm.command(1, cmd(1, 1))
    pm.command(3, cmd(3, 1))
    assert pm.finish_step(lockstep=True) == [2]
    pm.advance()
    pm.take()
    pm.publish()  # step 1 + L - 1: the lapse lands here, after the states
    out = pm.take()
    assert kinds(out) == [("member_lost", 2, 1 + L - 1)] and [o.topic for o in out][:3] == ["state"] * 3
    assert pm.members.lost_at[2] == 1 + L - 1
    for k in range(1 + L - 1, fault_step(0.06, sc.timing.dt)):
        if k > 1 + L - 1:
            pm.publish()
        pm.command(1, cmd(1, k))
        pm.command(3, cmd(3, k))
        pm.finish_step(lockstep=True)
        pm.advance()
    pm.take()
    (thaw,) = pm.due_orders()
    pm.ack("thaw", thaw.index)
    assert thaw.action == "thaw" and not pm.landed(thaw)  # its session lapsed: it must be back first
    pm.token("vessel", "2", True)
    assert pm.landed(thaw) and ("member_rejoined", 2, pm.step) in kinds(pm.take())


def test_a_lost_command_is_never_applied_and_a_delayed_one_lands_its_steps_later():
    sc = scenario('[[faults]]\nkind = "command_loss"\nship = 1\nt = 0.0\nduration = 0.02\nprobability = 1.0\n\n'
                  '[[faults]]\nkind = "command_delay"\nship = 2\nt = 0.0\nduration = 0.01\ndelay_ms = 30.0\n')
    pm = PlantMachine(sc)
    up(pm, 1, 2, 3)
    pm.publish()
    assert pm.command(1, cmd(1, 0, (7.0, 0.0, 0.0))) == "lost"
    assert pm.command(2, cmd(2, 0, (4.0, 0.0, 0.0))) == "held"
    pm.command(3, cmd(3, 0))
    assert pm.complete()  # lost and held answers still count as answers
    pm.finish_step(lockstep=True)
    assert list(pm.core.tau[0]) == [0.0, 0.0, 0.0] and list(pm.core.tau[1]) == [0.0, 0.0, 0.0]
    held = steps_held(30.0, sc.timing.dt)
    for k in range(1, held + 1):
        pm.advance()
        pm.publish()
        pm.command(2, cmd(2, k, (1.0, 0.0, 0.0)))  # its later answers are in time again
        pm.finish_step(lockstep=True)
        if k < held:
            assert pm.core.tau[1][0] == 1.0
    assert pm.core.tau[1][0] == 4.0  # step 0's command landed at step `held`, after that step's own
    assert pm.link.dropped_by_fault == {1: 1} and pm.link.delayed_by_fault == {2: 1}


# -- a vessel ---------------------------------------------------------------------------------------
def state(sc, ship: int, step: int) -> m.ShipState:
    s = sc.ship(ship)
    return m.ShipState(V, ship, step, step * sc.timing.dt, tuple(s.eta0), tuple(s.nu0))


def test_a_vessel_group_answers_a_step_once_all_its_ships_states_are_in():
    sc = scenario()
    vm = VesselMachine(sc, [1, 3])
    vm.state(state(sc, 1, 0))
    assert vm.take() == []
    vm.state(state(sc, 2, 0))  # not one of its ships
    vm.state(state(sc, 3, 0), right_key=False)
    assert vm.bad_by_reason == {"state/wrong_key": 2} and vm.take() == []
    vm.state(state(sc, 3, 0))
    assert [(o.topic, o.ship) for o in vm.take()] == [("cmd", 1), ("cmd", 3), ("guidance", 1), ("guidance", 3)]
    vm.event(m.Event(V, 1.0, "run_ended", None, "", 100))  # before the run's last step: not the plant's
    assert not vm.ended and vm.bad_by_reason["events/out_of_place"] == 1
    vm.event(m.Event(V, 5.0, "run_ended", None, "", sc.steps))
    assert vm.ended


def leader(sc, step: int, U: float | None = None) -> m.Leader:
    p = sc.leader_params()
    U = p.U_1 if U is None else U
    return m.Leader(V, step, step * p.dt, 0.01 * step, U, 0.0, U, 0.0, [1, 2, 3])


def test_a_following_vessel_waits_for_its_leader_message_until_the_deadline_or_the_leaders_loss():
    sc = scenario(PF)
    vm = VesselMachine(sc, [2])
    vm.leader_token(True)
    vm.state(state(sc, 2, 0))
    assert vm.take() == [] and vm.waiting == [0]  # step 0 waits for leader(0)
    vm.leader(leader(sc, 0))
    assert [o.topic for o in vm.take()] == ["cmd", "feedback", "guidance"]
    vm.state(state(sc, 2, 1))
    assert vm.waiting == [1]
    vm.deadline(1)  # the driver's clock: waited long enough
    assert kinds(vm.take(), "ship_events") == [("leader_late", 2, 1)]
    vm.state(state(sc, 2, 2))
    vm.leader_token(False)  # the leader is gone: every waiting step answered, the member falls back
    out = vm.take()
    assert kinds(out, "ship_events") == [("leader_lost", 2, 1)] and "cmd" in [o.topic for o in out]
    vm.leader_token(True)
    vm.state(state(sc, 2, 3))  # on the open-loop leader: it does not wait for a leader message
    assert "cmd" in [o.topic for o in vm.take()]
    vm.leader(leader(sc, 4))
    vm.state(state(sc, 2, 4))  # the leader's message of its very step: taken back
    assert kinds(vm.take(), "ship_events") == [("leader_back", 2, 4)]


def test_a_restarted_following_vessel_answers_its_first_step_at_once():
    sc = scenario(PF)
    vm = VesselMachine(sc, [3])
    vm.leader_token(True)
    vm.state(state(sc, 3, 200))  # leader(200) went out before this process was there
    assert [o.topic for o in vm.take()] == ["cmd", "feedback", "guidance"] and vm.waiting == []
    vm.state(state(sc, 3, 201))
    assert vm.waiting == [201]  # from then on it waits for its leader as every member does


def test_a_vessel_forgets_leader_broadcasts_older_than_its_window_before_the_newest_in_any_order():
    """Leader messages delayed and out of order: once more than KEEP_LEADER_STEPS are held, every
    one older than KEEP_LEADER_STEPS before the one just taken is forgotten, the rest kept."""
    import random

    from fleet.vessel_machine import KEEP_LEADER_STEPS as KEEP

    sc = scenario(PF)
    vm = VesselMachine(sc, [2])
    rnd = random.Random(4)
    steps = list(range(3 * KEEP))
    for i in range(0, len(steps) - 40, 40):  # each block of 40 steps arrives shuffled
        block = steps[i:i + 40]
        rnd.shuffle(block)
        steps[i:i + 40] = block
    held: set[int] = set()
    for k in steps + steps[:10]:  # and a few very old ones again at the end
        vm.leader(leader(sc, k))
        held.add(k)
        if len(held) > KEEP:
            held = {s for s in held if s >= k - KEEP}
        assert set(vm.leader_msgs) == held, k
        assert all(vm.leader_msgs[s].step == s for s in held)
    assert len(held) > KEEP // 2


# -- the leader -------------------------------------------------------------------------------------
def feedback(sc, ship: int, step: int, omega_tilde: float) -> m.Feedback:
    return m.Feedback(V, ship, step, step * sc.timing.dt, omega_tilde, 0.0, 0.0, 0.25, (0.0, 0.0))


def test_the_leader_slows_for_its_weakest_member_and_counts_what_it_cannot_use():
    sc = scenario(PF)
    p = sc.leader_params()
    lm = LeaderMachine(sc)
    for s in (1, 2, 3):
        lm.vessel_token(s, True)
    lm.start()
    out = lm.take()
    assert [o.topic for o in out] == ["leader_events", "leader"] and out[1].msg.step == 0 and out[1].msg.U == p.U_1
    lm.feedback(1, feedback(sc, 1, 0, -0.5))
    lm.feedback(2, feedback(sc, 2, 0, -2.0))  # the weakest link: 2 behind
    lm.feedback(3, feedback(sc, 3, 0, 1.0))  # ahead: does not count
    lm.feedback(1, feedback(sc, 2, 0, -9.0))  # on ship 1's key
    lm.feedback(4, feedback(sc, 4, 0, -9.0))  # no such ship
    assert lm.bad["wrong_key"] == 1 and lm.bad["unknown_ship"] == 1
    lm.turn()
    out = lm.take()
    (msg,) = [o.msg for o in out if o.topic == "leader"]
    lag = 2.0
    assert msg.step == 1 and msg.lag == lag
    assert msg.U_target == pytest.approx(p.U_1 * (1 - p.kappa * lag / math.sqrt(lag ** 2 + p.lag_scale ** 2)),
                                         rel=1e-12)
    assert sorted(s for k, s, _ in kinds(out, "leader_events") if k == "leader_member_included") == [1, 2, 3]
    lm.vessel_token(2, False)
    assert kinds(lm.take(), "leader_events") == [("leader_member_dropped", 2, 1)]


def test_a_restarted_leader_rebuilds_from_the_median_of_one_round_of_its_members_copies():
    sc = scenario(PF)
    lm = LeaderMachine(sc, fresh=False)
    for s in (1, 2, 3):
        lm.vessel_token(s, True)
    copies = {1: 4.0, 2: 4.5, 3: 100.0}  # one member far off: the median ignores it
    for s, w in copies.items():
        assert not lm.can_rebuild()
        lm.feedback(s, m.Feedback(V, s, 300, 3.0, 0.0, 0.0, w, 0.2, (0.0, 0.0)))
    assert lm.can_rebuild()
    lm.rebuild()
    (msg,) = [o.msg for o in lm.take() if o.topic == "leader"]
    assert msg.step == 300 + REJOIN_STEPS
    # carried forward REJOIN_STEPS at U* = U_1 from the median (4.5, 0.2): U rises towards U_1
    p = sc.leader_params()
    assert 4.5 < msg.varpi_1 < 4.5 + REJOIN_STEPS * p.dt * p.U_1 and 0.2 < msg.U < p.U_1


def started_leader(sc) -> LeaderMachine:
    """A fresh fleet's leader: every member's token up, leader(0) out (and taken)."""
    lm = LeaderMachine(sc)
    for s in (1, 2, 3):
        lm.vessel_token(s, True)
    lm.start()
    lm.take()
    return lm


def test_a_member_past_its_lease_is_dropped_and_not_waited_for_until_it_is_heard_again():
    sc = scenario(PF)
    lm = started_leader(sc)
    for s in (1, 2, 3):
        lm.feedback(s, feedback(sc, s, 0, 0.0))
    lm.take()
    assert lm.missing() == set()  # feedback(0) from all three: leader(1) may go
    lm.turn()
    lm.take()
    lm.feedback(1, feedback(sc, 1, 1, 0.0))
    assert lm.missing() == {2, 3}
    lm.lease_expired(3)  # the driver's clock: 3 silent past its lease (frozen)
    assert kinds(lm.take(), "leader_events") == [("leader_member_dropped", 3, 1)]
    assert lm.waited() == {1, 2} and lm.missing() == {2}
    lm.lease_expired(3)  # not a member any more: nothing more to say
    assert lm.take() == []
    lm.feedback(3, feedback(sc, 3, 1, 0.0))  # heard again: waited for, and a member at the next turn
    assert lm.waited() == {1, 2, 3} and lm.missing() == {2}


def test_a_realtime_leader_takes_feedback_as_it_arrives_and_ticks_on_what_it_took():
    sc = parse_scenario(PAPER.replace("duration = 200.0", "duration = 5.0").replace('mode = "lockstep"',
                                                                                  'mode = "realtime"') + PF)
    p = sc.leader_params()
    lm = started_leader(sc)
    lm.feedback(2, feedback(sc, 2, 0, -2.0))  # taken as it comes, not at the leader's turn
    assert kinds(lm.take(), "leader_events") == [("leader_member_included", 2, 0)]
    lm.turn()  # the tick: only ship 2 was heard, 2 behind
    (msg,) = [o.msg for o in lm.take() if o.topic == "leader"]
    lag = 2.0
    assert msg.step == 1 and msg.lag == lag
    assert msg.U_target == pytest.approx(p.U_1 * (1 - p.kappa * lag / math.sqrt(lag ** 2 + p.lag_scale ** 2)),
                                         rel=1e-12)


def test_a_left_behind_leader_says_so_once_rebuilt_at_the_step_of_its_first_broadcast():
    sc = scenario(PF)
    lm = started_leader(sc)
    lm.left_behind()  # thawed: its state (step 0) is stale
    assert lm.take() == [] and lm.step is None and not lm.can_rebuild()
    for s in (1, 2, 3):
        lm.feedback(s, m.Feedback(V, s, 400, 4.0, 0.0, 0.0, 5.0, 0.2, (0.0, 0.0)))
    assert sorted(s for k, s, _ in kinds(lm.take(), "leader_events") if k == "leader_member_included") == [1, 2, 3]
    assert lm.can_rebuild()
    lm.rebuild()
    out = lm.take()
    assert [o.topic for o in out] == ["leader_events", "leader_events", "leader"]
    k = 400 + REJOIN_STEPS
    assert kinds(out, "leader_events") == [("leader_rebuilt", None, k), ("leader_left_behind", None, k)]
    assert out[1].msg.detail == {"stale_step": 0, "fleet_at": 400}
    assert out[2].msg.step == 400 + REJOIN_STEPS
    lm.rebuild()  # a later rebuild (a restart) is not a left-behind one
    assert [k for k, *_ in kinds(lm.take(), "leader_events")] == ["leader_rebuilt"]


# -- the machines in one process ---------------------------------------------------------------------
def test_inprocess_a_killed_member_gets_zero_thrust_and_its_restart_answers_at_once():
    sc = scenario('[[faults]]\nkind = "kill"\nship = 3\nt = 1.0\n\n[[faults]]\nkind = "restart"\nship = 3\nt = 2.0\n',
                  duration=3.0)
    sent: dict[str, list[bytes]] = {}
    res = run_inprocess(sc, "k", lambda k, b, ns: sent.setdefault(k, []).append(b), progress=False)
    steps = [m.decode("cmd", b).step for b in sent["fleet/k/ship/3/cmd"]]
    assert steps == list(range(100)) + list(range(200, 301))
    assert (res.tau[100:200, 2] == 0.0).all() and (res.tau[200:, 2] != 0.0).any()
    assert [m.decode("cmd", b).step for b in sent["fleet/k/ship/1/cmd"]] == list(range(301))


def test_inprocess_a_frozen_member_is_stale_then_lost_and_works_through_its_queue_if_it_never_lapsed():
    # a freeze of one step (shorter than its lease): stale once, never lost; on thaw it answers the
    # state it slept over (a late answer) and then the states as they come
    sc = scenario('[[faults]]\nkind = "freeze"\nship = 2\nt = 1.0\nduration = 0.01\n', duration=2.0)
    sent: dict[str, list[bytes]] = {}
    res = run_inprocess(sc, "f", lambda k, b, ns: sent.setdefault(k, []).append(b), progress=False)
    steps = [m.decode("cmd", b).step for b in sent["fleet/f/ship/2/cmd"]]
    assert steps == list(range(201))  # step 100 answered late, at the thaw
    ev = [(e.kind, e.ship, e.step) for e in res.events if e.kind in ("stale", "member_lost", "run_ended")]
    assert ev[0] == ("stale", 2, 100) and ev[-1][0] == "run_ended" and len(ev) == 2
    assert ev[-1] == ("run_ended", None, 200)
    (end,) = [e for e in res.events if e.kind == "run_ended"]
    assert end.detail["late_answers"] == 1


# -- docs/architecture.md is true -------------------------------------------------------------------
def test_the_architecture_page_lists_every_message_field_every_key_and_every_command():
    """A struct that gains a field, a key that is added, a command the CLI grows: this fails until
    docs/architecture.md says it."""
    import re

    from launch.cli import build_parser

    page = (ROOT / "docs" / "architecture.md").read_text()
    rows = {m_.group(1): m_.group(2) for m_ in re.finditer(r"^\|[^|]*\(`(\w+)`\) \| (.*) \|$", page, re.M)}
    for kind, struct in m.MESSAGE_TYPES.items():
        assert struct.__name__ in rows, f"{struct.__name__} ({kind}) has no row in docs/architecture.md"
        listed = set(re.findall(r"`(\w+)`", rows[struct.__name__]))
        missing = [f for f in struct.__struct_fields__ if f not in listed]
        assert not missing, f"{struct.__name__}: fields {missing} not in docs/architecture.md"
    keys = m.Keys("<run>")
    for key in (keys.state("<i>"), keys.cmd("<i>"), keys.guidance("<i>"), keys.feedback("<i>"),
                keys.ship_events("<i>"), keys.leader, keys.leader_events, keys.clock, keys.events, keys.stats,
                keys.scenario, keys.alive("<role>", "<id>")):
        assert f"`{key}`" in page, key
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    (line,) = [ln for ln in page.splitlines() if ln.startswith("`fleet run |")]
    listed = set(re.findall(r"(\w+)", line.replace("fleet", "")))
    assert set(sub.choices) <= listed, sorted(set(sub.choices) - listed)


# -- who is alive, in steps (lockstep path following) ---------------------------------------------
KILL_RESTART_FREEZE = '''
[[faults]]
kind = "kill"
ship = 3
t = 0.5

[[faults]]
kind = "restart"
ship = 3
t = 1.0

[[faults]]
kind = "freeze"
ship = 1
t = 0.3
duration = 0.5

[[faults]]
kind = "freeze"
ship = 2
t = 2.0
duration = 0.004

[[faults]]
kind = "freeze"
target = "leader"
t = 3.0
duration = 1.0
'''


def test_every_scheduled_change_of_who_is_alive_lands_on_the_plants_step():
    from fleet.faults import Landing, LapsedFreeze, landings

    sc = scenario(PF + KILL_RESTART_FREEZE)
    dt, L = sc.timing.dt, lease_steps(sc.timing.deadline_ms)
    assert L == 2  # a 1 s lease over a 500 ms deadline: the lapse comes during a freeze's second step
    changes, lapsed = landings(sc, dt, sc.timing.deadline_ms)
    # by hand: the step of t is round(t / dt); a freeze lapses during its L-th step unless thawed first
    # (ship 2's freeze, 0.4 steps long rounded to 0, thaws at its own step: no lapse)
    assert changes == [Landing(31, 1, False, lapse=True), Landing(50, 3, False), Landing(80, 1, True),
                       Landing(100, 3, True), Landing(301, None, False, lapse=True), Landing(400, None, True)]
    assert lapsed == [LapsedFreeze(1, 30, 31, 80), LapsedFreeze(None, 300, 301, 400)]
    # the plant's own rule lands ship 1's lapse on the same step (test above: its lease step)
    assert fault_step(0.3, dt) + L - 1 == 31


def fed_turn(sc, lm: LeaderMachine) -> None:
    """Every waited-for member's feedback of the leader's step, then its turn."""
    for s in sorted(lm.waited()):
        lm.feedback(s, feedback(sc, s, lm.step, 0.0))
    lm.turn()
    lm.take()


def test_the_leader_takes_a_members_loss_and_return_at_the_plants_step_and_waits_for_the_scheduled_ones():
    sc = scenario(PF + KILL_RESTART_FREEZE)
    lm = started_leader(sc)
    for k in range(50):  # up to leader(50): nothing due before step 31
        assert lm.awaited() == ([(31, 1, False)] if k == 31 else [])
        if k == 31:
            lm.member_change(1, False, 31)  # the plant's member_lost of ship 1, at step 31
            assert kinds(lm.take(), "leader_events") == [("leader_member_dropped", 1, 31)] and lm.awaited() == []
        fed_turn(sc, lm)
    assert lm.step == 50 and lm.awaited() == [(50, 3, False)] and lm.waited() == {2, 3}
    lm.member_change(3, True, 100)  # said early (a later step's): held until the leader is at that step
    lm.member_change(3, False, 50)
    assert kinds(lm.take(), "leader_events") == [("leader_member_dropped", 3, 50)] and lm.waited() == {2}
    while lm.step < 100:
        assert 3 not in lm.core.live
        fed_turn(sc, lm)
    assert 3 in lm.core.live and lm.awaited() == [(80, 1, True)]  # ship 1's thaw not said yet: waited for
    lm.member_change(1, True, 80)
    assert lm.awaited() == [] and lm.waited() == {1, 2, 3}
    lm.member_change(9, False, 100)  # no such ship
    lm.member_change(2, False, sc.steps + 1)  # past the run's last step: no change the plant can say
    lm.member_change(2, False, -1)
    assert lm.waited() == {1, 2, 3} and lm.said == []


def test_a_leader_frozen_past_its_lapse_takes_no_turn_and_rebuilds_from_the_round_of_its_thaw():
    sc = scenario(PF + KILL_RESTART_FREEZE, duration=6.0)
    lm = started_leader(sc)
    while lm.step < 300:
        assert not lm.held()
        lm.turn()
    assert lm.held()  # frozen after leader(300): its lapse comes before its thaw at 400
    lm.take()
    lm.feedback(1, feedback(sc, 1, 300, -0.1))  # what it held when it stopped: still its own step
    assert lm.step == 300 and lm.held()
    for s in (1, 2, 3):  # the thaw's round: it was left behind
        lm.feedback(s, m.Feedback(V, s, 400, 4.0, 0.0, 0.0, 1.5, 0.25, (0.0, 0.0)))
    assert lm.step is None and lm.can_rebuild()
    lm.feedback(1, m.Feedback(V, 1, 401, 4.01, 0.0, 0.0, 1.6, 0.25, (0.0, 0.0)))  # a later one: not the round
    lm.rebuild()
    out = lm.take()
    (msg,) = [o.msg for o in out if o.topic == "leader"]
    assert msg.step == 400 + REJOIN_STEPS
    assert [(k, s, st) for k, s, st in kinds(out, "leader_events") if k != "leader_member_included"] == [
        ("leader_rebuilt", None, 400 + REJOIN_STEPS), ("leader_left_behind", None, 400 + REJOIN_STEPS)]
    (rebuilt,) = [o.msg for o in out if o.topic == "leader_events" and o.msg.kind == "leader_rebuilt"]
    assert rebuilt.detail["from_step"] == 400


def following(sc, ship: int, steps: int) -> VesselMachine:
    """A following vessel that has answered steps 0 .. steps - 1, each with its leader's message."""
    vm = VesselMachine(sc, [ship])
    vm.leader_token(True)
    for k in range(steps):
        vm.leader(leader(sc, k))
        vm.state(state(sc, ship, k))
    vm.take()
    return vm


def test_a_vessel_thawed_after_its_lapse_answers_at_once_and_takes_no_token_change_from_its_reconnection():
    sc = scenario(PF + KILL_RESTART_FREEZE)
    vm = following(sc, 1, 30)
    vm.leader(leader(sc, 30))
    vm.state(state(sc, 1, 30))  # states of its freeze's step, still in its socket as it woke: not taken
    assert vm.take() == [] and vm.waiting == []
    vm.leader_token(False)  # its own session closed and reconnects: every token vanishes and comes back
    vm.leader_token(True)
    assert vm.leader_present and kinds(vm.take(), "ship_events") == []
    vm.leader(leader(sc, 80))  # a broadcast of its thaw's step it may still hear: the in-process twin never does
    vm.state(state(sc, 1, 80))  # not there for step 79: answered at once, dead-reckoned, without leader(80)
    out = vm.take()
    (g,) = [o.msg for o in out if o.topic == "guidance"]
    assert vm.waiting == [] and g.varpi_1 != leader(sc, 80).varpi_1
    vm.state(state(sc, 1, 81))
    assert vm.waiting == [81]  # from then on it waits as every member does
    vm.leader_token(False)  # a real loss, after its thaw: taken
    assert kinds(vm.take(), "ship_events") == [("leader_lost", 1, 80)] and vm.waiting == []


def test_a_vessels_step_of_a_leader_kill_waits_for_the_leaders_token_to_go():
    sc = scenario(PF + '\n[[faults]]\nkind = "kill"\ntarget = "leader"\nt = 0.05\n')
    vm = following(sc, 2, 5)
    vm.leader(leader(sc, 5))  # its last broadcast went out before the kill
    vm.state(state(sc, 2, 5))
    assert vm.take() == [] and vm.waiting == [5]
    vm.leader_token(False)
    out = vm.take()
    assert kinds(out, "ship_events") == [("leader_lost", 2, 4)]
    (g,) = [o.msg for o in out if o.topic == "guidance"]  # without the gone leader's last broadcast
    assert g.varpi_1 != leader(sc, 5).varpi_1


def test_vessels_of_a_leader_frozen_past_its_lapse_answer_late_at_once_then_wait_for_its_token_at_the_lapse():
    freeze = '\n[[faults]]\nkind = "freeze"\ntarget = "leader"\nt = 0.1\nduration = 0.5\n'
    sc = parse_scenario(PAPER.replace("duration = 200.0", "duration = 5.0")
                        .replace('mode = "lockstep"', 'mode = "lockstep"\ndeadline_ms = 400.0') + PF + freeze)
    frozen, L = fault_step(0.1, sc.timing.dt), lease_steps(sc.timing.deadline_ms)
    assert (frozen, L) == (10, 3)  # a 1 s lease over a 400 ms deadline: it lapses during step 12
    vm = following(sc, 2, frozen + 1)  # leader(10) is out before the freeze
    vm.state(state(sc, 2, 11))  # no broadcast will come: late at once, as at its deadline
    out = vm.take()
    assert kinds(out, "ship_events") == [("leader_late", 2, 11)] and "cmd" in [o.topic for o in out]
    vm.state(state(sc, 2, 12))  # its lapse's step: waits for the token, not for its deadline
    vm.deadline(12)
    assert vm.take() == [] and vm.waiting == [12]
    vm.leader_token(False)
    out = vm.take()
    assert kinds(out, "ship_events") == [("leader_lost", 2, 11)] and "cmd" in [o.topic for o in out]
