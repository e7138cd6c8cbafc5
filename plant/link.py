"""Faults on the vessel -> plant command links, pure and in simulation time: a lost command never
arrives (the ship keeps its last one), a delayed one takes effect `delay_ms` of simulation time
later. One seeded generator per loss fault, drawn once per command in its window, so a run with the
same scenario loses the same commands.
"""

from __future__ import annotations

import heapq
import random
from dataclasses import dataclass, field

from fleet.faults import CommandDelayFault, CommandLossFault
from fleet.messages import Command
from fleet.scenario import Scenario

LOST = -1  # `CommandLink.verdict`: the command never arrives


@dataclass
class CommandLink:
    sc: Scenario
    dropped_by_fault: dict[int, int] = field(default_factory=dict)  # ship -> commands lost
    delayed_by_fault: dict[int, int] = field(default_factory=dict)  # ship -> commands delayed
    in_flight: list[tuple[int, int, Command]] = field(default_factory=list)  # heap of (due step, seq, command)
    _seq: int = 0

    def __post_init__(self) -> None:
        self.loss = [(i, f) for i, f in enumerate(self.sc.faults) if isinstance(f, CommandLossFault)]
        self.delay = [f for f in self.sc.faults if isinstance(f, CommandDelayFault)]
        # one generator per fault: two loss windows on one ship each draw from their own seed
        self.rng = {i: random.Random(f.seed) for i, f in self.loss}

    def verdict(self, ship: int, t: float) -> int:
        """For a command of ship `ship` arriving at simulation time t: LOST, or the number of steps it
        is held on the link (0: it takes effect now)."""
        for i, f in self.loss:
            if f.ship == ship and f.t <= t < f.t + f.duration and self.rng[i].random() < f.probability:
                self.dropped_by_fault[ship] = self.dropped_by_fault.get(ship, 0) + 1
                return LOST
        for f in self.delay:
            if f.ship == ship and f.t <= t < f.t + f.duration:
                self.delayed_by_fault[ship] = self.delayed_by_fault.get(ship, 0) + 1
                return max(1, int(round(f.delay_ms / 1000.0 / self.sc.timing.dt)))
        return 0

    def hold(self, cmd: Command, due: int) -> None:
        """Keep a delayed command on the link until step `due`."""
        self._seq += 1
        heapq.heappush(self.in_flight, (due, self._seq, cmd))

    def land(self, step: int) -> list[Command]:
        """The held commands due at or before `step`, in the order they are due (then sent)."""
        out = []
        while self.in_flight and self.in_flight[0][0] <= step:
            out.append(heapq.heappop(self.in_flight)[2])
        return out

    def forget(self, ship: int) -> None:
        """Drop what is still on this ship's link (a lost member's delayed command must not bring its
        thrust back)."""
        self.in_flight = [x for x in self.in_flight if x[2].ship != ship]
        heapq.heapify(self.in_flight)
