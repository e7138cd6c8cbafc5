"""Faults on the coordination links of strategic path following, as pure bookkeeping: seeded loss
and delay of the leader's broadcast to a ship (applied where the vessel takes it in) and of a
ship's feedback (applied where the leader takes it in), and the range model (`[comms] range`, in
the spirit of MOOS-IvP's uFldNodeComms: a ship farther than that from the virtual leader's point
p_1 neither hears the leader nor is heard by it).

All in simulation time and message order, so that the in-process engine and a lockstep fleet
drop and delay the same messages: one generator per fault, drawn once per message in its window.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

from fleet.faults import FeedbackDelayFault, FeedbackLossFault, LeaderDelayFault, LeaderLossFault
from fleet.scenario import Scenario

HALF = 1e-9


@dataclass
class LinkFaults:
    """One direction's loss and delay faults ("leader": leader -> ship, "feedback": ship -> leader)."""

    sc: Scenario
    direction: str
    rng: dict[int, random.Random] = field(default_factory=dict)
    dropped: dict[int, int] = field(default_factory=dict)  # ship -> messages lost by a fault
    delayed: dict[int, int] = field(default_factory=dict)  # ship -> messages delayed by a fault
    out_of_range: dict[int, int] = field(default_factory=dict)  # ship -> messages cut by the range model

    def __post_init__(self) -> None:
        loss = LeaderLossFault if self.direction == "leader" else FeedbackLossFault
        delay = LeaderDelayFault if self.direction == "leader" else FeedbackDelayFault
        self.loss = [(i, f) for i, f in enumerate(self.sc.faults) if isinstance(f, loss)]
        self.delay = [(i, f) for i, f in enumerate(self.sc.faults) if isinstance(f, delay)]
        self.rng = {i: random.Random(f.seed) for i, f in self.loss}

    def verdict(self, ship: int, t: float) -> int | None:
        """For a message on ship `ship`'s link sent at simulation time t: None if lost, else how many
        steps later it may be used (0: at once)."""
        for i, f in self.loss:
            if f.ship == ship and f.t - HALF <= t < f.t + f.duration - HALF:
                if self.rng[i].random() < f.probability:
                    self.dropped[ship] = self.dropped.get(ship, 0) + 1
                    return None
        for _, f in self.delay:
            if f.ship == ship and f.t - HALF <= t < f.t + f.duration - HALF:
                self.delayed[ship] = self.delayed.get(ship, 0) + 1
                return max(1, int(round(f.delay_ms / 1000.0 / self.sc.timing.dt)))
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

    def offer(self, ship: int, msg: object, step: int, t: float, p: tuple[float, float], varpi_1: float) -> None:
        """A message of `step` sent at time t on ship `ship`'s link, the ship at p and the virtual
        leader at varpi_1 (its point p_1 is only computed where there is a range to judge)."""
        if self.sc.comms.range is not None:
            j = self.path.jet(varpi_1)
            if not self.faults.in_range(ship, p, (float(j.x), float(j.y))):
                return
        if not (self.faults.loss or self.faults.delay):
            self._seq += 1
            self.held.setdefault(ship, []).append((step, self._seq, msg))
            return
        d = self.faults.verdict(ship, t)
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
