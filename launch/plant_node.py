"""The plant node: integrates every ship, publishes states, gathers commands, marks stale and lost
members, applies plant-side faults (command loss/delay on the link, thrust limits, disturbance).

A thin shell: decoding, validation and bookkeeping here; the numerics are `PlantCore`.
"""

from __future__ import annotations

import argparse
import json
import queue
import time

import msgspec
import zenoh

from fleet import messages as m
from fleet.faults import fault_step, process_faults
from fleet.scenario import Scenario
from fleet.scenario_toml import load_scenario, parse_scenario, with_overrides
from fleet.topics import KeyBudget
from launch.zsession import (
    add_node_arguments,
    fetch_scenario,
    install_signal_handlers,
    node_session,
    positive_number,
    publisher,
)
from plant.core import PlantCore
from plant.gate import KEEP_PUBLISH_TIMES, LATE_ANSWER, RATE_LIMITED, CommandGate
from plant.link import LOST, CommandLink
from plant.membership import MEMBER_REJOINED, Membership

FINAL_GRACE_S = 0.5  # wall s: how long a realtime run's last step waits for its answers beyond its tick
class PlantNode:
    def __init__(self, session: zenoh.Session, sc: Scenario, run: str, wait_recorder: bool = True,
                 startup_timeout_s: float = 120.0):
        self.sc = sc
        self.keys = m.Keys(run)
        self.core = PlantCore(sc)
        self.gate = CommandGate(sc, self.core.plausible)
        self.budget = KeyBudget([self.keys.cmd(s) for s in sc.ship_ids])  # one command per ship per step
        self.bad_events = dict.fromkeys(m.BAD_REASONS, 0)  # events the plant could not read
        self.q: queue.Queue = queue.Queue()
        self.members = Membership(frozenset(sc.ship_ids), sc.lost_command)
        self.link = CommandLink(sc)
        self.wait_recorder = wait_recorder
        self.startup_timeout_s = startup_timeout_s
        self.counts: dict[str, int] = {}
        self.stale_total = 0
        self.late_steps = 0
        self.pubs = {sid: publisher(session, self.keys.state(sid)) for sid in sc.ship_ids}
        self.pub_clock = publisher(session, self.keys.clock)
        self.pub_events = publisher(session, self.keys.events)
        self.pub_stats = publisher(session, self.keys.stats)
        self.realtime = sc.timing.mode == "realtime"
        self.t_pub: dict[int, float] = {}  # wall time each recent step's states were published
        self.subs = [
            session.declare_subscriber(f"{self.keys.root}/ship/*/cmd", self._on_cmd),
            session.liveliness().declare_subscriber(f"{self.keys.root}/alive/**", self._on_alive, history=True),
            session.declare_subscriber(self.keys.events, self._on_event),
        ]
        self.launcher_faults = process_faults(sc)
        self.next_fault = 0
        self.acked: set[tuple[str, int]] = set()
        self.issued: set[tuple[str, int]] = set()  # the fault orders this plant has given
        self.token = session.liveliness().declare_token(self.keys.alive("plant", 0))

    # -- callbacks (zenoh threads): hand everything to the main loop ---------------------------
    def _on_cmd(self, sample: zenoh.Sample) -> None:
        if not self.budget.admit(str(sample.key_expr)):  # over one per step: dropped unread
            return
        self.q.put(("cmd", time.perf_counter(), str(sample.key_expr), sample.payload.to_bytes()))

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
    def _put(self, pub: zenoh.Publisher, key: str, msg: msgspec.Struct) -> None:
        pub.put(m.encode(msg))
        self.counts[key] = self.counts.get(key, 0) + 1

    def event(self, kind: str, ship: int | None, detail: dict | str = "") -> None:
        self._put(self.pub_events, self.keys.events,
                  m.Event(m.SCHEMA_VERSION, self.core.t, kind, ship, detail, self.core.step))

    # -- inputs ----------------------------------------------------------------------------------
    def _handle(self, item: tuple, step: int, got: dict[int, m.Command | None],
                answers: list[tuple[int, int, float]]) -> None:
        if item[0] == "ack":
            if (item[1], item[2]) in self.issued:  # an acknowledgement of an order never given is void
                self.acked.add((item[1], item[2]))
        elif item[0] == "alive":
            self._on_token(*item[1:], step)
        else:
            self._on_command(*item[1:], step, got, answers)

    def _on_token(self, role: str, ident: str, alive: bool, step: int) -> None:
        tr = self.members.token(role, ident, alive, step, published=step in self.t_pub)
        if tr is None:
            return
        if tr.kind == MEMBER_REJOINED:
            self.event(tr.kind, tr.ship, {"step": step, "wall": time.time()})
            return
        self.event(tr.kind, tr.ship, {"step": step, "policy": self.sc.lost_command, "wall": time.time()})
        if self.members.zeroed(tr.ship):
            self.core.zero(tr.ship)
            self.link.forget(tr.ship)

    def _on_command(self, t_recv: float, key: str, data: bytes, step: int, got: dict[int, m.Command | None],
                    answers: list[tuple[int, int, float]]) -> None:
        cmd, reason = self.gate.check(key, data, step, accept_older=self.realtime)
        if cmd is None:
            if reason != LATE_ANSWER and self.gate.bad[reason] == 1:
                self.event("bad_message", m.ship_of_key(key), {"reason": reason, "key": key})
            return
        sid = cmd.ship
        if self.members.from_earlier_life(sid, cmd.step):
            self.gate.late_answers += 1
            return
        held = self.link.verdict(sid, step)
        if held == LOST:
            got[sid] = None
            return
        published = self.t_pub.get(cmd.step)
        if published is not None:  # state -> command latency, late answers included
            answers.append((sid, cmd.step, 1000.0 * (t_recv - published)))
        if held:
            self.link.hold(cmd, step + held)
            got[sid] = None
        elif cmd.step < step:  # realtime: a late answer, applied if newer than what the ship holds
            if self.gate.newer(cmd):
                self.core.apply(cmd)
        else:
            self.gate.taken(cmd)
            got[sid] = cmd

    def _next_input(self, timeout: float) -> tuple | None:
        try:
            return self.q.get(timeout=max(timeout, 0.0))
        except queue.Empty:
            return None

    # -- faults at simulation time ------------------------------------------------------------
    def _launcher_faults(self, lockstep: bool) -> None:
        """Faults the launcher applies to processes (kill, restart, freeze, thaw, recorder_kill):
        announced at the first step at or after their time; in lockstep the plant waits for the
        launcher's acknowledgement and for the membership to show it (`Membership.landed`), so that
        they land on that step."""
        while self.next_fault < len(self.launcher_faults):
            t, action, ship, index = self.launcher_faults[self.next_fault]
            if fault_step(t, self.core.dt) > self.core.step:
                return
            self.next_fault += 1
            self.issued.add((action, index))
            self.event("fault_due", ship, {"action": action, "index": index})
            self.event("fault", ship, {"kind": action, "index": index})
            if not lockstep:
                continue
            deadline = time.monotonic() + 10.0
            # a kill lands when the token is gone; a restart when the new process is up (30 s at most)
            if action == "restart":
                deadline += 20.0
            while (action, index) not in self.acked or not self.members.landed(action, ship):
                if time.monotonic() > deadline:
                    break
                item = self._next_input(0.05)
                if item is not None:
                    self._handle(item, self.core.step, {}, [])

    def _plant_faults(self) -> None:
        for kind, ship, detail in self.core.apply_due_faults():
            self.event(kind, ship, detail)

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
                self._handle(item, 0, {}, [])

    def publish_step(self) -> float:
        """States of step k (the vessels wait for them), then the clock; returns the publish time."""
        step, t = self.core.step, self.core.t
        t_pub = self.t_pub[step] = time.perf_counter()
        self.t_pub.pop(step - KEEP_PUBLISH_TIMES, None)
        self.budget.step()
        for st in self.core.states():
            self._put(self.pubs[st.ship], self.keys.state(st.ship), st)
        self._put(self.pub_clock, self.keys.clock, m.Clock(m.SCHEMA_VERSION, step, t, self.sc.timing.mode))
        return t_pub

    def gather(self, step: int, until: float, all_answers: bool
               ) -> tuple[dict[int, m.Command | None], list[tuple[int, int, float]]]:
        """Commands for `step` until the wall time `until` or, with `all_answers`, until every live
        vessel answered if that is sooner."""
        got: dict[int, m.Command | None] = {}
        answers: list[tuple[int, int, float]] = []  # (ship, step answered, latency ms)
        while True:
            if all_answers and self.members.complete(set(got)):
                break
            remaining = until - time.perf_counter()
            if remaining <= 0:
                break
            item = self._next_input(remaining)
            if item is not None:
                self._handle(item, step, got, answers)
        return got, answers

    def step_once(self, lockstep: bool, until: float, last: bool = False) -> None:
        """One step: faults due, states out, answers in, commands applied. In realtime the last step
        also waits (FINAL_GRACE_S at most) for every live member's answer to it, so that every answer
        the fleet sent during the run is taken, timed or counted before the plant leaves."""
        step = self.core.step
        self._launcher_faults(lockstep)
        self._plant_faults()
        period = self.sc.timing.dt / self.sc.timing.speed
        t_pub = self.publish_step()
        late = (not lockstep) and (t_pub - (until - period) > 0.5 * period)
        if lockstep:
            got, answers = self.gather(step, t_pub + self.sc.timing.deadline_ms / 1000.0, True)
        elif last:
            got, answers = self.gather(step, until + FINAL_GRACE_S, True)
        else:
            got, answers = self.gather(step, until, False)
        for cmd in got.values():
            # a member lost during this gather gets zero thrust, not the command it sent just before
            # (under "hold" it holds that command: its last word)
            if cmd is not None and not self.members.zeroed(cmd.ship):
                self.core.apply(cmd)
        for cmd in self.link.land(step):  # delayed commands due now, after this step's own
            self.core.apply(cmd)
        stale = self.members.stale(set(got))
        if stale:
            self.stale_total += len(stale)
            for sid in stale:
                self.event("stale", sid, {"step": step, "wall": time.time()})
        if lockstep:  # an answer to this step may still come, late (realtime takes any older answer)
            for sid in (*stale, *(s for s in self.members.lost if s not in got)):
                self.gate.went_on_without(sid, step)
        self.late_steps += int(late)
        if not lockstep or stale or self.members.lost:
            self._put(self.pub_stats, self.keys.stats, m.StepStats(
                m.SCHEMA_VERSION, step, self.core.t, late, stale, sorted(self.members.lost),
                [a[2] for a in answers], [a[0] for a in answers], [a[1] for a in answers]))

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
                self.core.advance()
            prog.update(k)
        if self.budget.dropped:
            self.gate.bad[RATE_LIMITED] = self.budget.dropped
        self.event("run_ended", None, {"steps": n, "published": self.counts, "bad_messages": self.gate.bad,
                                       "bad_events": self.bad_events,
                                       "stale_commands": self.stale_total, "late_steps": self.late_steps,
                                       "late_answers": self.gate.late_answers,
                                       "dropped_by_fault": self.link.dropped_by_fault,
                                       "delayed_by_fault": self.link.delayed_by_fault,
                                       "wall_s": time.perf_counter() - t0})
        time.sleep(0.3)  # let the last samples leave before the session closes (a queued put is lost)


def add_arguments(ap: argparse.ArgumentParser) -> None:
    add_node_arguments(ap)
    ap.add_argument("--scenario", default=None, help="scenario file; serve it on fleet/<run>/scenario")
    ap.add_argument("--mode", choices=["lockstep", "realtime"], default=None, help="override the scenario's timing")
    ap.add_argument("--speed", type=positive_number, default=None, help="realtime: simulated s per wall s")
    ap.add_argument("--duration", type=positive_number, default=None, help="override the scenario's duration (s)")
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
            print("COUNTS " + json.dumps({"node": "plant", "published": node.counts, "bad": node.gate.bad,
                                          "dropped_by_fault": node.link.dropped_by_fault,
                                          "delayed_by_fault": node.link.delayed_by_fault}), flush=True)
            _ = queryable
    return 0
