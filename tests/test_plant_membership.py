"""The plant's membership and command links as pure state machines, driven by hand: no clock, no
network. What the distributed tests see end to end (a kill, a freeze, a lossy link) is decided here."""

import random

import msgspec
import pytest
from conftest import ROOT

from fleet.faults import CommandDelayFault, CommandLossFault
from fleet.messages import SCHEMA_VERSION, Command
from fleet.scenario_toml import load_scenario
from plant.link import LOST, CommandLink
from plant.membership import MEMBER_LOST, MEMBER_REJOINED, Membership, Transition

pytestmark = pytest.mark.timeout(30)


def _up(ms: Membership, *ships: int, step: int = 0) -> None:
    for s in ships:
        ms.token("vessel", str(s), True, step, published=False)


def test_tokens_make_members_and_strangers_change_nothing():
    ms = Membership(frozenset({1, 2, 3}))
    _up(ms, 1, 2, 3)
    assert ms.live == {1, 2, 3} and not ms.lost
    for role, ident in [("vessel", "4"), ("vessel", "x"), ("vessel", "-1"), ("plant", "0"), ("leader", "1")]:
        assert ms.token(role, ident, True, 5, True) is None
        assert ms.token(role, ident, False, 5, True) is None
    assert ms.live == {1, 2, 3} and not ms.lost
    assert ms.token("vessel", "2", True, 5, True) is None  # a second token up for a member: nothing new
    assert ms.token("recorder", "r1", True, 0, False) is None and ms.recorders == {"r1"}
    ms.token("recorder", "r1", False, 9, True)
    assert not ms.recorders and ms.live == {1, 2, 3}


@pytest.mark.parametrize("published, last_states", [(True, 10), (False, 9)])
def test_a_lost_member_takes_no_answer_from_its_earlier_life(published, last_states):
    ms = Membership(frozenset({1, 2}))
    _up(ms, 1, 2)
    assert ms.token("vessel", "2", False, 10, published) == Transition(MEMBER_LOST, 2, 10)
    assert ms.live == {1} and ms.lost == {2} and ms.lost_at[2] == last_states
    assert ms.token("vessel", "2", False, 11, True) is None  # gone already
    # while lost, no answer at all; every answer of the other member stands
    assert all(ms.from_earlier_life(2, k) for k in (0, last_states, 11, 50))
    assert not any(ms.from_earlier_life(1, k) for k in (0, 10, 50))
    assert ms.token("vessel", "2", True, 30, True) == Transition(MEMBER_REJOINED, 2, 30)
    assert ms.live == {1, 2} and not ms.lost
    # back: the states sent before the loss were answered by the earlier life; later ones count
    assert ms.from_earlier_life(2, last_states)
    assert not ms.from_earlier_life(2, last_states + 1)


def test_the_lost_command_policy():
    zero, hold = Membership(frozenset({1}), "zero"), Membership(frozenset({1}), "hold")
    for ms in (zero, hold):
        _up(ms, 1)
        assert not ms.zeroed(1)
        ms.token("vessel", "1", False, 4, True)
    assert zero.zeroed(1) and not hold.zeroed(1)
    zero.token("vessel", "1", True, 8, True)
    assert not zero.zeroed(1)


def test_stale_members_are_the_live_ones_that_did_not_answer():
    ms = Membership(frozenset({1, 2, 3, 4}))
    _up(ms, 4, 1, 3)
    assert ms.stale({1}) == [3, 4] and not ms.complete({1, 3})
    assert ms.stale({1, 3, 4}) == [] and ms.complete({1, 3, 4}) and ms.complete({1, 2, 3, 4})


@pytest.fixture(scope="module")
def paper():
    return load_scenario(ROOT / "scenarios" / "paper.toml")[0]


def _cmd(ship: int, step: int) -> Command:
    return Command(SCHEMA_VERSION, ship, step, step * 0.1, (float(step), 0.0, 0.0))


def test_a_link_without_faults_passes_everything(paper):
    link = CommandLink(paper)
    assert all(link.verdict(s, k) == 0 for s in (1, 2, 3) for k in range(5000))
    assert link.dropped_by_fault == {} and link.delayed_by_fault == {}


