"""Faults on the links, as pure bookkeeping: seeded loss and delay of a vessel's commands to the
plant, of the leader's broadcast to a ship (applied where the vessel takes it in) and of a ship's
feedback (applied where the leader takes it in), and the range model (`[comms] range`, in
the spirit of MOOS-IvP's uFldNodeComms: a ship farther than that from the virtual leader's point
p_1 neither hears the leader nor is heard by it).

All in simulation time and message order, so that the in-process engine and a lockstep fleet
drop and delay the same messages: one generator per fault, drawn once per message in its window.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

from fleet.faults import (
    CommandDelayFault,
    CommandLossFault,
    FeedbackDelayFault,
    FeedbackLossFault,
    LeaderDelayFault,
    LeaderLossFault,
    steps_held,
    window_open,
)
from fleet.scenario import Scenario

LINK_FAULT_KINDS = {  # direction -> (its loss fault, its delay fault)
    "leader": (LeaderLossFault, LeaderDelayFault),  # leader -> ship, applied where the vessel takes it in
    "feedback": (FeedbackLossFault, FeedbackDelayFault),  # ship -> leader, where the leader takes it in
    "command": (CommandLossFault, CommandDelayFault),  # vessel -> plant, where the plant takes it in
}


@dataclass
class LinkFaults:
    """One direction's seeded loss and delay faults (`LINK_FAULT_KINDS`), judged per message in its
    step: every loss window open at that step is an independent channel that may lose it (one draw
    of that fault's generator each), then a delay window open holds it `steps_held` steps."""

    sc: Scenario
    direction: str
    rng: dict[int, random.Random] = field(default_factory=dict)
    dropped: dict[int, int] = field(default_factory=dict)  # ship -> messages lost by a fault
    delayed: dict[int, int] = field(default_factory=dict)  # ship -> messages delayed by a fault
    out_of_range: dict[int, int] = field(default_factory=dict)  # ship -> messages cut by the range model

    def __post_init__(self) -> None:
        loss, delay = LINK_FAULT_KINDS[self.direction]
        self.loss = [(i, f) for i, f in enumerate(self.sc.faults) if isinstance(f, loss)]
        self.delay = [(i, f) for i, f in enumerate(self.sc.faults) if isinstance(f, delay)]
        self.rng = {i: random.Random(f.seed) for i, f in self.loss}
        self.dt = self.sc.timing.dt

    def verdict(self, ship: int, step: int) -> int | None:
        """For a message on ship `ship`'s link sent at `step`: None if lost, else how many steps later
        it may be used (0: at once)."""
        for i, f in self.loss:
            if f.ship == ship and window_open(f.t, f.duration, step, self.dt):
                if self.rng[i].random() < f.probability:
                    self.dropped[ship] = self.dropped.get(ship, 0) + 1
                    return None
        for _, f in self.delay:
            if f.ship == ship and window_open(f.t, f.duration, step, self.dt):
                self.delayed[ship] = self.delayed.get(ship, 0) + 1
                return steps_held(f.delay_ms, self.dt)
        return 0

    def in_range(self, ship: int, p: tuple[float, float], p_1: tuple[float, float]) -> bool:
        r = self.sc.comms.range
        if r is None or math.hypot(p[0] - p_1[0], p[1] - p_1[1]) <= r:
            return True
        self.out_of_range[ship] = self.out_of_range.get(ship, 0) + 1
        return False

    def counts(self) -> dict:
        return {"dropped": self.dropped, "delayed": self.delayed, "out_of_range": self.out_of_range}


@dataclass
class Intake:
    """Messages on one direction's links, per ship, through loss, delay and range: `offer` a message
    of step k, then `release(k)` gives the ones usable at step k (delayed ones when their time came)."""

    sc: Scenario
    direction: str
    faults: LinkFaults = field(init=False)
    held: dict[int, list[tuple[int, int, object]]] = field(default_factory=dict)  # ship -> [(due, seq, msg)]
    _seq: int = 0

    def __post_init__(self) -> None:
        self.faults = LinkFaults(self.sc, self.direction)
        self.path = self.sc.build_path()

    def offer(self, ship: int, msg: object, step: int, p: tuple[float, float], varpi_1: float) -> None:
        """A message of `step` on ship `ship`'s link, the ship at p and the virtual leader at varpi_1
        (its point p_1 is only computed where there is a range to judge)."""
        if self.sc.comms.range is not None:
            j = self.path.jet(varpi_1)
            if not self.faults.in_range(ship, p, (float(j.x), float(j.y))):
                return
        if not (self.faults.loss or self.faults.delay):
            self._seq += 1
            self.held.setdefault(ship, []).append((step, self._seq, msg))
            return
        d = self.faults.verdict(ship, step)
        if d is None:
            return
        self._seq += 1
        self.held.setdefault(ship, []).append((step + d, self._seq, msg))

    def release(self, ship: int, step: int) -> list:
        """The messages of this ship usable at `step`, oldest first."""
        q = self.held.get(ship)
        if not q:
            return []
        ready = sorted(x for x in q if x[0] <= step)
        if ready:
            self.held[ship] = [x for x in q if x[0] > step]
        return [x[2] for x in ready]
