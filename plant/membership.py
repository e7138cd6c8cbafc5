"""Who the plant answers for, as a pure state machine: the fleet's members as their liveliness
tokens say, and the answers a member may still send from an earlier life.

A vessel is *live* while its token is up. When the token vanishes the member is *lost*: the plant
stops waiting for it and its command follows the scenario's `lost_command` policy ("zero": no
thrust; "hold": its last command) until the token is back (*rejoined*). An answer to a step from
before the loss is never taken once the member is lost: a thawed process works through the states
queued for it while it slept, and those answers are too late to use.

Inputs are token changes and commands; outputs are the transitions, for the shell to publish as
events. No clock, no network: the unit tests drive it by hand.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

MEMBER_LOST = "member_lost"
MEMBER_REJOINED = "member_rejoined"


@dataclass(frozen=True)
class Transition:
    kind: Literal["member_lost", "member_rejoined"]
    ship: int
    step: int


@dataclass
class Membership:
    ship_ids: frozenset[int]
    lost_command: Literal["zero", "hold"] = "zero"
    live: set[int] = field(default_factory=set)
    lost: set[int] = field(default_factory=set)
    # per member lost once: the newest step whose states had gone out when it was last lost
    lost_at: dict[int, int] = field(default_factory=dict)
    recorders: set[str] = field(default_factory=set)
    leader: bool = False  # the formation leader's token is up (strategic path following)

    def token(self, role: str, ident: str, alive: bool, step: int, published: bool) -> Transition | None:
        """A liveliness token `.../alive/<role>/<ident>` appeared (alive) or vanished while the plant is
        at `step`, whose states went out already or not (`published`). Unknown roles and ships, and
        idents that are no ship number, change nothing."""
        if role == "recorder":
            (self.recorders.add if alive else self.recorders.discard)(ident)
            return None
        if role == "leader":
            self.leader = alive
            return None
        if role != "vessel":
            return None
        try:
            sid = int(ident)
        except ValueError:
            return None
        if sid not in self.ship_ids:
            return None
        if alive and sid not in self.live:
            self.live.add(sid)
            if sid in self.lost:
                self.lost.discard(sid)
                return Transition(MEMBER_REJOINED, sid, step)
        elif not alive and sid in self.live:
            self.live.discard(sid)
            self.lost.add(sid)
            # in lockstep a kill (or a loss while waiting for the fleet) is handled before this
            # step's states go out: the member's last states are then those of the step before
            self.lost_at[sid] = step if published else step - 1
            return Transition(MEMBER_LOST, sid, step)
        return None

    def landed(self, action: str, ship: int | None) -> bool:
        """Has a process fault the launcher acknowledged taken effect on the membership? A kill once the
        token is gone, a vessel's restart once its new token is up; so in lockstep every member sees
        it at the same step. A leader's restart once its token is up: a lockstep leader declares it
        as it starts, and rebuilds from the round of feedback of that step."""
        if action == "kill":
            return ship not in self.live
        if action == "restart":
            return ship in self.live
        if action == "leader_kill":
            return not self.leader
        if action == "leader_restart":
            return self.leader
        return True

    def from_earlier_life(self, ship: int, answered_step: int) -> bool:
        """True for an answer the plant must not take: from a member marked lost, or, once it is back,
        to a step whose states went out before it was lost."""
        return ship in self.lost or answered_step <= self.lost_at.get(ship, -1)

    def zeroed(self, ship: int) -> bool:
        """True while a lost member's thrust is held at zero (the "zero" policy)."""
        return ship in self.lost and self.lost_command == "zero"

    def stale(self, answered: set[int]) -> list[int]:
        """Live members that did not answer this step, in ship order."""
        return sorted(self.live - answered)

    def complete(self, answered: set[int]) -> bool:
        """Every live member answered (what a lockstep step waits for)."""
        return self.live <= answered
