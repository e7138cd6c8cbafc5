"""Faults a scenario schedules: the kinds (each `[[faults]]` table), which part of the system
applies each, and the one rule for the step a fault lands on.

The launcher acts on processes (`PROCESS_FAULT_KINDS`, `RecorderKillFault`: `process_faults` is its
schedule), the plant on the sea and the command links (`fleet.links` on the leader's links); all of
them turn a fault's time into a step with `fault_step`. The rules across fields (a ship that exists,
a restart after a kill) are checked with the rest of the scenario in `fleet.validation`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated, Literal, NamedTuple, Protocol

from fleet.spec import POSITIVE, Doc, Range, Spec, Vec3

_T = Doc("when the fault starts, in simulation time", "s", also="within the run: [0, timing.duration)", example=30.0)
_SHIP = Doc("the ship it acts on", also="a ship of the scenario", example=1)
_PROCESS_SHIP = Doc("the ship whose vessel process it hits", also="given unless target = \"leader\"", example=1)
_TARGET = Doc("\"leader\": the formation leader's process instead of a ship's",
              also="\"leader\" only under [formation] strategy = \"path_following\"")
_DURATION = Doc("how long the fault lasts, in simulation time", "s", POSITIVE, example=10.0)
_PROBABILITY = Doc("the chance each message in the window is lost", rule=Range(0.0, 1.0, True, True), example=0.5)
_SEED = Doc("seeds the loss draws: the same seed loses the same messages")
_DELAY = Doc("how long each message in the window is held, in simulation time: rounded to whole steps of "
             "timing.dt, at least one", "ms", POSITIVE, example=200.0)


class _LinkLoss(Spec):
    """The fields of every loss fault on a link (its kinds below)."""

    ship: Annotated[int, _SHIP]
    t: Annotated[float, _T]
    duration: Annotated[float, _DURATION]
    probability: Annotated[float, _PROBABILITY]
    seed: Annotated[int, _SEED] = 0


class _LinkDelay(Spec):
    """The fields of every delay fault on a link (its kinds below)."""

    ship: Annotated[int, _SHIP]
    t: Annotated[float, _T]
    duration: Annotated[float, _DURATION]
    delay_ms: Annotated[float, _DELAY]


class KillFault(Spec, tag="kill", tag_field="kind", kw_only=True):
    """SIGKILL to a vessel's (or the leader's) process, by the launcher; the plant marks it lost. A
    process is killed again only after a `restart`."""

    ship: Annotated[int | None, _PROCESS_SHIP] = None
    t: Annotated[float, _T]
    target: Annotated[Literal["ship", "leader"], _TARGET] = "ship"


class RestartFault(Spec, tag="restart", tag_field="kind", kw_only=True):
    """Start a killed process again; it rejoins. Only after a `kill` of the same ship (or the leader)."""

    ship: Annotated[int | None, _PROCESS_SHIP] = None
    t: Annotated[float, _T]
    target: Annotated[Literal["ship", "leader"], _TARGET] = "ship"


class FreezeFault(Spec, tag="freeze", tag_field="kind", kw_only=True):
    """SIGSTOP to a process, SIGCONT after `duration`; lost after the 1 s liveliness lease."""

    ship: Annotated[int | None, _PROCESS_SHIP] = None
    t: Annotated[float, _T]
    duration: Annotated[float, _DURATION]
    target: Annotated[Literal["ship", "leader"], _TARGET] = "ship"


class CommandLossFault(_LinkLoss, tag="command_loss", tag_field="kind"):
    """A ship's commands lost on their way to the plant (seeded); the ship keeps its last command."""


class CommandDelayFault(_LinkDelay, tag="command_delay", tag_field="kind"):
    """A ship's commands held on their way to the plant, inside the plant."""


class LeaderLossFault(_LinkLoss, tag="leader_loss", tag_field="kind"):
    """The leader's broadcast lost on its way to ship `ship` (seeded), where the vessel takes it in
    (path following)."""


class LeaderDelayFault(_LinkDelay, tag="leader_delay", tag_field="kind"):
    """The leader's broadcast to ship `ship` held, where the vessel takes it in (path following)."""


