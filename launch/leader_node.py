"""The leader node (strategic path following): integrates the virtual leader with the members'
feedback and broadcasts it on fleet/<run>/leader. A thin shell around `fleet.leader_machine.LeaderMachine`.

Lockstep: leader(k) goes out once feedback(k - 1) has come from every live member (or the deadline
passed: that member's last feedback is used and counted stale); leader(0) once every vessel and the
recorder are up. Realtime: it ticks with the wall clock like the plant and uses each member's newest
feedback, dropping a member whose feedback is older than the lease. A leader started while the fleet
is already running (a restart) rebuilds (varpi_1, U) from the first round of feedback: the median of
the members' copies.

Who is a member, in lockstep: once its first broadcast is out, the plant's member_lost and
member_rejoined events, each taken at its step (`LeaderMachine.member_change`), not the members'
liveliness tokens, which reach this session at wall-clock times of their own (and vanish and come
back together when this session reconnects after a freeze); no wall-clock lease either.
"""

from __future__ import annotations

import argparse
import math
import queue
import time

import msgspec
import zenoh

from fleet import messages as m
from fleet.leader import leader_start
from fleet.leader_machine import LeaderMachine
from fleet.scenario import Scenario
from fleet.scenario_toml import parse_scenario
from fleet.vessel_machine import Out
from launch.zsession import (
    add_node_arguments,
    fetch_scenario,
    install_signal_handlers,
    node_session,
    on_token_loss,
    publisher,
)
from plant.membership import MEMBER_LOST, MEMBER_REJOINED

MEMBER_LEASE_S = 2.0  # wall s without feedback after which a live member (frozen) leaves the membership
STARTUP_TIMEOUT_S = 120.0
REBUILD_LOOK_S = 0.2  # wall s a restarted leader listens before it rebuilds (realtime)
LANDING_WAIT_S = 30.0  # wall s beyond its deadline a lockstep turn waits for the plant's membership changes due
LEFT_BEHIND_STEPS = 50  # lockstep: every member this far past the leader's step went on without it (a
# leader frozen past its token's lease: they fell back; a late one holds them back a step per deadline)
NOTED = ("leader_member_included", "leader_member_dropped", "leader_left_behind")  # carry the wall time