def test_seeded_loss_drops_exactly_the_draws_below_the_probability_inside_its_window(paper):
    assert paper.timing.dt == 0.01  # the window [10 s, 15 s) is steps 1000 to 1499
    f = CommandLossFault(ship=2, t=10.0, duration=5.0, probability=0.3, seed=11)
    sc = msgspec.structs.replace(paper, faults=[f])
    link = CommandLink(sc)
    rng = random.Random(11)  # the same generator, drawn once per command in the window
    lost_expected = 0
    for k in range(2000):
        for ship in (1, 2, 3):
            v = link.verdict(ship, k)
            if ship != 2 or not (1000 <= k < 1500):
                assert v == 0, (ship, k)
                continue
            lost = rng.random() < 0.3
            lost_expected += lost
            assert v == (LOST if lost else 0), k
    assert link.dropped_by_fault == {2: lost_expected}
    assert 100 < lost_expected < 200  # 500 commands in the window: 150 lost on average, sd 10


def test_two_loss_windows_on_one_link_are_two_independent_channels(paper):
    faults = [CommandLossFault(ship=1, t=0.0, duration=100.0, probability=0.5, seed=1),
              CommandLossFault(ship=1, t=0.0, duration=100.0, probability=0.5, seed=2)]
    link = CommandLink(msgspec.structs.replace(paper, faults=faults))
    a, b = random.Random(1), random.Random(2)
    for k in range(200):
        first = a.random() < 0.5
        second = (not first) and b.random() < 0.5  # drawn only when the first channel let it through
        assert (link.verdict(1, k) == LOST) == (first or second)


@pytest.mark.parametrize("delay_ms, steps", [(250.0, 25), (3.0, 1), (10.0, 1), (14.0, 1), (16.0, 2)])
def test_a_delayed_command_lands_its_delay_later_in_order(paper, delay_ms, steps):
    """Held round(delay / dt) steps, at least one (dt = 10 ms)."""
    assert paper.timing.dt == 0.01
    f = CommandDelayFault(ship=3, t=1.0, duration=1.0, delay_ms=delay_ms)
    link = CommandLink(msgspec.structs.replace(paper, faults=[f]))
    # the window [1 s, 2 s) is steps 100 to 199
    assert link.verdict(3, 99) == 0 and link.verdict(3, 200) == 0 and link.verdict(1, 150) == 0
    assert link.verdict(3, 100) == steps and link.verdict(3, 199) == steps
    assert link.delayed_by_fault == {3: 2}
    for k in (10, 11, 12):
        link.hold(_cmd(3, k), k + steps)
    assert link.land(10 + steps - 1) == []
    assert [c.step for c in link.land(12 + steps)] == [10, 11, 12]
    assert link.land(100) == []


def test_forgetting_a_link_drops_only_that_ships_commands(paper):
    link = CommandLink(paper)
    for k, ship in enumerate((1, 2, 1, 3)):
        link.hold(_cmd(ship, k), 5 + k)
    link.forget(1)
    assert [(c.ship, c.step) for c in link.land(10)] == [(2, 1), (3, 3)]


def test_a_process_fault_lands_when_the_membership_shows_it():
    ms = Membership(frozenset({1, 2}))
    _up(ms, 1, 2)
    ms.token("leader", "0", True, 0, False)
    assert ms.leader and ms.live == {1, 2}  # the leader is no member
    assert not ms.landed("kill", 2) and ms.landed("restart", 2)
    ms.token("vessel", "2", False, 7, True)
    assert ms.landed("kill", 2) and not ms.landed("restart", 2)
    assert not ms.landed("leader_kill", None)
    ms.token("leader", "0", False, 9, True)
    assert ms.landed("leader_kill", None) and not ms.leader
    # a restarted leader declares its token as it starts (it rebuilds from the round of that step)
    assert not ms.landed("leader_restart", None)
    ms.token("leader", "0", True, 12, True)
    assert ms.landed("leader_restart", None)
    assert all(ms.landed(a, None) for a in ("leader_freeze", "leader_thaw", "recorder_kill"))
    assert ms.landed("freeze", 1) and ms.landed("thaw", 1)
