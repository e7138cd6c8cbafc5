"""The in-process engine: the nodes' own step machines (plant.machine, fleet.vessel_machine,
fleet.leader_machine) on an in-memory bus, driven by a deterministic scheduler that delivers each
message as a lockstep fleet does, and that applies process faults at the machine level.

One plant step k, in the order a lockstep fleet's messages go:
  1. the leader's turn: feedback(k - 1) is in from every live member, leader(k) goes out;
  2. the process faults due at k (fault_due, fault; then the machine-level act and fault_applied);
  3. the plant's faults, states k and the clock; each live vessel answers (with leader(k));
  4. commands into the plant's machine (gate, membership, link faults), feedback into the leader's;
  5. a step still waiting for its leader message waited its deadline (dead-reckoned);
  6. the plant finishes the step (apply, delayed commands, stale members) and integrates.

Process faults (docs/faults.md says how each lands, in steps):
  kill       the vessel's machine and its token are gone at its step;
  restart    a fresh machine, as a restarted process starts: it hears what is sent from then on;
  freeze     the machine takes no input; what is sent to it queues; its token lapses during the
             `lease_steps`-th step after the freeze (fleet.faults.lease_steps), and nothing more
             reaches it; on thaw it works through its queue, and a lapsed token is back at the thaw;
  recorder_kill  the recording is cut there: nothing later reaches the sink;
and all of these for the leader (target = "leader"). The link faults are fleet.links' one rule,
inside the machines.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fleet import messages as m
from fleet.faults import lease_steps
from fleet.leader_machine import LeaderMachine
from fleet.scenario import Scenario
from fleet.vessel import FleetBatch
from fleet.vessel_machine import CONTROLLER_FAILED, Out, VesselMachine
from launch.progress import Progress
from logging_tools.mcap_io import RunData, ShipSeries
from plant.machine import Order, PlantMachine
from plant.membership import MEMBER_LOST, MEMBER_REJOINED

Sink = Callable[[str, bytes, int], None]  # key, payload, simulation time in ns
# A sink may also have `extend(keys, payloads, ns)` (many messages of one simulation time at once: the
# same as one call each, in order) and `records_guidance(step) -> bool` (False: the guidance telemetry
# of that step is not recorded, so the engine neither makes nor encodes it; no machine reads it).
QUIET_TOPICS = frozenset(("state", "guidance", "clock", "stats", "cmd"))  # delivering these makes no
# output (cmd: the plant's gate only), so a batch of only these goes to the sink first and to the
# machines after, in the same order as one at a time (an event may stop a vessel: one at a time)


def t_ns(step: int, dt: float) -> int:
    return int(round(step * dt * 1e9))


@dataclass
class InprocessResult:
    steps: np.ndarray  # (N+1,)
    t: np.ndarray
    eta: np.ndarray  # (N+1, n, 3)
    nu: np.ndarray
    tau: np.ndarray  # (N+1, n, 3): the command the plant held over each step
    wall_s: float
    events: list[m.Event]
    leader: list[m.Leader] = field(default_factory=list)  # the formation leader's broadcasts (path following)
    faulted: bool = False  # process or link faults acted: the commands are not one per state and ship
    recording_cut_at: int | None = None  # the step a recorder_kill cut the recording at
    plugin_failures: list[str] = field(default_factory=list)  # one line per vessel whose plug-in failed

    def run_data(self, sc: Scenario, path: Path, scenario_text: str, counts: dict[str, int]) -> RunData:
        """The run as `read_run` would give it back from its file (states, commands, events; not
        the guidance telemetry), straight from the engine's arrays: for the report at the end of a
        run without reading the file back. Only for a run whose every state was answered in time
        (not `faulted`): read such a run's file back instead."""
        ships = {sid: ShipSeries(sid, self.steps, self.t, self.eta[:, i], self.nu[:, i], self.steps, self.t,
                                 self.tau[:, i]) for i, sid in enumerate(sc.ship_ids)}
        return RunData(path, scenario_text, {}, ships, sorted(self.events, key=lambda e: e.t), [],
                       len(self.steps), counts, {}, leader=self.leader)


