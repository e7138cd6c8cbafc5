"""Faults on the vessel -> plant command links, pure and in simulation time: a lost command never
arrives (the ship keeps its last one), a delayed one takes effect `delay_ms` of simulation time
later. Which commands are lost or delayed is `fleet.links.LinkFaults`, the rule every link follows;
here the delayed ones wait for their step.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

from fleet.links import LinkFaults
from fleet.messages import Command
from fleet.scenario import Scenario

LOST = -1  # `CommandLink.verdict`: the command never arrives


@dataclass
class CommandLink:
    sc: Scenario
    in_flight: list[tuple[int, int, Command]] = field(default_factory=list)  # heap of (due step, seq, command)
    _seq: int = 0

    def __post_init__(self) -> None:
        self.faults = LinkFaults(self.sc, "command")

    @property
    def dropped_by_fault(self) -> dict[int, int]:  # ship -> commands lost
        return self.faults.dropped

    @property
    def delayed_by_fault(self) -> dict[int, int]:  # ship -> commands delayed
        return self.faults.delayed

    def verdict(self, ship: int, step: int) -> int:
        """For a command of ship `ship` arriving while the plant is at `step`: LOST, or the number of
        steps it is held on the link (0: it takes effect now)."""
        held = self.faults.verdict(ship, step)
        return LOST if held is None else held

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
