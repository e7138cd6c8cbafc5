"""The formation leader's step machine (strategic path following, lockstep): the members' feedback
and liveliness in, the leader's broadcast and its events out. No clock, thread, network or encoding:
the in-process engine drives it step by step, the leader node (launch/leader_node.py) holds the same
rules around the wall clock. The numerics are `fleet.leader.LeaderCore`; the feedback links' faults
(loss, delay, range) are `fleet.links.Intake`.

A leader's turn comes once the feedback of its step k is in from every live member: it takes what
its links let through by k, drops the members silent too long, integrates to k + 1 and broadcasts
leader(k + 1). A restarted (or thawed, left-behind) leader has no state: it collects one round of
feedback, rebuilds (varpi_1, U) from the median of the members' copies of the newest step they all
sent, and carries that forward `REJOIN_STEPS` with U* = U_1, exactly as the members carry their own
copies while it is gone, so that every member takes it back at one step with what it holds.

Who is a member, in lockstep: the plant's membership, in steps. The plant lands each member's loss
and return on a step (`fleet.faults.landings`: a kill or restart at its step, a freeze's lapse
during step k + L - 1, a thaw after it at the thaw's step) and says it (member_lost,
member_rejoined); the leader takes each of those at that step, once its broadcast of the step is
out and before its turn to the next (`member_change`), and waits for the ones the schedule says are
due before that turn (`awaited`). So a distributed leader, which hears of a member when its
messages come, lands it where the in-process engine does. Realtime takes the liveliness tokens as
they come (`vessel_token`).
"""

from __future__ import annotations

import statistics

from fleet import messages as m
from fleet.faults import landings
from fleet.leader import LeaderCore, LeaderParams, LeaderState, leader_advance
from fleet.links import Intake
from fleet.scenario import Scenario
from fleet.vessel_machine import Out

REJOIN_STEPS = 200  # a rebuilt leader's first broadcast is for this many steps after the newest feedback
BAD_KINDS = ("undecodable", "wrong_schema", "non_finite", "unknown_ship", "wrong_key", "oversized", "too_deep")


def rebuilt_leader(p: LeaderParams, have: dict[int, dict[int, tuple[float, float]]],
                   first: bool = False) -> tuple[LeaderState, dict]:
    """A restarted leader's state from its members' copies (ship -> step -> (varpi_1, U)): the median
    of their copies of the newest step they all sent (`first`, lockstep: of the first step they all
    sent, the one the restart or thaw landed on, however late the leader rebuilds), carried forward
    REJOIN_STEPS with U* = U_1,
    exactly as the members carry their own copies while the leader is lost, to a step they have not
    reached yet: its broadcast of that step equals their copies, and every member takes it back at
    that step. Returns the state and what the `leader_rebuilt` event says."""
    newest = max(min(h) for h in have.values()) if first else min(max(h) for h in have.values())
    copies = sorted((s, *h[newest]) for s, h in have.items() if newest in h)
    w = statistics.median(c[1] for c in copies)
    U = statistics.median(c[2] for c in copies)
    st = LeaderState(newest, float(w), float(U), 0.0, float(U))
    for _ in range(REJOIN_STEPS):
        st = leader_advance(p, st, p.U_1)
    return st, {"from_step": newest, "copies": [list(c) for c in copies], "step": st.step,
                "varpi_1": st.varpi_1, "U": st.U}