def external_ships(sc: Scenario) -> list[int]:
    """Ships a program of the user's own answers for (controller "external"): the distributed engine's alone."""
    return [s.id for s in sc.ships if sc.external(s.id)]


def unsupported_faults(sc: Scenario) -> list[str]:
    """Faults this engine cannot run: none (every kind acts on the machines)."""
    return []


class _Unsent(NamedTuple):
    """A guidance message counted as sent but neither made nor encoded: of a step the sink does not
    record (`Sink.records_guidance`), and read by no machine."""

    ship: int


class _Batch:
    """A fault-free group of many ships answered on arrays (fleet.vessel.FleetBatch), in the shape of
    a VesselCore (bit for bit the same answers; speed alone). `telemetry`: whether this step's
    guidance is made (the engine sets it per step)."""

    def __init__(self, sc: Scenario, ids: list[int]):
        self.b = FleetBatch(sc, ids)
        self.controllers: dict = {}
        self.telemetry = True

    def answer(self, states: list[m.ShipState], leader: object = None) -> tuple[list, list]:
        x = np.array([st.eta + st.nu for st in states], dtype=float)
        _, cmds, guid = self.b.answer(states, x, None, self.telemetry)
        return cmds, guid if guid is not None else [_Unsent(sid) for sid in self.b.ids]


@dataclass
class _Proc:
    """A simulated process: its machine, and whether it is up, frozen (inputs queue) or cut off."""

    machine: object
    frozen_at: int | None = None
    lapsed: bool = False  # frozen past its lease: nothing reaches it any more, its token is gone
    queue: list[tuple[str, object]] = field(default_factory=list)
    published: dict[str, int] = field(default_factory=dict)  # key -> messages it sent (its node_counts)

    def deliver(self, kind: str, item: object) -> bool:
        """True if the machine takes it now; a frozen one queues it (or, lapsed, loses it)."""
        if self.frozen_at is None:
            return True
        if not self.lapsed:
            self.queue.append((kind, item))
        return False