class LeaderNode:
    """A thin shell around `fleet.leader_machine.LeaderMachine`: Zenoh callbacks queue what arrives,
    the main loop decodes it and hands it to the machine, encodes and publishes what the machine
    returns, and holds the wall clock (the lockstep deadline, the realtime tick, the members' lease)."""

    def __init__(self, session: zenoh.Session, sc: Scenario, run: str, wait_recorder: bool = True,
                 restarted: bool = False):
        self.sc, self.keys = sc, m.Keys(run)
        self.restarted = restarted
        self.realtime = sc.timing.mode == "realtime"
        self.machine = LeaderMachine(sc, fresh=False)  # no state until we know whether the run is fresh
        self.core = self.machine.core
        self.p = self.machine.p
        self.q: queue.SimpleQueue = queue.SimpleQueue()  # C: no Python-level lock per item (the hot path)
        self.wait_recorder = wait_recorder
        self.recorders: set[str] = set()
        self.counts: dict[str, int] = {}
        self.stale_feedback = 0
        self.heard: dict[int, float] = {}  # ship -> wall time of its newest feedback
        self.ended = False
        # lockstep, once its first broadcast is out: membership from the plant's events, in steps
        self.by_plant = False
        self.key_of = {"leader": self.keys.leader, "leader_events": self.keys.leader_events}
        self.pubs = {topic: publisher(session, key) for topic, key in self.key_of.items()}
        self.subs = [
            session.declare_subscriber(f"{self.keys.root}/ship/*/feedback", self._on_feedback),
            session.liveliness().declare_subscriber(f"{self.keys.root}/alive/**", self._on_alive, history=True),
            session.declare_subscriber(self.keys.events, self._on_event),
            on_token_loss(session, self.keys.alive("plant", 0), lambda: self.q.put(("end",))),
        ]
        self.session = session
        self.token: object | None = None  # declared once the leader can answer at once (see run)

    @property
    def bad(self) -> dict[str, int]:
        return self.machine.bad

    # -- callbacks (zenoh threads) -------------------------------------------------------------
    def _on_feedback(self, sample: zenoh.Sample) -> None:
        self.q.put(("fb", str(sample.key_expr), sample.payload.to_bytes()))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        self.q.put(("alive", parts[-2], parts[-1], sample.kind == zenoh.SampleKind.PUT))

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            ev = m.decode("events", sample.payload.to_bytes())
        except m.BadMessage:
            return
        # the plant ends a run after its last step; an end announced earlier is not the plant's
        if ev.kind == "run_ended" and ev.step is not None and ev.step >= self.sc.steps:
            self.q.put(("end",))
        elif ev.kind in (MEMBER_LOST, MEMBER_REJOINED) and not self.realtime:
            self.q.put(("member", ev.ship, ev.kind == MEMBER_REJOINED, ev.step))

    # -- publishing ------------------------------------------------------------------------------
    def flush(self, outs: list[Out] | None = None) -> None:
        """Encode and publish what the machine emitted (`outs`: these, taken from it before)."""
        for o in self.machine.take() if outs is None else outs:
            msg = o.msg
            if o.topic == "leader_events" and msg.kind in NOTED and isinstance(msg.detail, dict):
                msg = msgspec.structs.replace(msg, detail={**msg.detail, "wall": time.time()})
            self.pubs[o.topic].put(m.encode(msg))
            key = self.key_of[o.topic]
            self.counts[key] = self.counts.get(key, 0) + 1

    def event(self, kind: str, ship: int | None, detail: dict | str = "") -> None:
        self.machine.event(kind, ship, detail)
        self.flush()

    # -- inputs ----------------------------------------------------------------------------------
    def _handle(self, item: tuple) -> None:
        mach = self.machine
        if item[0] == "end":
            self.ended = True
        elif item[0] == "alive":
            _, role, ident, up = item
            if role == "recorder":
                (self.recorders.add if up else self.recorders.discard)(ident)
            elif role == "vessel" and not self.by_plant:
                try:
                    sid = int(ident)
                except ValueError:
                    return
                mach.vessel_token(sid, up)
        elif item[0] == "member":  # (lockstep only)
            mach.member_change(*item[1:])
        elif item[0] == "fb":
            try:
                fb = m.decode("feedback", item[2])
            except m.BadMessage as exc:
                mach.bad_message(exc.reason)
                return
            if mach.feedback(m.ship_of_key(item[1]), fb):
                self.heard[fb.ship] = time.monotonic()
        self.flush()

    def _next(self, timeout: float) -> tuple | None:
        try:
            return self.q.get(timeout=max(timeout, 0.0))
        except queue.Empty:
            return None

    def _expire(self) -> None:
        """A member silent for longer than the lease (frozen) leaves the membership."""
        now = time.monotonic()
        for sid in sorted(self.core.members):
            if now - self.heard.get(sid, now) > MEMBER_LEASE_S:
                self.machine.lease_expired(sid)
        self.flush()

    def publish(self) -> None:
        self.machine.publish()
        self.flush()

    # -- the run -------------------------------------------------------------------------------------
    def under_way(self, look_s: float = 0.5) -> bool:
        """Is the fleet already running (a restarted leader)? Looked at before the token is declared:
        a fresh fleet's vessels wait for the token before they start. Told so (`restarted`, lockstep:
        the launcher's restart): yes, once the members' tokens are in (the hub sends a new session
        every token there is before it passes on anything this leader's own token brings about).
        Otherwise: feedback is flowing."""
        if self.restarted and not self.realtime:
            until = time.monotonic() + STARTUP_TIMEOUT_S
            while not self.core.live and time.monotonic() < until:
                item = self._next(0.05)
                if item is not None:
                    self._handle(item)
            print(f"leader: started again, members {sorted(self.core.live)}", flush=True)
            return True
        until = time.monotonic() + look_s
        while time.monotonic() < until and not self.core.members:
            item = self._next(until - time.monotonic())
            if item is not None:
                self._handle(item)
        return bool(self.core.members)

    def declare(self) -> None:
        self.token = self.session.liveliness().declare_token(self.keys.alive("leader", 0))

    def wait_for_fleet(self) -> None:
        """Every vessel (and the recorder) up before leader(0)."""
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        want = set(self.sc.ship_ids)
        while not (want <= self.core.live and (self.recorders or not self.wait_recorder)):
            if time.monotonic() > deadline:
                raise TimeoutError(f"leader: vessels {sorted(want - self.core.live)} not alive after "
                                   f"{STARTUP_TIMEOUT_S} s")
            item = self._next(0.2)
            if item is not None:
                self._handle(item)

    def rebuild(self) -> list[Out]:
        """A restarted leader: one round of feedback of one step from every live member (the newest
        step they have all reached; at the deadline, those heard), then the median of their copies.
        Its events are published; its broadcast is returned, for the caller to publish."""
        t0 = time.monotonic()
        deadline_s = self.sc.timing.deadline_ms / 1000.0
        first_heard: float | None = None
        mach = self.machine
        while True:
            heard = any(h for s, h in mach.copies.items() if s in self.core.live)
            now = time.monotonic()
            if heard and first_heard is None:
                first_heard = now
            if self.realtime:
                # (a short look first: the liveliness of every member reaches a new session soon, not at once)
                settled = now > t0 + REBUILD_LOOK_S
                if heard and ((settled and mach.can_rebuild()) or now > t0 + deadline_s):
                    break
            elif heard and (mach.can_rebuild() or now > first_heard + deadline_s):
                break  # lockstep: the round of the step it came back at, from every live member
            item = self._next(0.05)
            if item is not None:
                self._handle(item)
        mach.rebuild()
        outs = mach.take()
        self.flush([o for o in outs if o.topic == "leader_events"])
        return [o for o in outs if o.topic != "leader_events"]

    def run_lockstep(self) -> None:
        deadline_s = self.sc.timing.deadline_ms / 1000.0
        n = self.sc.steps
        mach = self.machine
        while not self.ended and (self.core.state is None or self.core.state.step < n):
            if self.core.state is None:  # thawed after its lapse (LeaderMachine.feedback): it rebuilds
                self.flush(self.rebuild())
                continue
            k = self.core.state.step
            # feedback(k) from every live vessel, or the deadline; and the plant's membership changes
            # the schedule lands by step k (fleet.faults.landings), however long they take. The
            # deadline runs once the fleet is at step k (some feedback of k - 1 is in: a rebuilt
            # leader's first broadcast is REJOIN_STEPS ahead of the fleet), and anew from a change
            # waited for (a restarted member answers once it is up)
            t_pub = time.monotonic() if max(mach.arrived.values(), default=-1) >= k - 1 or not mach.waited() \
                else None
            was_awaited = bool(mach.awaited())
            while not self.ended and self.core.state is not None:
                if mach.held():  # frozen here, its token lapsing: waits for the thaw, however long
                    item = self._next(0.5)
                    if item is not None:
                        self._handle(item)
                    continue
                awaited = mach.awaited()
                if was_awaited and not awaited and t_pub is not None:
                    t_pub = time.monotonic()
                was_awaited = bool(awaited)
                if not awaited and not mach.missing() and mach.waited():  # (with no member, wait the
                    break  # deadline: never race ahead)
                if t_pub is None:  # the fleet is not at this step yet
                    if max(mach.arrived.values(), default=-1) < k - 1:
                        item = self._next(0.5)
                        if item is not None:
                            self._handle(item)
                        continue
                    t_pub = time.monotonic()
                left = t_pub + deadline_s + (LANDING_WAIT_S if awaited else 0.0) - time.monotonic()
                if left <= 0:
                    break
                item = self._next(left)
                if item is not None:
                    self._handle(item)
            if self.ended:
                break
            if self.core.state is None:
                continue
            self.stale_feedback += len(mach.missing())
            if self._left_behind(k):
                self._rejoin()
                continue
            mach.turn()
            self.flush()

    def _left_behind(self, k: int) -> bool:
        """Has the fleet gone on without this leader (fresh feedback of steps far past its own: a thaw)?"""
        now = time.monotonic()
        mach = self.machine
        ahead = [mach.arrived.get(s, -1) for s in mach.waited()
                 if now - self.heard.get(s, -math.inf) < MEMBER_LEASE_S]
        return bool(ahead) and min(ahead) > k + LEFT_BEHIND_STEPS

    def _rejoin(self) -> None:
        """Frozen while the fleet went on with the open-loop leader: its own state is stale, so it rejoins
        as a restarted leader does (rebuilt from the members' copies, a step ahead), and every vessel
        takes it back at the same step with what it holds."""
        self.machine.left_behind()
        self.flush(self.rebuild())

    def run_realtime(self) -> None:
        tm = self.sc.timing
        period = tm.dt / tm.speed
        n = self.sc.steps
        t0 = time.perf_counter() - self.core.state.step * period
        while not self.ended and self.core.state.step < n:
            until = t0 + (self.core.state.step + 1) * period
            while not self.ended:
                left = until - time.perf_counter()
                if left <= 0:
                    break
                item = self._next(left)
                if item is not None:
                    self._handle(item)
            if time.perf_counter() - until > MEMBER_LEASE_S:  # stopped longer than a lease (a freeze):
                self._rejoin()  # the fleet went on without it (its schedule, t0, stays the wall clock's)
                continue
            self._expire()
            self.machine.turn()
            self.flush()

    def run(self) -> None:
        if self.under_way():
            if self.realtime:
                held = self.rebuild()
                self.declare()
                self.flush(held)
            else:  # its token first: the plant lands the restart once it is up, then the round comes
                self.declare()
                self.flush(self.rebuild())
                self.by_plant = True
        else:
            self.declare()
            self.wait_for_fleet()
            self.core.state = leader_start(self.p)
            self.machine.start()
            self.by_plant = not self.realtime
            self.flush()
        if self.sc.timing.mode == "realtime":
            self.run_realtime()
        else:
            self.run_lockstep()
        while not self.ended:  # the last leader message is out: wait for the plant to end the run
            item = self._next(0.5)
            if item is not None:
                self._handle(item)

    def say_counts(self) -> None:
        """Its counts, on the bus, as it leaves."""
        c = self.machine.counts()
        self.event(m.NODE_COUNTS, None, {"node": "leader", "published": dict(self.counts), "bad": c["bad"],
                                       "stale_feedback": self.stale_feedback,
                                       "feedback_links": c["feedback_links"]})


def add_arguments(ap: argparse.ArgumentParser) -> None:
    add_node_arguments(ap)
    ap.add_argument("--no-recorder", action="store_true", help="do not wait for a recorder before leader(0)")
    ap.add_argument("--restarted", action="store_true",
                    help="started again while the fleet runs (the launcher's restart): rebuild from the members' "
                         "feedback instead of starting at leader(0)")


def run_from_args(a: argparse.Namespace) -> int:
    install_signal_handlers()
    with node_session(a.connect, a.node_mode) as s:
        key = m.Keys(a.run).scenario
        sc = parse_scenario(fetch_scenario(s, key), key)
        if not sc.path_following:
            raise ValueError(f"scenario {sc.name!r} has [formation] strategy = {sc.formation.strategy!r}: "
                             "no leader node to run")
        node = LeaderNode(s, sc, a.run, wait_recorder=not a.no_recorder, restarted=a.restarted)
        try:
            node.run()
        finally:
            node.say_counts()
            time.sleep(0.3)  # let the last samples leave before the session closes
    return 0
