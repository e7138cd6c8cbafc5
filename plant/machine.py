"""The plant's step machine: every rule of a plant step, with no clock, thread, network or encoding.

Inputs are typed: a decoded command (or the reason one could not be decoded), a liveliness change,
the launcher's acknowledgement of a fault order, and the step's phases the driver calls in order:

    orders = due_orders()      process faults due at this step (fault_due / fault events)
    ... deliver tokens/acks until landed(order) for each (lockstep) ...
    publish()                  plant-side faults, then the states and the clock of this step
    ... deliver commands until complete() (lockstep) or the deadline/tick passed ...
    finish_step()              apply what was taken, land delayed commands, mark stale members
    advance()                  integrate to the next step

Outputs are `Out` records (topic, ship, message) taken with `take()`, for the driver to encode and
publish, or to hand to other machines. The plant process (launch/plant_node.py) drives it against
the wall clock and Zenoh; the in-process engine (launch/inprocess.py) drives it on its in-memory bus.
The command gate (plant.gate), the membership (plant.membership) and the command link's faults
(plant.link, fleet.links) live inside.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

from fleet import messages as m
from fleet.faults import fault_step, landings, lease_steps, process_faults
from fleet.scenario import Scenario
from fleet.vessel_machine import Out
from plant.core import PlantCore
from plant.gate import LATE_ANSWER, CommandGate
from plant.link import LOST, CommandLink
from plant.membership import MEMBER_REJOINED, Membership


class Order(NamedTuple):
    """A process fault the plant orders (fleet.faults.process_faults): kill, restart, freeze, thaw,
    recorder_kill, or one of those prefixed leader_."""

    t: float
    action: str
    ship: int | None
    index: int


@dataclass
class PlantMachine:
    sc: Scenario
    out: list[Out] = field(default_factory=list)
    stale_total: int = 0
    late_steps: int = 0
    published_counts: dict[str, int] = field(default_factory=dict)  # topic/ship -> messages emitted

    def __post_init__(self) -> None:
        sc = self.sc
        self.core = PlantCore(sc)
        self.gate = CommandGate(sc, self.core.plausible)
        self.members = Membership(frozenset(sc.ship_ids), sc.lost_command)
        self.link = CommandLink(sc)
        self.link_faulted = bool(self.link.faults.loss or self.link.faults.delay)
        self.realtime = sc.timing.mode == "realtime"
        self.orders = [Order(*o) for o in process_faults(sc)]
        self.next_order = 0
        self.issued: set[tuple[str, int]] = set()
        self.acked: set[tuple[str, int]] = set()
        self.published_step = -1  # the newest step whose states went out
        self.got: dict[int, m.Command | None] = {}  # this step's answers (None: lost or held on the link)
        self.flooding: set[int] = set()  # members not waited for this step: their command key overran its budget
        self.flooded_steps: dict[int, int] = {}  # ship -> steps it was stale at, not waited for (flooded)
        # a frozen member's token lapses during the lease_steps-th step from its freeze's (lockstep, in
        # steps, so that both engines land it there): ship -> that step; a loss seen sooner waits for it
        self.lease = lease_steps(sc.timing.deadline_ms)
        self.lapse_at: dict[int, int] = {}
        self.deferred: set[int] = set()  # frozen members whose token went before their lapse step
        self.lapsed: set[int] = set()  # frozen members whose token lapsed (a thaw waits for it back)
        # the leader's freezes that lapse before their thaw (fleet.faults.landings: the same rule), by
        # lapse step and by thaw step: lockstep waits for its token to lapse there, and to be back
        own = [] if self.realtime else [f for f in landings(sc, sc.timing.dt, sc.timing.deadline_ms)[1]
                                        if f.ship is None]
        self.leader_lapses = {f.lapsed for f in own}
        self.leader_thaws = {f.thawed for f in own}

    # -- outputs ---------------------------------------------------------------------------------
    def take(self) -> list[Out]:
        out, self.out = self.out, []
        return out

    def event(self, kind: str, ship: int | None, detail: dict | str = "") -> None:
        self.out.append(Out("events", None, m.Event(m.SCHEMA_VERSION, self.core.t, kind, ship, detail,
                                                    self.core.step)))

    @property
    def step(self) -> int:
        return self.core.step

    # -- inputs ----------------------------------------------------------------------------------
    def token(self, role: str, ident: str, alive: bool) -> None:
        """A liveliness token `.../alive/<role>/<ident>` appeared or vanished."""
        step = self.core.step
        sid = int(ident) if role == "vessel" and ident.isdigit() else None
        if sid in self.lapse_at:
            if not alive and (step < self.lapse_at[sid] or self.published_step < self.lapse_at[sid]):
                self.deferred.add(sid)  # lands at its lapse step, whatever the wall clock did
                return
            self.deferred.discard(sid)
            if not alive:
                self.lapsed.add(sid)
        self._transition(self.members.token(role, ident, alive, step, published=self.published_step == step))

    def _transition(self, tr: object) -> None:
        step = self.core.step
        if tr is None:
            return
        if tr.kind == MEMBER_REJOINED:
            self.lapsed.discard(tr.ship)
            self.event(tr.kind, tr.ship, {"step": step})
            return
        self.event(tr.kind, tr.ship, {"step": step, "policy": self.sc.lost_command})
        if self.members.zeroed(tr.ship):
            self.core.zero(tr.ship)
            self.link.forget(tr.ship)

    def ack(self, action: object, index: object) -> None:
        """The launcher says it carried out a fault order; one never given is void."""
        if (action, index) in self.issued:
            self.acked.add((action, index))  # type: ignore[arg-type]

    def bad_command(self, key: str, reason: str) -> None:
        """A command that could not be decoded (m.BadMessage's reason): counted, said once per reason."""
        self.gate.bad[reason] += 1
        if self.gate.bad[reason] == 1:
            self.event("bad_message", m.ship_of_key(key), {"reason": reason, "key": key})

    def command(self, key_ship: int | None, cmd: m.Command, key: str = "") -> str | None:
        """A decoded command off ship `key_ship`'s command key (`key`, for the event saying a refusal),
        while the plant is at its current step. Returns what became of it: "taken" (for this step),
        "held" (delayed on its link), "late" (realtime: an older answer, applied if newer than what
        the ship holds), "lost" (on its link); None if refused (counted)."""
        step = self.core.step
        reason = self.gate.judge(key_ship, cmd, step, accept_older=self.realtime)
        if isinstance(reason, str):
            if reason != LATE_ANSWER and self.gate.bad[reason] == 1:
                self.event("bad_message", key_ship, {"reason": reason, "key": key})
            return None
        sid = cmd.ship
        if self.members.from_earlier_life(sid, cmd.step):
            self.gate.late_answers += 1
            return None
        held = self.link.verdict(sid, step) if self.link_faulted else 0
        if held == LOST:
            self.got[sid] = None
            return "lost"
        if held:
            self.link.hold(cmd, step + held)
            self.got[sid] = None
            return "held"
        if cmd.step < step:  # realtime: a late answer, applied if newer than what the ship holds
            if self.gate.newer(cmd):
                self.core.apply(cmd)
            return "late"
        self.gate.taken(cmd)
        self.got[sid] = cmd
        return "taken"

    # -- the step's phases -------------------------------------------------------------------------
    def due_orders(self) -> list[Order]:
        """The process faults due at this step, announced (fault_due for the launcher, then fault)."""
        due = []
        while self.next_order < len(self.orders):
            o = self.orders[self.next_order]
            if fault_step(o.t, self.core.dt) > self.core.step:
                break
            self.next_order += 1
            self.issued.add((o.action, o.index))
            self.event("fault_due", o.ship, {"action": o.action, "index": o.index})
            self.event("fault", o.ship, {"kind": o.action, "index": o.index})
            if o.action == "freeze" and o.ship is not None and not self.realtime:
                self.lapse_at[o.ship] = self.core.step + self.lease - 1
            elif o.action in ("thaw", "kill", "restart") and o.ship in self.lapse_at:
                del self.lapse_at[o.ship]
                if o.ship in self.deferred:  # its token went before its lapse step: it lands now
                    self.deferred.discard(o.ship)
                    self.lapsed.add(o.ship)
                    self.token("vessel", str(o.ship), False)
            due.append(o)
        return due

    def landed(self, o: Order) -> bool:
        """Has this order been carried out and shown on the membership (lockstep waits for it)? A thaw
        of a member whose token lapsed lands once its token is back."""
        if (o.action, o.index) not in self.acked:
            return False
        if o.action == "thaw":
            return o.ship not in self.lapsed or o.ship in self.members.live
        if o.action == "leader_thaw" and fault_step(o.t, self.core.dt) in self.leader_thaws:
            return self.members.leader
        return self.members.landed(o.action, o.ship)

    def awaits_lapse(self) -> list[int | None]:
        """Frozen members (None: the leader) at their lapse step whose token has not lapsed yet:
        lockstep waits for it."""
        step = self.core.step
        leader: list[int | None] = [None] if step in self.leader_lapses and self.members.leader else []
        return [s for s, k in self.lapse_at.items() if k == step and s in self.members.live] + leader

    def publish(self) -> None:
        """Plant-side faults due now, then the states of this step and the clock."""
        for kind, ship, detail in self.core.apply_due_faults():
            self.event(kind, ship, detail)
        step = self.core.step
        self.published_step = step
        self.got = {}
        self.flooding = set()
        self.out.extend(Out("state", st.ship, st) for st in self.core.states())
        self.out.append(Out("clock", None, m.Clock(m.SCHEMA_VERSION, step, self.core.t, self.sc.timing.mode)))
        for sid in sorted(self.deferred):
            if self.lapse_at.get(sid) == step:  # its token went early: it lapses here
                self.token("vessel", str(sid), False)

    def complete(self) -> bool:
        """Every live member answered this step, or flooded its command key in it (what a lockstep step
        waits for)."""
        return self.members.complete(set(self.got) | self.flooding)

    def flooded(self, key_ship: int | None) -> None:
        """Ship `key_ship`'s command key went over its budget in this step (more puts than one a step and
        the burst: `fleet.topics.KeyBudget`): whoever holds its credentials is flooding it, and its
        answer, if any, was as likely dropped as a flood message. The step stops waiting for that ship
        (it is stale at this step unless its answer was taken), so that a member flooding its own key
        costs the others no deadline; the other members are waited for as ever."""
        if key_ship is not None and key_ship in self.sc.ship_ids:
            self.flooding.add(key_ship)

    def finish_step(self, lockstep: bool, late: bool = False, latencies: tuple[list, list, list] = ([], [], [])
                    ) -> list[int]:
        """Apply this step's answers, land the delayed commands due, mark the members that did not
        answer stale; returns them. `late` (realtime: the states went out late) and `latencies`
        (latency ms, ship, step answered, per answer) are the driver's measurements, for the stats."""
        step = self.core.step
        got = self.got
        # a member lost during this step gets zero thrust, not the command it sent just before (under
        # "hold" it holds that command: its last word)
        zeroed = self.members.zeroed
        self.core.apply_many([c for c in got.values() if c is not None and not zeroed(c.ship)])
        for cmd in self.link.land(step):  # delayed commands due now, after this step's own
            self.core.apply(cmd)
        stale = self.members.stale(set(got))
        for sid in self.flooding.intersection(stale):
            self.flooded_steps[sid] = self.flooded_steps.get(sid, 0) + 1
        if stale:
            self.stale_total += len(stale)
            for sid in stale:
                self.event("stale", sid, {"step": step})
        if lockstep:  # an answer to this step may still come, late (realtime takes any older answer)
            for sid in (*stale, *(s for s in self.members.lost if s not in got)):
                self.gate.went_on_without(sid, step)
        self.late_steps += int(late)
        if not lockstep or stale or self.members.lost:
            self.out.append(Out("stats", None, m.StepStats(m.SCHEMA_VERSION, step, self.core.t, late, stale,
                                                           sorted(self.members.lost), *latencies)))
        return stale

    def advance(self) -> None:
        self.core.advance()

    # -- the run's ends ----------------------------------------------------------------------------
    def counts(self) -> dict:
        """What the plant counted: bad messages by reason, stale and late answers, link faults."""
        return {"bad_messages": dict(self.gate.bad), "stale_commands": self.stale_total,
                "late_steps": self.late_steps, "late_answers": self.gate.late_answers,
                "dropped_by_fault": dict(self.link.dropped_by_fault),
                "delayed_by_fault": dict(self.link.delayed_by_fault),
                # only where a member flooded its command key (never in-process: no key to flood there)
                **({"flooded_steps": {str(k): v for k, v in sorted(self.flooded_steps.items())}}
                   if self.flooded_steps else {})}