class Engine:
    def __init__(self, sc: Scenario, run: str, sink: Sink):
        self.sc, self.sink = sc, sink
        self.extend = getattr(sink, "extend", None)  # many messages in one call (see Sink)
        # guidance of steps not recorded is not made (_Unsent); with sensors the vessel machine adds
        # what the law read to each guidance message, so there every one is made
        self.records_guidance = getattr(sink, "records_guidance", None) if sc.sensors is None else None
        self.telemetry = True  # this step's guidance is made (False: _Unsent instead, see _Batch)
        self.keys = m.Keys(run)
        self.dt = sc.timing.dt
        self.plant = PlantMachine(sc)
        self.plant_pub: dict[str, int] = {}  # key -> messages the plant sent
        self.stale_feedback = 0  # the leader's: waited-for members whose feedback was not in at its turn
        self.lease = lease_steps(sc.timing.deadline_ms)
        self.events: list[m.Event] = []
        self.leader_msgs: list[m.Leader] = []
        self.recording = True
        self.cut_at: int | None = None
        self.ns = 0
        keys = self.keys
        self.key = {(topic, sid): getattr(keys, topic)(sid) for sid in sc.ship_ids
                    for topic in ("state", "cmd", "guidance", "feedback", "ship_events")}
        self.key.update({("clock", None): keys.clock, ("events", None): keys.events, ("stats", None): keys.stats,
                         ("leader", None): keys.leader, ("leader_events", None): keys.leader_events})
        process_faulted = {o.ship for o in self.plant.orders if o.ship is not None
                           and not o.action.startswith("leader_")}
        self.faulted = bool(process_faulted) or any(f.__struct_config__.tag not in ("thrust_limit", "disturbance",
                                                                                     "measurement_dropout")
                                                    for f in sc.faults)
        # one process per faulted ship (a fault hits its process alone); the others share one machine
        # (their controllers are independent: grouping them changes no byte)
        # a plug-in's ship is a process of its own too: its failure stops its vessel alone
        alone = process_faulted | {s for s in sc.ship_ids if sc.plugin_of(s) is not None}
        rest = [s for s in sc.ship_ids if s not in alone]
        self.groups: list[list[int]] = [[s] for s in sc.ship_ids if s in alone] + ([rest] if rest else [])
        self.plugin_failures: list[str] = []  # the line of each vessel whose plug-in controller failed
        self.vessels: dict[int, _Proc | None] = {}  # group index -> its process (None: killed)
        self.group_of = {s: i for i, g in enumerate(self.groups) for s in g}
        for i in range(len(self.groups)):
            self.vessels[i] = _Proc(self._vessel(i))
        self.leader: _Proc | None = _Proc(LeaderMachine(sc)) if sc.path_following else None
        if self.leader is not None:
            for s in sc.ship_ids:
                self.leader.machine.vessel_token(s, True)
            for p in self.vessels.values():
                p.machine.leader_token(True)
        for s in sc.ship_ids:
            self.plant.token("vessel", str(s), True)
        self.plant.token("recorder", "0", True)
        if self.leader is not None:
            self.plant.token("leader", "0", True)
        self.plant.take()
        self.freezes = any(o.action.endswith("freeze") for o in self.plant.orders)

    def _vessel(self, i: int) -> VesselMachine:
        ids = self.groups[i]
        core = _Batch(self.sc, ids) if len(ids) >= 20 and not self.sc.path_following else None
        return VesselMachine(self.sc, ids, core)

    # -- the bus -----------------------------------------------------------------------------------
    def emit(self, outs: list[Out], who: dict[str, int] | None = None) -> None:
        """What a machine said: to the recording, and to the machines that hear it; counted in `who`
        (the sending process's `published`: what its node_counts say)."""
        if len(outs) > 1 and self.extend is not None and QUIET_TOPICS.issuperset([o.topic for o in outs]):
            self._emit_batch(outs, who)
            return
        sink, key, ns, encode = (self.sink if self.recording else None), self.key, self.ns, m.encode
        command = self.plant.command
        for o in outs:
            topic = o.topic
            if who is not None:
                k = key[(topic, o.ship)]
                who[k] = who.get(k, 0) + 1
            if sink is not None and o.msg.__class__ is not _Unsent:
                sink(key[(topic, o.ship)], encode(o.msg), ns)
            if topic == "cmd":
                command(o.ship, o.msg)
            elif topic in ("state", "guidance", "clock", "stats"):
                continue
            elif topic == "feedback":
                self._to_leader("feedback", o.msg)
            elif topic == "leader":
                self.leader_msgs.append(o.msg)
                for p in self.vessels.values():
                    if p is not None and p.deliver("leader", o.msg):
                        p.machine.leader(o.msg)
                        self.emit(p.machine.take(), p.published)
            else:  # events, ship_events, leader_events
                self._event(o.msg)

    def _event(self, ev: m.Event) -> None:
        self.events.append(ev)
        if ev.kind in (MEMBER_LOST, MEMBER_REJOINED):  # the plant's: who the leader waits for (lockstep)
            self._to_leader("member", (ev.ship, ev.kind == MEMBER_REJOINED, ev.step))
        if ev.kind == CONTROLLER_FAILED:
            self._stop_failed(ev.ship)
        if ev.kind == "run_ended":
            for p in self.vessels.values():
                if p is not None and p.deliver("event", ev):
                    p.machine.event(ev)

    def _emit_batch(self, outs: list[Out], who: dict[str, int] | None) -> None:
        """`emit` of messages none of whose delivery brings more output (QUIET_TOPICS): counted, to
        the sink in one call (encoded in one), then to the machines, in order."""
        key = self.key
        keys = [key[(o.topic, o.ship)] for o in outs]
        if who is not None:
            for k in keys:
                who[k] = who.get(k, 0) + 1
        if self.recording:
            msgs = [o.msg for o in outs]
            if not self.telemetry:  # this step's guidance was not made: _Unsent in its place
                keys = [k for k, msg in zip(keys, msgs, strict=True) if msg.__class__ is not _Unsent]
                msgs = [msg for msg in msgs if msg.__class__ is not _Unsent]
            self.extend(keys, m.encode_many(msgs), self.ns)
        command = self.plant.command
        for o in outs:
            if o.topic == "cmd":
                command(o.ship, o.msg)

    def _stop_failed(self, ship: int) -> None:
        """A vessel whose plug-in controller failed stops, as its process does (exit code 8): gone
        from then on, its token with it, as a killed one."""
        i = self.group_of[ship]
        p = self.vessels[i]
        if p is None or p.machine.failed is None:
            return
        self.vessels[i] = None
        self.plugin_failures.append(f"error: {p.machine.failed}")
        self._say_counts(i, p)  # as its node does as it leaves
        for s in self.groups[i]:
            self._vessel_token(s, False)

    def _to_leader(self, kind: str, item: object) -> None:
        lp = self.leader
        if lp is None or not lp.deliver(kind, item):
            return
        if kind == "feedback":
            lp.machine.feedback(item.ship, item)
        else:
            lp.machine.member_change(*item)
        self.emit(lp.machine.take(), lp.published)

    def _vessel_token(self, ship: int, up: bool) -> None:
        self.plant.token("vessel", str(ship), up)
        self.emit(self.plant.take(), self.plant_pub)  # its member_lost / member_rejoined: to the leader

    def _leader_token(self, up: bool) -> None:
        self.plant.token("leader", "0", up)
        self.emit(self.plant.take(), self.plant_pub)
        for p in self.vessels.values():
            if p is not None and p.deliver("leader_token", up):
                p.machine.leader_token(up)
                self.emit(p.machine.take(), p.published)

    def _replay(self, p: _Proc) -> None:
        """A thawed process works through what queued while it slept."""
        q, p.queue = p.queue, []
        mach = p.machine
        for kind, item in q:
            if kind == "state":
                mach.state(item)
            elif kind == "leader":
                mach.leader(item)
            elif kind == "leader_token":
                mach.leader_token(item)
            elif kind == "event":
                mach.event(item)
            elif kind == "feedback":
                mach.feedback(item.ship, item)
            elif kind == "member":
                mach.member_change(*item)
            self.emit(mach.take(), p.published)

    # -- faults at the machine level -------------------------------------------------------------
    def apply(self, o: Order, step: int) -> None:
        ship = o.ship
        info: dict = {"action": o.action, "index": o.index, "t": o.t}
        if o.action.startswith("leader_"):
            self._leader_fault(o.action[len("leader_"):], step)
        elif o.action == "recorder_kill":
            self.plant.token("recorder", "0", False)
            self.plant.ack(o.action, o.index)
            self.emit(self.plant.take(), self.plant_pub)
            self.recording = False
            self.cut_at = step
            return
        else:
            i = self.group_of[ship]
            p = self.vessels[i]
            if o.action == "kill":
                if p is not None:
                    self.vessels[i] = None
                    if not p.lapsed:
                        self._vessel_token(ship, False)
            elif o.action == "restart":
                if p is not None and not p.lapsed:
                    self._vessel_token(ship, False)
                new = _Proc(self._vessel(i))
                self.vessels[i] = new
                if self.leader is not None:
                    new.machine.leader_token(self._leader_up())
                self._vessel_token(ship, True)
            elif o.action == "freeze":
                if p is not None and p.frozen_at is None:
                    p.frozen_at = step
            elif o.action == "thaw":
                if p is not None and p.frozen_at is not None:
                    p.frozen_at = None
                    self._replay(p)
                    if p.lapsed:
                        p.lapsed = False
                        self._vessel_token(ship, True)
        self.plant.ack(o.action, o.index)
        self.emit(self.plant.take(), self.plant_pub)
        self._applied(o, info, step)

    def _applied(self, o: Order, info: dict, step: int) -> None:
        ev = m.Event(m.SCHEMA_VERSION, self.plant.core.t, "fault_applied", o.ship, info, step)
        self.emit([Out("events", None, ev)])

    def _leader_up(self) -> bool:
        return self.leader is not None and not self.leader.lapsed

    def _leader_fault(self, action: str, step: int) -> None:
        lp = self.leader
        if action == "kill":
            if lp is not None:
                self.leader = None
                if not lp.lapsed:
                    self._leader_token(False)
        elif action == "restart":
            if lp is not None and not lp.lapsed:
                self._leader_token(False)
            new = _Proc(LeaderMachine(self.sc, fresh=False))
            for s in self.sc.ship_ids:
                if self.vessels[self.group_of[s]] is not None and not self.vessels[self.group_of[s]].lapsed:
                    new.machine.vessel_token(s, True)
            new.machine.take()
            self.leader = new
            self._leader_token(True)
        elif action == "freeze":
            if lp is not None and lp.frozen_at is None:
                lp.frozen_at = step
        elif action == "thaw":
            if lp is not None and lp.frozen_at is not None:
                lp.frozen_at = None
                self._replay(lp)
                lm = lp.machine
                if lp.lapsed:
                    lp.lapsed = False
                    lm.left_behind()
                    self.emit(lm.take(), lp.published)
                    self._leader_token(True)
                else:  # it slept less than its lease: it takes the turns it missed, with what queued
                    while lm.core.state is not None and lm.core.state.step < step:
                        self._turn(lp)

    def lapse(self, step: int) -> None:
        """Frozen processes whose token lapses during this step (after its states went out)."""
        for i, p in self.vessels.items():
            if p is not None and p.frozen_at is not None and not p.lapsed and step == p.frozen_at + self.lease - 1:
                p.lapsed = True
                p.queue.clear()  # its session closed at the lease: what was sent to it is gone
                for s in self.groups[i]:
                    self._vessel_token(s, False)
        lp = self.leader
        if lp is not None and lp.frozen_at is not None and not lp.lapsed and step == lp.frozen_at + self.lease - 1:
            lp.lapsed = True
            lp.queue.clear()
            self._leader_token(False)

    # -- what each process counted ----------------------------------------------------------------
    def plant_counts(self) -> None:
        """The plant's node_counts event, as the plant node says it before run_ended."""
        link = self.plant.link
        self.plant.event(m.NODE_COUNTS, None, {"node": "plant", "published": dict(self.plant_pub),
                                              "bad": dict(self.plant.gate.bad),
                                              "dropped_by_fault": dict(link.dropped_by_fault),
                                              "delayed_by_fault": dict(link.delayed_by_fault)})
        self.emit(self.plant.take(), self.plant_pub)

    def _say_counts(self, i: int, p: _Proc) -> None:
        """Vessel group i's node_counts event, as its node says it when it leaves."""
        c = p.machine.counts()
        ids = self.groups[i]
        detail = {"node": "vessel-" + "-".join(map(str, ids)), "published": dict(p.published),
                  "bad": c["bad"], "bad_by_reason": c["bad_by_reason"], "leader_links": c["leader_links"]}
        self.emit([Out("ship_events", ids[0], m.Event(m.SCHEMA_VERSION, 0.0, m.NODE_COUNTS, ids[0], detail, None))])

    def leaving_counts(self) -> None:
        """The node_counts events of the vessel and leader processes still there at the end, as each
        node says them as it leaves (a killed process says none; a restarted one counts from its
        restart). A vessel group is named by its ships, as a node running several ships is."""
        for i, p in self.vessels.items():
            if p is not None:
                self._say_counts(i, p)
        lp = self.leader
        if lp is not None:
            c = lp.machine.counts()
            lp.machine.event(m.NODE_COUNTS, None, {"node": "leader", "published": dict(lp.published),
                                                   "bad": c["bad"], "stale_feedback": self.stale_feedback,
                                                   "feedback_links": c["feedback_links"]})
            self.emit(lp.machine.take())

    # -- a step ----------------------------------------------------------------------------------
    def leader_turn(self, step: int) -> None:
        lp = self.leader
        if lp is None or lp.frozen_at is not None:
            return
        lm = lp.machine
        if lm.core.state is None:
            if lm.can_rebuild():
                lm.rebuild()
        elif step > 0 and lm.core.state.step == step - 1:
            self._turn(lp)
        elif step == 0 and lm.core.state.step == 0 and not self.leader_msgs:
            lm.start()
        self.emit(lm.take(), lp.published)

    def _turn(self, lp: _Proc) -> None:
        """The leader's turn; a waited-for member whose feedback is not in is counted stale, as the
        leader node counts one it waited its deadline for."""
        self.stale_feedback += len(lp.machine.missing())
        lp.machine.turn()
        self.emit(lp.machine.take(), lp.published)

    def step(self, step: int) -> None:
        self.ns = t_ns(step, self.dt)
        plant = self.plant
        if self.leader is not None:
            self.leader_turn(step)
        if plant.next_order < len(plant.orders):
            for o in plant.due_orders():
                self.emit(plant.take(), self.plant_pub)
                self.apply(o, step)
        telemetry = self.recording and (self.records_guidance is None or self.records_guidance(step))
        if telemetry is not self.telemetry:
            self.telemetry = telemetry
            for p in self.vessels.values():
                if p is not None and isinstance(p.machine.core, _Batch):
                    p.machine.core.telemetry = telemetry
        plant.publish()
        outs = plant.take()
        self.emit(outs, self.plant_pub)
        states = [o.msg for o in outs if o.topic == "state"]
        one = len(self.vessels) == 1
        for i, p in self.vessels.items():
            if p is None:
                continue
            group = states if one else [st for st in states if st.ship in self.groups[i]]
            if p.frozen_at is None:
                mach = p.machine
                for st in group:
                    mach.state(st)
                self.emit(mach.take(), p.published)
            else:
                for st in group:
                    p.deliver("state", st)
        if self.freezes:
            self.lapse(step)
        if self.leader is not None or self.sc.path_following:
            for p in self.vessels.values():  # a step still waiting for its leader message: the deadline passed
                if p is not None and p.frozen_at is None and p.machine.waiting:
                    p.machine.answer_waiting(late=True)
                    self.emit(p.machine.take(), p.published)
        plant.finish_step(lockstep=True)
        self.emit(plant.take(), self.plant_pub)


