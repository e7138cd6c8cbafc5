"""A vessel process's step machine: the states, events and leader broadcasts it takes in, the commands,
telemetry, feedback and events it answers with, and its waiting rules. No clock, thread, network or
encoding: the vessel node (launch/vessel_node.py) and the in-process engine drive it alike.

Inputs: `state` (a decoded state of one of its ships), `bad` (a message that could not be decoded),
`event` (a run event), `leader` (the leader's broadcast), `leader_token` (its liveliness), and
`deadline` (the driver's clock says a step waiting for its leader message has waited long enough).
Outputs: `Out` records, the one output type of every machine (plant.machine and fleet.leader_machine
import it from here).

The waiting rule (strategic path following, lockstep): a group whose states of step k are all in
answers at once if it holds leader(k), the leader is gone, or a member is on the open-loop leader
(it takes the leader back only at the step of a broadcast it holds in time), or, after step 0, it was
not there for step k - 1 (a restarted vessel, or one thawed after its link was dropped: leader(k)
went out before it was back); otherwise the step waits for leader(k) or the deadline (then
`leader_late`, and the vessels dead-reckon).

The leader's kill lands before the states of its step go out (`fleet.faults.landings`): in
lockstep a complete step of a leader kill waits until the leader's token is gone, then is answered
without it, as the in-process engine answers it, whenever this vessel hears of the loss. A leader
frozen past its lapse sends nothing after its freeze's step: the steps up to its lapse's are
answered late at once (`leader_late`, as at their deadline), and the lapse's step waits for its
token to go, however long the lease takes.

A vessel whose own freeze lapsed (`fleet.faults.landings`: its session was closed during the freeze)
takes, in lockstep, no states of the steps from its freeze's to its thaw's (a woken process may
still find some in its socket; the in-process engine's twin lost them with its session), and it sees
every remote token vanish and come back as its session reconnects on the thaw: it takes no change of
the leader's token from its freeze until the first states after its thaw, as a process that heard
nothing while it was cut off (the in-process engine delivers none to it).
"""

from __future__ import annotations

import heapq
from typing import NamedTuple

import msgspec
import numpy as np

from fleet import messages as m
from fleet.faults import MeasurementDropoutFault, landings, measurement_dropped
from fleet.plugins import PluginError
from fleet.scenario import Scenario
from fleet.sea import Measured, ShipNormals, measure, seen
from fleet.sea_spec import sensor_model
from fleet.vessel import VesselCore

CONTROLLER_FAILED = "controller_failed"  # the event a vessel whose plug-in failed says on its ship's events key
KEEP_LEADER_STEPS = 1000  # leader broadcasts older than this many steps before the newest are forgotten


class Out(NamedTuple):
    """One message a machine emits (every machine: plant, vessel, leader): its topic (the name of
    its key in fleet.messages.Keys: state, clock, events, stats, cmd, guidance, feedback, leader,
    ship_events, leader_events), the ship whose key it goes on (None: a run-wide key), the message."""

    topic: str
    ship: int | None
    msg: msgspec.Struct


class Measuring:
    """What the vessels of one machine measure of their ships (`[sensors]`, docs/sea.md): the true
    states of a step in, the states the law reads out (fleet.sea: `measure`, then `seen`).

    Each ship's noise comes from its own stream (seed, "sensors", ship id), six normals per sample;
    the sample of step k is sample j = k // every and always takes normals 6 j .. 6 j + 5 of that
    stream, so the draws are a function of the step alone: the same in a group of ships or alone,
    in either engine, and for a vessel that starts late (a restart) or misses steps (a freeze), which
    skips the normals of the samples it was not there for. A vessel's first state is always measured
    (it starts from a measurement), with the normals of its step's sample."""

    def __init__(self, sc: Scenario, ships: list[int]):
        assert sc.sensors is not None
        self.dt = sc.timing.dt
        self.model = sensor_model(sc.sensors, self.dt, ships)
        self.normals = ShipNormals(sc.sensors.seed, "sensors", ships)
        self.next_sample = 0  # the sample whose normals are next in every ship's stream
        self.held: Measured | None = None
        self.ships = list(ships)
        self.drops = [f for f in sc.faults if isinstance(f, MeasurementDropoutFault)]

    def dropped(self, step: int) -> np.ndarray:
        """Which ships' samples a measurement_dropout window withholds at this step."""
        if not self.drops:
            return np.zeros(len(self.ships), dtype=bool)
        return np.array(measurement_dropped(self.drops, self.ships, step, self.dt), dtype=bool)

    def states(self, states: list[m.ShipState]) -> list[m.ShipState]:
        """The states of one step (one per ship, in the machine's order) as the law reads them."""
        step = states[0].step
        every = self.model.every
        j = step // every
        sampled = self.held is None or step % every == 0
        if sampled and j < self.next_sample:  # a step answered again (its sample was drawn): held
            sampled = False
        if sampled:
            if j > self.next_sample:
                self.normals.draw(6 * (j - self.next_sample))  # the samples this vessel was not there for
            self.next_sample = j + 1
            eta = np.array([st.eta for st in states], dtype=float)
            nu = np.array([st.nu for st in states], dtype=float)
            self.held, _ = measure(self.model, self.held, step, eta, nu, self.normals, self.dropped(step))
        eta_m, nu_m = seen(self.model, self.held, step, self.dt)
        return [msgspec.structs.replace(st, eta=tuple(e), nu=tuple(v))
                for st, e, v in zip(states, eta_m.tolist(), nu_m.tolist(), strict=True)]


