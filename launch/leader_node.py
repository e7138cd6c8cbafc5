"""The leader node (strategic path following): integrates the virtual leader with the members'
feedback and broadcasts it on fleet/<run>/leader. A thin shell around `fleet.leader.LeaderCore`.

Lockstep: leader(k) goes out once feedback(k - 1) has come from every live member (or the deadline
passed: that member's last feedback is used and counted stale); leader(0) once every vessel and the
recorder are up. Realtime: it ticks with the wall clock like the plant and uses each member's newest
feedback, dropping a member whose feedback is older than the lease. A leader started while the fleet
is already running (a restart) rebuilds (varpi_1, U) from the first round of feedback: the median of
the members' copies.
"""

from __future__ import annotations

import argparse
import math
import queue
import time

import zenoh

from fleet import messages as m
from fleet.leader import LeaderCore, LeaderParams
from fleet.leader_machine import rebuilt_leader
from fleet.links import Intake
from fleet.scenario import Scenario
from fleet.scenario_toml import parse_scenario
from launch.zsession import (
    add_node_arguments,
    fetch_scenario,
    install_signal_handlers,
    node_session,
    on_token_loss,
    publisher,
)

MEMBER_LEASE_S = 2.0  # wall s without feedback after which a live member (frozen) leaves the membership
STARTUP_TIMEOUT_S = 120.0
REBUILD_LOOK_S = 0.2  # wall s a restarted leader listens before it rebuilds
LEFT_BEHIND_STEPS = 50  # lockstep: every member this far past the leader's step went on without it (a
# leader frozen past its token's lease: they fell back; a late one holds them back a step per deadline)
BAD_KINDS = ("undecodable", "wrong_schema", "non_finite", "unknown_ship", "wrong_key")


