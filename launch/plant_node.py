"""The plant node: integrates every ship, publishes states, gathers commands, marks stale and lost
members, applies plant-side faults (command loss/delay on the link, thrust limits, disturbance).

A thin shell around `plant.machine.PlantMachine` (every rule of a step); the numerics are `PlantCore`.
"""

from __future__ import annotations

import argparse
import queue
import time

import msgspec
import zenoh

from fleet import messages as m
from fleet.scenario import Scenario
from fleet.scenario_toml import find_scenario, load_scenario, parse_scenario, with_overrides
from fleet.topics import KeyBudget
from launch.zsession import (
    add_node_arguments,
    fetch_scenario,
    install_signal_handlers,
    node_session,
    positive_number,
    publisher,
)
from plant.gate import KEEP_PUBLISH_TIMES, RATE_LIMITED
from plant.machine import PlantMachine

FINAL_GRACE_S = 0.5  # wall s: how long a realtime run's last step waits for its answers beyond its tick
LAPSE_WAIT_S = 10.0  # wall s: how long a lockstep step waits for a frozen member's token to lapse
NOTED = ("member_lost", "member_rejoined", "stale")  # events that carry the wall time they were noticed at


class PlantNode:
    """A thin shell around `plant.machine.PlantMachine`: Zenoh callbacks queue what arrives, the main
    loop decodes it and hands it to the machine, encodes and publishes what the machine returns, and
    holds the wall clock (the lockstep deadline, the realtime tick, the latencies)."""

    def __init__(self, session: zenoh.Session, sc: Scenario, run: str, wait_recorder: bool = True,
                 startup_timeout_s: float = 120.0):
        self.sc = sc
        self.keys = m.Keys(run)
        self.machine = PlantMachine(sc)
        self.core = self.machine.core
        self.gate = self.machine.gate
        self.members = self.machine.members
        self.link = self.machine.link
        self.budget = KeyBudget([self.keys.cmd(s) for s in sc.ship_ids])  # one command per ship per step
        self.bad_events = dict.fromkeys(m.BAD_REASONS, 0)  # events the plant could not read
        self.q: queue.SimpleQueue = queue.SimpleQueue()  # C: no Python-level lock per item (the hot path)
        self.wait_recorder = wait_recorder
        self.startup_timeout_s = startup_timeout_s
        self.counts: dict[str, int] = {}
        self.pubs = {("state", sid): publisher(session, self.keys.state(sid)) for sid in sc.ship_ids}
        self.pubs.update({("clock", None): publisher(session, self.keys.clock),
                          ("events", None): publisher(session, self.keys.events),
                          ("stats", None): publisher(session, self.keys.stats)})
        self.key_of = {("state", sid): self.keys.state(sid) for sid in sc.ship_ids}
        self.key_of.update({("clock", None): self.keys.clock, ("events", None): self.keys.events,
                            ("stats", None): self.keys.stats})
        self.realtime = sc.timing.mode == "realtime"
        self.t_pub: dict[int, float] = {}  # wall time each recent step's states were published
        self.answers: list[tuple[int, int, float]] = []  # this step's (ship, step answered, latency ms)
        self.subs = [
            session.declare_subscriber(f"{self.keys.root}/ship/*/cmd", self._on_cmd),
            session.liveliness().declare_subscriber(f"{self.keys.root}/alive/**", self._on_alive, history=True),
            session.declare_subscriber(self.keys.events, self._on_event),
        ]
        self.token = session.liveliness().declare_token(self.keys.alive("plant", 0))
        self.counted = False  # its counts went on the bus

    def node_counts(self) -> dict:
        return {"node": "plant", "published": dict(self.counts), "bad": dict(self.gate.bad),
                "dropped_by_fault": dict(self.link.dropped_by_fault),
                "delayed_by_fault": dict(self.link.delayed_by_fault)}

    @property
    def stale_total(self) -> int:
        return self.machine.stale_total

    @property
    def late_steps(self) -> int:
        return self.machine.late_steps

    # -- callbacks (zenoh threads): hand everything to the main loop ---------------------------
    def _on_cmd(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        refused = self.budget.judge(key)
        if refused is not None:  # over one per step: dropped unread
            if refused >= 0:  # its first refusal of the step: the main loop stops waiting for that ship
                self.q.put(("flooded", refused, key))
            return
        self.q.put(("cmd", time.perf_counter(), key, sample.payload.to_bytes()))

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            ev = m.decode("events", sample.payload.to_bytes())
        except m.BadMessage as exc:
            self.bad_events[exc.reason] += 1
            return
        if ev.kind == "fault_applied" and isinstance(ev.detail, dict):
            self.q.put(("ack", ev.detail.get("action"), ev.detail.get("index")))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        role, ident = parts[-2], parts[-1]
        self.q.put(("alive", role, ident, sample.kind == zenoh.SampleKind.PUT))

    # -- publishing ------------------------------------------------------------------------------
    def flush(self) -> None:
        """Encode and publish what the machine emitted."""
        for o in self.machine.take():
            msg = o.msg
            if o.topic == "events" and msg.kind in NOTED and isinstance(msg.detail, dict):
                msg = msgspec.structs.replace(msg, detail={**msg.detail, "wall": time.time()})
            self.pubs[(o.topic, o.ship)].put(m.encode(msg))
            key = self.key_of[(o.topic, o.ship)]
            self.counts[key] = self.counts.get(key, 0) + 1

    def event(self, kind: str, ship: int | None, detail: dict | str = "") -> None:
        self.machine.event(kind, ship, detail)
        self.flush()

    # -- inputs ----------------------------------------------------------------------------------
    def _handle(self, item: tuple) -> None:
        mach = self.machine
        if item[0] == "ack":
            mach.ack(item[1], item[2])
        elif item[0] == "alive":
            mach.token(*item[1:])
        elif item[0] == "flooded":
            if item[1] == self.budget.steps:  # refused in this very step, not the one before
                mach.flooded(m.ship_of_key(item[2]))
        else:
            _, t_recv, key, data = item
            try:
                cmd = m.decode("cmd", data)
            except m.BadMessage as exc:
                mach.bad_command(key, exc.reason)
                self.flush()
                return
            if mach.command(m.ship_of_key(key), cmd, key) not in (None, "lost"):
                published = self.t_pub.get(cmd.step)
                if published is not None:  # state -> command latency, late answers included
                    self.answers.append((cmd.ship, cmd.step, 1000.0 * (t_recv - published)))
        self.flush()

    def _next_input(self, timeout: float) -> tuple | None:
        try:
            return self.q.get(timeout=max(timeout, 0.0))
        except queue.Empty:
            return None

    # -- faults at simulation time ------------------------------------------------------------
    def _launcher_faults(self, lockstep: bool) -> None:
        """Faults the launcher applies to processes (kill, restart, freeze, thaw, recorder_kill):
        announced at the first step at or after their time; in lockstep the plant waits for the
        launcher's acknowledgement and for the membership to show it (`PlantMachine.landed`), so that
        they land on that step."""
        for o in self.machine.due_orders():
            self.flush()
            if not lockstep:
                continue
            deadline = time.monotonic() + 10.0
            # a kill lands when the token is gone; a restart when the new process is up (30 s at most)
            if o.action in ("restart", "thaw"):
                deadline += 20.0
            while not self.machine.landed(o):
                if time.monotonic() > deadline:
                    break
                item = self._next_input(0.05)
                if item is not None:
                    self._handle(item)

    # -- the run ----------------------------------------------------------------------------------
    def wait_for_fleet(self) -> None:
        deadline = time.monotonic() + self.startup_timeout_s
        want = set(self.sc.ship_ids)
        members = self.members
        while not (want <= members.live and (members.recorders or not self.wait_recorder)):
            if time.monotonic() > deadline:
                rec = "up" if members.recorders else "missing"
                raise TimeoutError(f"fleet not alive after {self.startup_timeout_s} s: vessels "
                                   f"{sorted(want - members.live)} missing, recorder {rec}")
            item = self._next_input(0.2)
            if item is not None:
                self._handle(item)

    def publish_step(self) -> float:
        """States of step k (the vessels wait for them), then the clock; returns the publish time."""
        step = self.core.step
        t_pub = self.t_pub[step] = time.perf_counter()
        self.t_pub.pop(step - KEEP_PUBLISH_TIMES, None)
        self.answers = []
        self.budget.step()
        self.machine.publish()
        self.flush()
        return t_pub

    def gather(self, until: float, all_answers: bool) -> None:
        """Commands for this step until the wall time `until` or, with `all_answers`, until every live
        vessel answered if that is sooner; in lockstep a frozen member at its lapse step is waited for
        until its token lapses (LAPSE_WAIT_S at most), so that it lands on that step; the members'
        answers then have a deadline from the lapse (a frozen leader's lapse is what they answer on)."""
        mach = self.machine
        lapse_until = time.perf_counter() + LAPSE_WAIT_S
        waited_lapse = False
        while True:
            lapsing = all_answers and mach.awaits_lapse()
            if waited_lapse and not lapsing:  # the members answer the lapse (a frozen leader's): a deadline
                until = max(until, time.perf_counter() + self.sc.timing.deadline_ms / 1000.0)  # from it
            waited_lapse = bool(lapsing)
            if all_answers and mach.complete() and not lapsing:
                break
            remaining = (lapse_until if lapsing else until) - time.perf_counter()
            if remaining <= 0:
                break
            item = self._next_input(remaining)
            if item is not None:
                self._handle(item)

    def step_once(self, lockstep: bool, until: float, last: bool = False) -> None:
        """One step: faults due, states out, answers in, commands applied. In realtime the last step
        also waits (FINAL_GRACE_S at most) for every live member's answer to it, so that every answer
        the fleet sent during the run is taken, timed or counted before the plant leaves."""
        self._launcher_faults(lockstep)
        period = self.sc.timing.dt / self.sc.timing.speed
        t_pub = self.publish_step()
        late = (not lockstep) and (t_pub - (until - period) > 0.5 * period)
        if lockstep:
            self.gather(t_pub + self.sc.timing.deadline_ms / 1000.0, True)
        elif last:
            self.gather(until + FINAL_GRACE_S, True)
        else:
            self.gather(until, False)
        a = self.answers
        self.machine.finish_step(lockstep, late, ([x[2] for x in a], [x[0] for x in a], [x[1] for x in a]))
        self.flush()

    def run(self, steps: int | None = None, progress: bool = True) -> None:
        from launch.progress import Progress

        n = self.sc.steps if steps is None else steps
        tm = self.sc.timing
        realtime = self.realtime
        self.wait_for_fleet()
        self.event("run_started", None, {"mode": tm.mode, "steps": n, "ships": self.sc.ship_ids})
        prog = Progress(n, tm.dt, progress, "plant: ")
        period = tm.dt / tm.speed
        t0 = time.perf_counter()
        for k in range(n + 1):
            until = t0 + (k + 1) * period
            # realtime: gather until the next tick, then integrate with each ship's latest command
            self.step_once(not realtime, until, last=k == n)
            if k < n:
                self.machine.advance()
            prog.update(k)
        if self.budget.dropped:
            self.gate.bad[RATE_LIMITED] = self.budget.dropped
        self.event(m.NODE_COUNTS, None, self.node_counts())
        self.counted = True
        self.event("run_ended", None, {"steps": n, "published": self.counts, **self.machine.counts(),
                                       "bad_events": self.bad_events, "wall_s": time.perf_counter() - t0})
        time.sleep(0.3)  # let the last samples leave before the session closes (a queued put is lost)


def add_arguments(ap: argparse.ArgumentParser) -> None:
    add_node_arguments(ap)
    ap.add_argument("--scenario", default=None, type=lambda arg: str(find_scenario(arg)),
                    help="scenario file, or a shipped scenario's name; serve it on fleet/<run>/scenario "
                         "(default: none, the plant fetches the run's scenario, as a vessel does)")
    ap.add_argument("--mode", choices=["lockstep", "realtime"], default=None,
                    help="override the scenario's timing.mode (default: the scenario's)")
    ap.add_argument("--speed", type=positive_number, default=None,
                    help="realtime: simulated s per wall s (default: the scenario's timing.speed)")
    ap.add_argument("--duration", type=positive_number, default=None,
                    help="override the scenario's duration (s; default: its timing.duration)")
    ap.add_argument("--no-recorder", action="store_true", help="do not wait for a recorder before step 0")
    ap.add_argument("--quiet", action="store_true", help="no progress lines")


def run_from_args(a: argparse.Namespace) -> int:
    install_signal_handlers()
    served = load_scenario(a.scenario) if a.scenario else None  # a bad file fails before any network
    if served is not None and (a.duration, a.mode, a.speed) != (None, None, None):
        served = with_overrides(served[0], a.scenario, duration=a.duration, mode=a.mode, speed=a.speed)
    elif served is None and (a.duration, a.mode, a.speed) != (None, None, None):
        raise ValueError("--duration, --mode and --speed change the scenario the plant serves: give --scenario")
    with node_session(a.connect, a.node_mode, auth=a) as s:
        queryable = None
        key = m.Keys(a.run).scenario
        if served is not None:
            sc, text = served
            queryable = s.declare_queryable(key, lambda q: q.reply(key, text.encode()))
        else:
            text = fetch_scenario(s, key)
            sc = parse_scenario(text, key)
        node = PlantNode(s, sc, a.run, wait_recorder=not a.no_recorder)
        try:
            node.run(progress=not a.quiet)
        finally:
            if not node.counted:  # a run cut short: its counts still go on the bus
                node.event(m.NODE_COUNTS, None, node.node_counts())
            _ = queryable
    return 0