class VesselMachine:
    def __init__(self, sc: Scenario, ships: list[int], core: object | None = None):
        self.sc = sc
        self.ships = list(ships)
        self.core = core if core is not None else VesselCore(sc, self.ships)
        self.sensors = Measuring(sc, self.ships) if sc.sensors is not None else None
        self.ids = set(self.ships)
        self.follow = sc.path_following
        self.realtime = sc.timing.mode == "realtime"
        self.last_step = sc.steps
        self.pending: dict[int, dict[int, m.ShipState]] = {}
        self.leader_msgs: dict[int, m.Leader] = {}
        self._leader_steps: list[int] = []  # heap of the steps in leader_msgs (the oldest forgotten first)
        self.waiting: list[int] = []  # steps complete and waiting for their leader message, oldest first
        self.leader_present = False
        self.newest_leader: m.Leader | None = None
        self.started = False  # it has answered a step
        self.newest_states: int | None = None  # the newest step whose states are all in
        # lockstep: its own lapsed freezes, as the steps from the one before the freeze up to the thaw;
        # while the newest states it holds are of one of them, leader tokens are not taken
        lands, lapsed = landings(sc, sc.timing.dt, sc.timing.deadline_ms) if not self.realtime else ([], [])
        # lockstep: the states sent while its own freeze lapsed (from the freeze's step to the thaw's)
        # went to a session the lapse closed: what a woken process may still find of them is not taken
        self.gone = [range(f.frozen, f.thawed) for f in lapsed if f.ship in ships]
        self.cut_off = [range(f.frozen - 1, f.thawed) for f in lapsed if f.ship in ships] if self.follow else []
        # lockstep: the steps the leader is killed at (its token gone before their states go out)
        self.leader_goes = {c.step for c in lands if c.ship is None and not c.up and not c.lapse}
        # lockstep: the leader frozen past its lapse: the steps after its freeze's whose broadcast will
        # not come (their deadline has passed at once), and its lapse's step (waits for the token to go)
        self.leader_stopped = {k for f in lapsed if f.ship is None for k in range(f.frozen + 1, f.lapsed)}
        self.leader_lapses = {f.lapsed for f in lapsed if f.ship is None}
        self.bad = 0
        self.bad_by_reason: dict[str, int] = {}
        self.ended = False
        self.failed: PluginError | None = None  # its plug-in controller failed: it answers nothing more
        self.out: list[Out] = []

    def take(self) -> list[Out]:
        out, self.out = self.out, []
        return out

    # -- inputs ----------------------------------------------------------------------------------
    def bad_message(self, kind: str, reason: str) -> None:
        self.bad += 1
        k = f"{kind}/{reason}"
        self.bad_by_reason[k] = self.bad_by_reason.get(k, 0) + 1

    def event(self, ev: m.Event) -> None:
        """A run event: the plant's run_ended after its last step ends this vessel; one announced
        earlier is not the plant's (counted, dropped)."""
        if ev.kind != "run_ended":
            return
        if ev.step is None or ev.step < self.last_step:
            self.bad_message("events", "out_of_place")
            return
        self.ended = True

    def state(self, st: m.ShipState, right_key: bool = True) -> None:
        """A state off the key `right_key` says is that ship's own state key."""
        if self.failed is not None:
            return
        if st.ship not in self.ids or not right_key:
            self.bad_message("state", "wrong_key")
            return
        if self.gone and any(st.step in r for r in self.gone):
            return
        slot = self.pending.setdefault(st.step, {})
        slot[st.ship] = st
        if len(slot) == len(self.ships):
            follows = self.newest_states == st.step - 1
            if self.newest_states is None or st.step > self.newest_states:
                self.newest_states = st.step
            if self._waits_for_leader(st.step, follows):
                self.waiting.append(st.step)  # lockstep: answered with leader(k) when it comes
                if st.step in self.leader_stopped:
                    self.deadline(st.step)
                return
            self._answer_step(st.step, with_leader=follows or st.step == 0 or self.realtime)

    def leader(self, lm: m.Leader) -> None:
        if self.newest_leader is None or lm.step > self.newest_leader.step:
            self.newest_leader = lm
        if self.realtime:  # judged on each ship's link as it arrives; the answers take what got through
            self.core.receive(lm)
        if lm.step not in self.leader_msgs:
            heapq.heappush(self._leader_steps, lm.step)
        self.leader_msgs[lm.step] = lm
        if len(self.leader_msgs) > KEEP_LEADER_STEPS:  # every step older than the newest's window
            steps = self._leader_steps
            while steps[0] < lm.step - KEEP_LEADER_STEPS:
                del self.leader_msgs[heapq.heappop(steps)]
        if lm.step in self.waiting and not (lm.step in self.leader_goes and self.leader_present):
            self.waiting.remove(lm.step)
            self._answer_step(lm.step)

    def leader_token(self, up: bool) -> None:
        """The leader's token gone: fall back to the open-loop leader (U* = U_1) from the last message.
        Back: its next message is taken (until then the fallback holds, so all vessels stay alike)."""
        if up == self.leader_present or self.failed is not None or any(self.newest_states in r for r in self.cut_off):
            return
        self.leader_present = up
        if up:
            return
        for sid, c in self.core.controllers.items():
            c.leader_lost = True
            if c.last_step is not None:  # under way (not a leader that never came)
                self._event("leader_lost", sid, c.last_step)
        self.answer_waiting(late=False)

    def deadline(self, step: int) -> None:
        """Step `step` waited for its leader message as long as it may: answered dead-reckoning. Not
        at the step its frozen leader's token lapses during (lockstep): that step waits for it."""
        if step in self.leader_lapses and self.leader_present:
            return
        if step in self.waiting:
            self.waiting.remove(step)
            for sid in self.ships:
                self._event("leader_late", sid, step)
            self._answer_step(step)

    def answer_waiting(self, late: bool) -> None:
        """Answer every waiting step (the leader is gone, or, `late`, all waited past the deadline)."""
        for step in sorted(self.waiting):
            if late:
                self.deadline(step)
            else:
                self.waiting.remove(step)
                self._answer_step(step)

    # -- answers ---------------------------------------------------------------------------------
    def _waits_for_leader(self, step: int, follows: bool) -> bool:
        """Lockstep path following: does a complete step k wait for leader(k)? Not when it holds it,
        the leader is gone, or a member is on the open-loop leader; nor, after step 0, when this
        vessel was not there for step k - 1 (`follows`: it held the states of k - 1): a restarted
        vessel, or one thawed after its link was dropped; the leader's message of step k went out
        before it was back, so it answers that first step dead-reckoning, at once."""
        if step in self.leader_goes and self.leader_present:
            return True  # the leader's kill: answered once its token is gone (or at the deadline)
        return (self.follow and not self.realtime and step not in self.leader_msgs and self.leader_present
                and not self._any_lost() and (step == 0 or follows))

    def _any_lost(self) -> bool:
        return any(c.leader_lost for c in self.core.controllers.values())

    def _event(self, kind: str, ship: int, step: int | None, detail: dict | str = "") -> None:
        t = step * self.sc.timing.dt if step is not None else 0.0
        self.out.append(Out("ship_events", ship, m.Event(m.SCHEMA_VERSION, t, kind, ship, detail, step)))

    def _answer_step(self, step: int, with_leader: bool = True) -> None:
        """Answer a step whose states are all in; `with_leader` False: without the leader's message of
        the step even if it holds it (it was not there for the step before: that message went out
        before it was back, in the in-process engine always, in a distributed fleet almost always)."""
        slot = self.pending.get(step)
        if slot is None or len(slot) < len(self.ships):
            return
        if len(self.pending) == 1:  # (the rule below, for the usual case: only this step pending)
            self.pending.clear()
        else:
            for old in [s for s in self.pending if s <= step]:
                del self.pending[old]
        lm = None
        was_lost: set[int] = set()
        if self.follow:
            lm = None if self.realtime or not with_leader else self.leader_msgs.get(step)  # realtime: in the core
            if lm is not None and not self.leader_present:
                lm = None  # the last broadcast of a leader already gone does not bring it back
            was_lost = {sid for sid, c in self.core.controllers.items() if c.leader_lost}
        states = [slot[sid] for sid in self.ships]
        if self.sensors is not None:
            states = self.sensors.states(states)
        try:
            cmds, guid = self.core.answer(states, lm)
        except PluginError as exc:  # stops this vessel, as a kill would: no command of this step goes out
            self._fail(exc, step)
            return
        if self.sensors is not None:  # the guidance says what the law read
            guid = [msgspec.structs.replace(g, eta_measured=st.eta, nu_measured=st.nu)
                    for g, st in zip(guid, states, strict=True)]
        self.started = True
        for sid in sorted(was_lost):
            if not self.core.controllers[sid].leader_lost:
                self._event("leader_back", sid, step)
        out = self.out
        for c in cmds:  # commands first: they are on the plant's critical path, telemetry is not
            out.append(Out("cmd", c.ship, c))
        if self.follow:
            for fb in self.core.feedback():
                out.append(Out("feedback", fb.ship, fb))
        for g in guid:
            out.append(Out("guidance", g.ship, g))

    def _fail(self, exc: PluginError, step: int) -> None:
        """A plug-in controller failed: say it on its ship's events key, and take no more input."""
        self.failed = exc
        self.ended = True
        self.waiting.clear()
        self.pending.clear()
        self._event(CONTROLLER_FAILED, exc.ship, step, {"plugin": exc.spec, "error": str(exc)})

    def counts(self) -> dict:
        return {"bad": self.bad, "bad_by_reason": dict(self.bad_by_reason),
                "leader_links": self.core.link_counts() if hasattr(self.core, "link_counts") else {}}