class LeaderNode:
    def __init__(self, session: zenoh.Session, sc: Scenario, run: str, wait_recorder: bool = True):
        self.sc, self.keys = sc, m.Keys(run)
        self.realtime = sc.timing.mode == "realtime"
        self.p: LeaderParams = sc.leader_params()
        self.core = LeaderCore(self.p)  # no state until we know whether the run is fresh
        self.q: queue.Queue = queue.Queue()
        self.wait_recorder = wait_recorder
        self.recorders: set[str] = set()
        self.counts: dict[str, int] = {}
        self.bad = dict.fromkeys(BAD_KINDS, 0)
        self.stale_feedback = 0
        self.heard: dict[int, float] = {}  # ship -> wall time of its newest feedback
        self.expired: set[int] = set()  # live but dropped at their lease (frozen): not waited for
        self.arrived: dict[int, int] = {}  # ship -> the newest step whose feedback arrived (used or not)
        self.copies: dict[int, dict[int, tuple[float, float]]] = {}  # ship -> step -> its (varpi_1, U)
        self.intake = Intake(sc, "feedback")  # loss, delay and range on the ships' feedback links
        self.ended = False
        self.pub = publisher(session, self.keys.leader)
        self.pub_events = publisher(session, self.keys.events)
        self.subs = [
            session.declare_subscriber(f"{self.keys.root}/ship/*/feedback", self._on_feedback),
            session.liveliness().declare_subscriber(f"{self.keys.root}/alive/**", self._on_alive, history=True),
            session.declare_subscriber(self.keys.events, self._on_event),
            on_token_loss(session, self.keys.alive("plant", 0), lambda: self.q.put(("end",))),
        ]
        self.session = session
        self.token: object | None = None  # declared once the leader can answer at once (see run)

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

    # -- bookkeeping ----------------------------------------------------------------------------
    def event(self, kind: str, ship: int | None, detail: dict | str = "") -> None:
        st = self.core.state
        step = st.step if st is not None else None
        t = step * self.p.dt if step is not None else 0.0
        self.pub_events.put(m.encode(m.Event(m.SCHEMA_VERSION, t, kind, ship, detail, step)))
        self.counts[self.keys.events] = self.counts.get(self.keys.events, 0) + 1

    def _transitions(self, changes: list[tuple[str, int]], why: str) -> None:
        for kind, ship in changes:
            self.event(kind, ship, {"why": why, "wall": time.time()})

    def _decode(self, key: str, data: bytes) -> m.Feedback | None:
        try:
            fb = m.decode("feedback", data)
        except m.BadMessage as exc:
            self.bad[exc.reason] = self.bad.get(exc.reason, 0) + 1
            return None
        if fb.ship not in self.sc.ship_ids:
            self.bad["unknown_ship"] += 1
            return None
        if m.ship_of_key(key) != fb.ship:
            self.bad["wrong_key"] += 1
            return None
        return fb

    def _handle(self, item: tuple) -> None:
        if item[0] == "end":
            self.ended = True
        elif item[0] == "alive":
            _, role, ident, up = item
            if role == "recorder":
                (self.recorders.add if up else self.recorders.discard)(ident)
            elif role == "vessel":
                try:
                    sid = int(ident)
                except ValueError:
                    return
                if sid in self.sc.ship_ids:
                    self.expired.discard(sid)
                    self._transitions(self.core.set_live(sid, up), "killed" if not up else "")
        elif item[0] == "fb":
            fb = self._decode(item[1], item[2])
            if fb is not None:
                self.heard[fb.ship] = time.monotonic()
                self.expired.discard(fb.ship)
                self.arrived[fb.ship] = max(self.arrived.get(fb.ship, -1), fb.step)
                if self.core.state is None:  # a restarted leader: the members' recent copies, for the rebuild
                    h = self.copies.setdefault(fb.ship, {})
                    h[fb.step] = (fb.varpi_1, fb.U)
                    for old in [k for k in h if k < fb.step - 1000]:
                        del h[old]
                self.intake.offer(fb.ship, fb, fb.step, fb.p, fb.varpi_1)
                if self.core.state is None or self.realtime:  # not waiting on steps: usable when it comes
                    self._release(fb.step)

    def _release(self, step: int) -> None:
        """Feedback that reaches the leader by `step` (in time, or delayed until then) is taken."""
        for sid in self.sc.ship_ids:
            for fb in self.intake.release(sid, step):
                self._transitions(self.core.take_feedback(fb), "feedback")
        self._transitions(self.core.drop_silent(), "silent")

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
                self.expired.add(sid)
                self._transitions(self.core.drop(sid), "lease")

    def publish(self) -> None:
        self.pub.put(m.encode(self.core.message()))
        self.counts[self.keys.leader] = self.counts.get(self.keys.leader, 0) + 1

    # -- the run -------------------------------------------------------------------------------------
    def under_way(self, look_s: float = 0.5) -> bool:
        """Is the fleet already running (feedback flowing: a restarted leader)? Looked at before the
        token is declared: a fresh fleet's vessels wait for the token before they start."""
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

    def rebuild(self) -> None:
        """A restarted leader: one round of feedback of one step from every live member (the newest
        step they have all reached), then the median of their copies of that step."""
        t0 = time.monotonic()
        deadline = t0 + self.sc.timing.deadline_ms / 1000.0
        while True:
            have = {s: h for s, h in self.copies.items() if s in self.core.live and h}
            # (a short look first: the liveliness of every member reaches a new session soon, not at once)
            settled = time.monotonic() > t0 + REBUILD_LOOK_S
            if have and ((settled and self.core.live <= set(have)) or time.monotonic() > deadline):
                break
            item = self._next(0.05)
            if item is not None:
                self._handle(item)
        st, detail = rebuilt_leader(self.p, have)
        self.core.state = st
        self.event("leader_rebuilt", None, {**detail, "members": sorted(self.core.members)})

    def run_lockstep(self) -> None:
        deadline_s = self.sc.timing.deadline_ms / 1000.0
        n = self.sc.steps
        while not self.ended and self.core.state is not None and self.core.state.step < n:
            k = self.core.state.step
            t_pub = time.monotonic()
            while not self.ended:  # feedback(k) from every live vessel, or the deadline
                waited = self.core.live - self.expired
                missing = {s for s in waited if self.arrived.get(s, -1) < k}
                if not missing and waited:  # (with no member, wait the deadline: never race ahead of the fleet)
                    break
                left = t_pub + deadline_s - time.monotonic()
                if left <= 0:
                    self.stale_feedback += len(missing)
                    self._expire()
                    break
                item = self._next(left)
                if item is not None:
                    self._handle(item)
            if self.ended:
                break
            if self._left_behind(k):
                self._rejoin()
                continue
            self._release(k)
            self.core.tick()
            self.publish()

    def _left_behind(self, k: int) -> bool:
        """Has the fleet gone on without this leader (fresh feedback of steps far past its own: a thaw)?"""
        now = time.monotonic()
        ahead = [self.arrived.get(s, -1) for s in self.core.live - self.expired
                 if now - self.heard.get(s, -math.inf) < MEMBER_LEASE_S]
        return bool(ahead) and min(ahead) > k + LEFT_BEHIND_STEPS

    def _rejoin(self) -> None:
        """Frozen while the fleet went on with the open-loop leader: its own state is stale, so it rejoins
        as a restarted leader does (rebuilt from the members' copies, a step ahead), and every vessel
        takes it back at the same step with what it holds."""
        stale = self.core.state.step if self.core.state is not None else None
        self.core.state = None
        self.copies.clear()
        self.rebuild()
        # (said once the members are heard again: a thawed session may not be back at once)
        self.event("leader_left_behind", None, {"stale_step": stale, "fleet_at": min(self.arrived.values()),
                                                "wall": time.time()})
        self.publish()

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
            self.core.tick()
            self.publish()

    def run(self) -> None:
        if self.under_way():
            self.rebuild()
            self.declare()
            self.publish()
        else:
            self.declare()
            self.wait_for_fleet()
            self.core.state = LeaderCore.fresh(self.p).state
            self.event("leader_started", None, {"members": sorted(self.core.live)})
            self.publish()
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
        self.event(m.NODE_COUNTS, None, {"node": "leader", "published": dict(self.counts), "bad": dict(self.bad),
                                       "stale_feedback": self.stale_feedback,
                                       "feedback_links": self.intake.faults.counts()})


def add_arguments(ap: argparse.ArgumentParser) -> None:
    add_node_arguments(ap)
    ap.add_argument("--no-recorder", action="store_true", help="do not wait for a recorder before leader(0)")


def run_from_args(a: argparse.Namespace) -> int:
    install_signal_handlers()
    with node_session(a.connect, a.node_mode) as s:
        key = m.Keys(a.run).scenario
        sc = parse_scenario(fetch_scenario(s, key), key)
        if not sc.path_following:
            raise ValueError(f"scenario {sc.name!r} has [formation] strategy = {sc.formation.strategy!r}: "
                             "no leader node to run")
        node = LeaderNode(s, sc, a.run, wait_recorder=not a.no_recorder)
        try:
            node.run()
        finally:
            node.say_counts()
            time.sleep(0.3)  # let the last samples leave before the session closes
    return 0