class LeaderMachine:
    def __init__(self, sc: Scenario, fresh: bool = True):
        self.sc = sc
        self.p = sc.leader_params()
        self.core = LeaderCore.fresh(self.p) if fresh else LeaderCore(self.p)
        self.intake = Intake(sc, "feedback")
        self.ids = set(sc.ship_ids)
        self.bad = dict.fromkeys(BAD_KINDS, 0)
        self.arrived: dict[int, int] = {}  # ship -> the newest step whose feedback arrived
        self.copies: dict[int, dict[int, tuple[float, float]]] = {}  # rebuilding: ship -> step -> (varpi_1, U)
        self.expired: set[int] = set()  # live but dropped at their lease (frozen): not waited for
        self.realtime = sc.timing.mode == "realtime"  # feedback is taken as it arrives, not by step
        self.stale_step: int | None = None  # left behind at this step: said once rebuilt
        # lockstep: the members' changes the plant lands by the schedule (step, ship, up), and those it
        # said (taken at their step: `member_change`)
        self.due: set[tuple[int, int, bool]] = set() if self.realtime else {
            (c.step, c.ship, c.up) for c in landings(sc, sc.timing.dt, sc.timing.deadline_ms)[0]
            if c.ship is not None}
        # lockstep: its own freezes that lapse before their thaw, freeze step -> thaw step: frozen after
        # its broadcast of that step, it never takes the turn to the next; feedback of the thaw's step
        # or later says it was left behind (its session closed; what it held back then is stale)
        self.own_lapses = {} if self.realtime else {
            f.frozen: f.thawed for f in landings(sc, sc.timing.dt, sc.timing.deadline_ms)[1] if f.ship is None}
        self.said: list[tuple[int, int, bool]] = []  # the plant's, not taken yet (a later step's)
        self.taken: set[tuple[int, int, bool]] = set()
        self.out: list[Out] = []

    def take(self) -> list[Out]:
        out, self.out = self.out, []
        return out

    @property
    def step(self) -> int | None:
        return self.core.state.step if self.core.state is not None else None

    def event(self, kind: str, ship: int | None, detail: dict | str = "") -> None:
        step = self.step
        t = step * self.p.dt if step is not None else 0.0
        # on its own key (fleet.topics): the leader never speaks on the run's events key
        self.out.append(Out("leader_events", None, m.Event(m.SCHEMA_VERSION, t, kind, ship, detail, step)))

    def _said(self, changes: list[tuple[str, int]], why: str) -> None:
        for kind, ship in changes:
            self.event(kind, ship, {"why": why})

    # -- inputs ----------------------------------------------------------------------------------
    def bad_message(self, reason: str) -> None:
        self.bad[reason] = self.bad.get(reason, 0) + 1

    def vessel_token(self, ship: int, up: bool) -> None:
        if ship in self.ids:
            self.expired.discard(ship)
            self._said(self.core.set_live(ship, up), "" if up else "killed")

    def member_change(self, ship: int | None, up: bool, step: int | None) -> None:
        """The plant says a member was lost (or rejoined) at plant step `step` (lockstep): taken at
        that step of the leader's (its broadcast of the step out, its turn to the next not yet
        taken); one said early waits for it. A rebuilding leader takes it at once."""
        if ship not in self.ids or not isinstance(step, int) or not 0 <= step <= self.sc.steps:
            return  # (only the plant says these: none of its own is out of place)
        if (step, ship, up) not in self.said:
            self.said.append((step, ship, up))
        self.land()

    def land(self) -> None:
        """The plant's changes due by the leader's step, in the order said."""
        k = self.step
        now = [c for c in self.said if k is None or c[0] <= k]
        if now:
            self.said = [c for c in self.said if c not in now]
            for c in now:
                self.taken.add(c)
                self.vessel_token(c[1], c[2])

    def awaited(self) -> list[tuple[int, int, bool]]:
        """The changes the schedule lands by the leader's step that the plant has not said yet (and
        that would change something: a member that left on its own is not waited for to leave): the
        turn to the next step waits for them (lockstep)."""
        k = self.step
        return sorted(c for c in self.due if k is not None and c[0] <= k and c not in self.taken
                      and (c[1] in self.core.live) != c[2])

    def lease_expired(self, ship: int) -> None:
        """The driver's clock says a member has been silent longer than its lease (frozen): it leaves
        the membership and is no longer waited for, until its next feedback or token."""
        if ship in self.core.members:
            self.expired.add(ship)
            self._said(self.core.drop(ship), "lease")

    def feedback(self, key_ship: int | None, fb: m.Feedback) -> bool:
        """A decoded feedback off ship `key_ship`'s feedback key; False if refused (counted)."""
        if fb.ship not in self.ids:
            self.bad["unknown_ship"] += 1
            return False
        if key_ship != fb.ship:
            self.bad["wrong_key"] += 1
            return False
        if self.core.state is not None and self.own_lapses.get(self.core.state.step, fb.step + 1) <= fb.step:
            self.left_behind()  # thawed after its lapse: it rebuilds from the round of the thaw's step
        self.expired.discard(fb.ship)
        self.arrived[fb.ship] = max(self.arrived.get(fb.ship, -1), fb.step)
        if self.core.state is None:  # rebuilding: the members' recent copies
            h = self.copies.setdefault(fb.ship, {})
            h[fb.step] = (fb.varpi_1, fb.U)
            for old in [k for k in h if k < fb.step - 1000]:
                del h[old]
        self.intake.offer(fb.ship, fb, fb.step, fb.p, fb.varpi_1)
        if self.core.state is None or self.realtime:  # not waiting on steps: usable when it comes
            self.release(fb.step)
        return True

    # -- turns -----------------------------------------------------------------------------------
    def start(self) -> None:
        """A fresh fleet's leader: leader(0) once every member is up."""
        self.event("leader_started", None, {"members": sorted(self.core.live)})
        self.publish()

    def publish(self) -> None:
        self.out.append(Out("leader", None, self.core.message()))
        self.land()  # its step is out: the plant's changes of that step are taken now

    def release(self, step: int) -> None:
        """Feedback that reaches the leader by `step` (in time, or delayed until then) is taken."""
        for sid in sorted(self.ids):
            for fb in self.intake.release(sid, step):
                self._said(self.core.take_feedback(fb), "feedback")
        self._said(self.core.drop_silent(), "silent")

    def held(self) -> bool:
        """At the step of its own freeze that lapses (lockstep): it takes no turn from here."""
        return self.step in self.own_lapses

    def waited(self) -> set[int]:
        """The live members whose feedback of the leader's step it waits for."""
        return self.core.live - self.expired

    def missing(self) -> set[int]:
        """The waited-for members whose feedback of the leader's step has not arrived."""
        k = self.step
        return {s for s in self.waited() if k is None or self.arrived.get(s, -1) < k}

    def turn(self) -> None:
        """Every live member's feedback of step k is in (lockstep; realtime: the tick is due):
        leader(k + 1)."""
        assert self.core.state is not None
        if not self.realtime:
            self.release(self.core.state.step)
        self.core.tick()
        self.publish()

    def can_rebuild(self) -> bool:
        """A restarted leader has heard one round of feedback from every live member."""
        have = {s for s, h in self.copies.items() if s in self.core.live and h}
        return self.core.state is None and bool(have) and self.core.live <= have

    def rebuild(self) -> None:
        """One round of feedback from every live member: rebuilt (`rebuilt_leader`); then its broadcast."""
        have = {s: h for s, h in self.copies.items() if s in self.core.live and h}
        st, detail = rebuilt_leader(self.p, have, first=not self.realtime)
        self.core.state = st
        self.event("leader_rebuilt", None, {**detail, "members": sorted(self.core.members)})
        if self.stale_step is not None:  # (said once the members are heard again)
            fleet_at = min(self.arrived.values()) if self.arrived else None
            self.event("leader_left_behind", None, {"stale_step": self.stale_step, "fleet_at": fleet_at})
            self.stale_step = None
        self.publish()

    def left_behind(self) -> None:
        """Thawed after the fleet went on without it: its state is stale; it rebuilds as a restarted
        leader does (`rebuild`, which then says `leader_left_behind`)."""
        self.stale_step = self.step
        self.core.state = None
        self.copies.clear()

    def counts(self) -> dict:
        return {"bad": dict(self.bad), "feedback_links": self.intake.faults.counts()}