class FeedbackLossFault(_LinkLoss, tag="feedback_loss", tag_field="kind"):
    """Ship `ship`'s feedback lost on its way to the leader (seeded), where the leader takes it in
    (path following)."""


class FeedbackDelayFault(_LinkDelay, tag="feedback_delay", tag_field="kind"):
    """Ship `ship`'s feedback to the leader held, where the leader takes it in (path following)."""


class ThrustLimitFault(Spec, tag="thrust_limit", tag_field="kind"):
    """From `t` on, the plant saturates the ship's thrust at `limit`, per axis."""

    ship: Annotated[int, _SHIP]
    t: Annotated[float, _T]
    limit: Annotated[Vec3, Doc("the bounds [|X|, |Y|, |N|]", "N, N, N m", Range(0.0, each="axis limit"),
                               example=[1.0, 1.0, 1.0])]


class DisturbanceFault(Spec, tag="disturbance", tag_field="kind"):
    """From `t` on, the environmental force is this one (every ship)."""

    t: Annotated[float, _T]
    magnitude: Annotated[float, Doc("the new force's size", "N", example=2.0)]
    from_deg: Annotated[float, Doc("where it comes FROM, compass (0: from the north)", "deg", example=90.0)]


class RecorderKillFault(Spec, tag="recorder_kill", tag_field="kind"):
    """SIGKILL to the recorder: the file is cut there (`fleet recover` makes it valid)."""

    t: Annotated[float, _T]


class MeasurementDropoutFault(Spec, tag="measurement_dropout", tag_field="kind"):
    """Ship `ship`'s vessel receives no new measurement over [t, t + duration): it holds (or dead
    reckons from) its last one (`fleet.sea.measure`)."""

    ship: Annotated[int, _SHIP]
    t: Annotated[float, _T]
    duration: Annotated[float, _DURATION]


FaultSpec = (KillFault | RestartFault | FreezeFault | CommandLossFault | CommandDelayFault | ThrustLimitFault
             | DisturbanceFault | RecorderKillFault | LeaderLossFault | LeaderDelayFault | FeedbackLossFault
             | FeedbackDelayFault | MeasurementDropoutFault)

PROCESS_FAULT_KINDS = (KillFault, RestartFault, FreezeFault)  # act on a vessel's (or the leader's) whole process
COORDINATION_LINK_FAULTS = (LeaderLossFault, LeaderDelayFault, FeedbackLossFault, FeedbackDelayFault)


class _Timing(Protocol):
    @property
    def duration(self) -> float: ...


class FaultPlan(Protocol):
    """What the schedule reads of a scenario (`fleet.scenario.Scenario`): its faults and its length."""

    @property
    def faults(self) -> Sequence[FaultSpec]: ...

    @property
    def timing(self) -> _Timing: ...


def fault_step(t: float, dt: float) -> int:
    """The step a fault due at time t lands on, whatever acts on it (the plant, the launcher, the
    replay): the step k with k dt - dt/2 <= t < k dt + dt/2."""
    k = math.floor(t / dt + 0.5)
    for c in (k, k - 1, k + 1):  # the rounding above may be one off at a boundary
        if c * dt - 0.5 * dt <= t < c * dt + 0.5 * dt:
            return c
    return k


TOKEN_LEASE_MS = 1000  # a node's session lease: a frozen member's token vanishes about this long after it stops


def lease_steps(deadline_ms: float, lease_ms: float = TOKEN_LEASE_MS) -> int:
    """The step, counted from a freeze's own (1), during which the frozen process's liveliness token
    lapses, in lockstep: a lockstep step that waits on a frozen member lasts its deadline, so its
    lease runs out during the ceil(lease / deadline)-th of them. Both engines land the lapse there."""
    return max(1, math.ceil(lease_ms / deadline_ms - 1e-9))


def window_open(t: float, duration: float, step: int, dt: float) -> bool:
    """A fault window [t, t + duration) covers `step`: from the step its start lands on, up to and not
    including the step its end lands on (`fault_step` both), whatever acts on it."""
    return fault_step(t, dt) <= step < fault_step(t + duration, dt)


def steps_held(delay_ms: float, dt: float) -> int:
    """The steps a message delayed by delay_ms is held on its link: the nearest, at least one."""
    return max(1, fault_step(delay_ms / 1000.0, dt))


