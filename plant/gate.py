"""The plant's command gate, pure: what a command goes through between arriving off the wire and
being applied to a step. Every reason for refusing one is counted; nothing a payload holds can raise."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

from fleet import messages as m
from fleet.scenario import Scenario

KEEP_PUBLISH_TIMES = 10_000  # steps: an answer older than this is too late to time (and still applied)
LATE_ANSWER = "late_answer"  # lockstep: the first answer to a step the plant went on without; not bad
BAD_KINDS = (*m.BAD_REASONS, "implausible_thrust", "stale_step", "future_step", "unknown_ship", "wrong_key")
RATE_LIMITED = "rate_limited"  # over one command per ship per step (fleet.topics.KeyBudget): listed once there are any
@dataclass
class CommandGate:
    """What a command goes through between arriving and being valid for a step (pure, testable)."""

    sc: Scenario
    plausible: Callable[[tuple[float, float, float]], bool]  # the hull's physical bound on a command
    bad: dict[str, int] = field(default_factory=lambda: dict.fromkeys(BAD_KINDS, 0))
    # ship -> the steps the plant went on without its answer (stale or lost), oldest first, unanswered
    awaited: dict[int, OrderedDict[int, None]] = field(default_factory=dict)
    late_answers: int = 0
    newest: dict[int, int] = field(default_factory=dict)  # ship -> the newest step a command was taken for

    def __post_init__(self) -> None:
        self.ship_ids = set(self.sc.ship_ids)

    def check(self, key: str, data: bytes, step: int, accept_older: bool = False
              ) -> tuple[m.Command | None, str | None]:
        """(command, None) if valid for `step` (or, in realtime, an older step), else (None, reason);
        the reason is counted: as a bad message, or as a late answer (dropped, but not bad)."""
        reason = self._reason(key, data, step, accept_older)
        if isinstance(reason, str):
            if reason == LATE_ANSWER:
                self.late_answers += 1
            else:
                self.bad[reason] += 1
            return None, reason
        return reason, None

    def newer(self, cmd: m.Command) -> bool:
        """Take `cmd` as the ship's newest answer if it answers a later step than the one it holds
        (realtime: a late answer still newer than the ship's command is applied; an older one is not)."""
        if cmd.step <= self.newest.get(cmd.ship, -1):
            return False
        self.taken(cmd)
        return True

    def taken(self, cmd: m.Command) -> None:
        """`cmd` answers the step the plant is at and is taken for it."""
        self.newest[cmd.ship] = cmd.step

    def went_on_without(self, ship: int, step: int) -> None:
        """The plant went on without this ship's answer to `step` (it was stale or lost): the answer
        may still come, late (a thawed member works through the states it slept over)."""
        steps = self.awaited.setdefault(ship, OrderedDict())
        steps[step] = None
        if len(steps) > KEEP_PUBLISH_TIMES:  # a member that never answers again: forget the oldest
            steps.popitem(last=False)

    def judge(self, key_ship: int | None, cmd: m.Command, step: int, accept_older: bool = False
              ) -> m.Command | str:
        """`check` for a command already decoded off the key of ship `key_ship` (`m.ship_of_key`): the
        command, or the reason it is refused (counted)."""
        reason = self._judge(key_ship, cmd, step, accept_older)
        if isinstance(reason, str):
            if reason == LATE_ANSWER:
                self.late_answers += 1
            else:
                self.bad[reason] += 1
        return reason

    def _reason(self, key: str, data: bytes, step: int, accept_older: bool) -> m.Command | str:
        try:
            cmd = m.decode("cmd", data)
        except m.BadMessage as exc:
            return exc.reason
        return self._judge(m.ship_of_key(key), cmd, step, accept_older)

    def _judge(self, key_ship: int | None, cmd: m.Command, step: int, accept_older: bool) -> m.Command | str:
        if cmd.ship not in self.ship_ids:
            return "unknown_ship"
        if key_ship != cmd.ship:
            return "wrong_key"
        if not self.plausible(cmd.tau):
            return "implausible_thrust"
        if cmd.step < step and not accept_older:
            late = self.awaited.get(cmd.ship)
            if late is not None and cmd.step in late:
                del late[cmd.step]  # once: the same step again is a stale message
                return LATE_ANSWER
            return "stale_step"
        if cmd.step > step:
            return "future_step"
        return cmd