def run_inprocess(sc: Scenario, run: str, sink: Sink, steps: int | None = None, progress: bool = True,
                  stop: Callable[[], None] | None = None) -> InprocessResult:
    """Run the scenario for `steps` plant steps (default: its duration), every fault included. States
    0..N and the commands answering each are emitted, like the distributed fleet does. `stop` is
    called between steps and may raise to end the run there (a StopRequest's `check`)."""
    n_steps = sc.steps if steps is None else steps
    if external_ships(sc):
        raise ValueError(f"ships {external_ships(sc)} have an external controller, a process of their own: "
                         "run them with --engine distributed")
    eng = Engine(sc, run, sink)
    core = eng.plant.core
    n = len(sc.ship_ids)
    eta = np.empty((n_steps + 1, n, 3))
    nu = np.empty((n_steps + 1, n, 3))
    tau = np.empty((n_steps + 1, n, 3))
    prog = Progress(n_steps, sc.timing.dt, progress)
    eng.plant.event("run_started", None, {"engine": "inprocess"})
    eng.emit(eng.plant.take(), eng.plant_pub)
    for step in range(n_steps + 1):
        if stop is not None:
            stop()
        eta[step] = core.x[:, :3]
        nu[step] = core.x[:, 3:]
        eng.step(step)
        tau[step] = core.tau
        if step < n_steps:
            eng.plant.advance()
        prog.update(step)
    prog.close()
    eng.ns = t_ns(n_steps, sc.timing.dt)
    eng.plant_counts()
    eng.plant.event("run_ended", None, {"steps": n_steps, **eng.plant.counts()})
    eng.emit(eng.plant.take(), eng.plant_pub)
    eng.leaving_counts()
    s = np.arange(n_steps + 1)
    return InprocessResult(s, s * sc.timing.dt, eta, nu, tau, prog.elapsed(), eng.events, eng.leader_msgs,
                           eng.faulted or bool(eng.plugin_failures), eng.cut_at, eng.plugin_failures)


def fault_free_eta(sc: Scenario, steps: int) -> np.ndarray:
    """Every ship's eta at steps 0..`steps` of the scenario, unrecorded: what the report compares a
    faulty run's other members with (logging_tools.report.FaultFreeRun)."""
    return run_inprocess(sc, "fault-free", lambda *_: None, steps=steps,
                         progress=steps * len(sc.ship_ids) >= 500_000).eta