def process_faults(sc: FaultPlan) -> list[tuple[float, str, int | None, int]]:
    """(t, action, ship, index) of every fault the launcher applies to processes, in time order;
    a freeze becomes a 'freeze' and a 'thaw'."""
    out = []
    for i, f in enumerate(sc.faults):
        pre = "leader_" if getattr(f, "target", "ship") == "leader" else ""
        if isinstance(f, KillFault):
            out.append((f.t, pre + "kill", f.ship, i))
        elif isinstance(f, RestartFault):
            out.append((f.t, pre + "restart", f.ship, i))
        elif isinstance(f, FreezeFault):
            out.append((f.t, pre + "freeze", f.ship, i))
            out.append((min(f.t + f.duration, sc.timing.duration), pre + "thaw", f.ship, i))
        elif isinstance(f, RecorderKillFault):
            out.append((f.t, "recorder_kill", None, i))
    return sorted(out)


def measurement_dropped(faults: Sequence[FaultSpec], ship_ids: Sequence[int], step: int, dt: float) -> list[bool]:
    """For each ship (in `ship_ids` order): a measurement dropout window covers `step`."""
    windows = [f for f in faults if isinstance(f, MeasurementDropoutFault)]
    return [any(f.ship == sid and window_open(f.t, f.duration, step, dt) for f in windows) for sid in ship_ids]


class Landing(NamedTuple):
    """A process's liveliness change as lockstep lands it (`landings`): at plant step `step`, the
    vessel of ship `ship` (None: the formation leader) goes (`up` False) or comes back (`up` True):
    before the states of the step go out, or, a freeze's lapse (`lapse`), after."""

    step: int
    ship: int | None
    up: bool
    lapse: bool = False


class LapsedFreeze(NamedTuple):
    """A freeze whose token lapses before its thaw (`landings`): frozen at step `frozen`, its token
    gone during step `lapsed`, back at the thaw's step `thawed`."""

    ship: int | None
    frozen: int
    lapsed: int
    thawed: int


def landings(sc: FaultPlan, dt: float, deadline_ms: float) -> tuple[list[Landing], list[LapsedFreeze]]:
    """Where, in lockstep, each scheduled process fault changes who is alive, in plant steps: a kill
    at its step k, a restart at k (a live process first goes, then the new one comes), a freeze's
    lapse during step k + L - 1 (L = `lease_steps`) if that comes before its thaw (the thaw's step
    then brings it back), else none. The plant lands the vessels' changes there (plant.machine), and
    every other node of a lockstep fleet takes each change as landing there too: the leader the
    members', the vessels the leader's. Returns the changes in step order, and the lapsed freezes."""
    lease = lease_steps(deadline_ms)
    up: dict[int | None, bool] = {}
    lapse: dict[int | None, tuple[int, int]] = {}  # frozen target -> (freeze step, lapse step)
    out: list[Landing] = []
    lapsed: list[LapsedFreeze] = []
    for t, action, ship, _ in process_faults(sc):
        target = None if action.startswith("leader_") else ship
        kind = action.removeprefix("leader_")
        if kind == "recorder_kill":
            continue
        k = fault_step(t, dt)
        if target in lapse:  # a frozen process's next order: it lapsed before it, or never
            frozen, at = lapse.pop(target)
            if at < k and up.get(target, True):
                out.append(Landing(at, target, False, lapse=True))
                up[target] = False
                if kind == "thaw":
                    lapsed.append(LapsedFreeze(target, frozen, at, k))
                    out.append(Landing(k, target, True))
                    up[target] = True
                    continue
        if kind == "kill" and up.get(target, True):
            out.append(Landing(k, target, False))
            up[target] = False
        elif kind == "restart":
            if up.get(target, True):
                out.append(Landing(k, target, False))
            out.append(Landing(k, target, True))
            up[target] = True
        elif kind == "freeze" and up.get(target, True):
            lapse[target] = (k, k + lease - 1)
    for target, (_, at) in lapse.items():  # frozen to the end of the run
        out.append(Landing(at, target, False, lapse=True))
    return sorted(out, key=lambda x: x.step), lapsed
