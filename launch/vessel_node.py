"""The vessel node: one process running the guided law for its own ship (or a group of K ships,
each its own controller with its own keys). It subscribes to its own ships' state keys and the
run's events only (and watches the plant's liveliness token): no vessel ever hears another vessel."""

from __future__ import annotations

import argparse
import json
import threading
import time
import traceback

import zenoh

from fleet import messages as m
from fleet.scenario_toml import parse_scenario
from fleet.vessel import VesselCore
from launch.zsession import (
    Publisher,
    add_node_arguments,
    fetch_scenario,
    install_signal_handlers,
    node_session,
    non_negative_number,
    on_token_loss,
    publisher,
)

RECORDER_WAIT_S = 10.0  # a vessel waits this long for a recorder before it declares itself alive


class VesselNode:
    def __init__(self, session: zenoh.Session, scenario_text: str, run: str, ships: list[int],
                 recorder_wait_s: float = RECORDER_WAIT_S):
        self.keys = m.Keys(run)
        sc = parse_scenario(scenario_text, self.keys.scenario)
        unknown = [s for s in ships if s not in sc.ship_ids]
        if unknown:
            raise SystemExit(f"error: ships {unknown} are not in scenario {sc.name!r} (ships {sc.ship_ids})")
        self.ships = ships
        self.sc = sc
        self.core = VesselCore(sc, ships)
        self.pending: dict[int, dict[int, m.ShipState]] = {}
        self.counts: dict[str, int] = {}
        self.bad = 0
        self.bad_by_reason: dict[str, int] = {}  # "kind/reason" -> messages counted and dropped
        self.last_step = sc.steps
        self.cmd_pubs = {sid: publisher(session, self.keys.cmd(sid)) for sid in ships}
        self.guid_pubs = {sid: publisher(session, self.keys.guidance(sid)) for sid in ships}
        own = [self.keys.state(sid) for sid in ships] + [self.keys.events]
        self.subscribed = list(own)
        # The law runs right in the subscriber's callback, far cheaper than a hop: no hand-off to another
        # thread on the critical path of a lockstep step. One lock, as a group's keys have a thread each.
        self.lock = threading.Lock()
        self.ended = threading.Event()
        self.failed: int = 0  # the exit code the node leaves with: 3 diverged, 1 any other failure
        # everything a callback reads is set before the first subscription: a state may come at once
        self.follow = sc.path_following
        self.subs: list = []
        if self.follow:
            self._setup_leader(session)
        self.subs += [session.declare_subscriber(k, self._on_sample) for k in own]
        self.subs.append(on_token_loss(session, self.keys.alive("plant", 0), self.plant_gone))
        self._wait_for_recorder(session, recorder_wait_s)
        if self.follow:
            self._wait_for_leader(recorder_wait_s)
        # The plant starts (or takes this member back) once it sees these tokens
        self.tokens = [session.liveliness().declare_token(self.keys.alive("vessel", sid)) for sid in ships]

    def _wait_for_recorder(self, session: zenoh.Session, wait_s: float) -> None:
        """Wait (at most wait_s) until this session sees a recorder's liveliness token. The recorder
        declares its subscriber before its token, and a session learns one peer's declarations in
        the order they were made, so from then on this vessel's first answer is routed to the
        recorder too. Without this wait a vessel could answer step 0 before it knew of the
        recorder's subscription, and that answer would go unrecorded."""
        if wait_s <= 0:  # told there is no recorder to wait for
            return
        seen = threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                seen.set()

        sub = session.liveliness().declare_subscriber(self.keys.alive("recorder", "*"), on_token, history=True)
        try:
            if not seen.wait(wait_s):
                print(f"vessel: no recorder seen after {wait_s:g} s; going on (its answers may go unrecorded)",
                      flush=True)
        finally:
            sub.undeclare()

    def _bad(self, kind: str, reason: str) -> None:
        self.bad += 1
        self.bad_by_reason[f"{kind}/{reason}"] = self.bad_by_reason.get(f"{kind}/{reason}", 0) + 1

    # -- strategic path following: the leader's broadcast in, feedback out ----------------------
    def _setup_leader(self, session: zenoh.Session) -> None:
        self.leader_msgs: dict[int, m.Leader] = {}  # step -> the leader's message of that step
        self.leader_seen = threading.Event()
        self.leader_present = False
        self.waiting: dict[int, float] = {}  # step -> wall time its states were complete, awaiting leader(k)
        # lockstep: how long a vessel holding state(k) waits for leader(k) while the leader's token is
        # there (a frozen leader's token goes at its lease, then the vessels fall back)
        self.leader_wait_s = self.sc.timing.deadline_ms / 1000.0
        self.fb_pubs = {sid: publisher(session, self.keys.feedback(sid)) for sid in self.ships}
        self.ev_pubs = {sid: publisher(session, self.keys.ship_events(sid)) for sid in self.ships}
        self.realtime = self.sc.timing.mode == "realtime"
        self.newest_leader: m.Leader | None = None
        self.subs.append(session.declare_subscriber(self.keys.leader, self._on_sample))
        self.subs.append(session.liveliness().declare_subscriber(self.keys.alive("leader", 0), self._on_leader_token,
                                                                 history=True))
        self.subscribed.append(self.keys.leader)

    def _wait_for_leader(self, wait_s: float) -> None:
        """A fresh fleet starts with its leader: wait (at most wait_s) for its token, so that the
        first states are answered with leader(0); without one the vessels run the open-loop leader."""
        if wait_s > 0 and not self.leader_seen.wait(wait_s):
            print(f"vessel: no leader seen after {wait_s:g} s; dead-reckoning the open-loop leader", flush=True)

    def _on_leader_token(self, sample: zenoh.Sample) -> None:
        """The leader's token gone: fall back to the open-loop leader (U* = U_1) from the last message.
        Back: its next message is taken (until then the fallback holds, so all vessels stay alike)."""
        up = sample.kind == zenoh.SampleKind.PUT
        with self.lock:
            if up == self.leader_present:
                return
            self.leader_present = up
            if up:
                self.leader_seen.set()
                return
            for sid, c in self.core.controllers.items():
                c.leader_lost = True
                if c.last_step is not None:  # under way (not a leader that never came)
                    self._event("leader_lost", sid, c.last_step)
            self._answer_ready(force=True)

    def _event(self, kind: str, ship: int | None, step: int | None, detail: dict | str = "") -> None:
        t = step * self.sc.timing.dt if step is not None else 0.0
        self._put(self.ev_pubs[ship], self.keys.ship_events(ship),
                  m.encode(m.Event(m.SCHEMA_VERSION, t, kind, ship, detail, step)))

    def _any_lost(self) -> bool:
        """A member still on the open-loop leader: it takes the leader back only at the step of a
        broadcast it holds in time (a restarted leader's first one is for a step ahead), never waits."""
        return any(c.leader_lost for c in self.core.controllers.values())

    def _answer_ready(self, force: bool = False) -> None:
        """Answer every complete step whose leader message is in, or that has waited long enough
        (or whose leader is gone): then the vessels dead-reckon."""
        now = time.monotonic()
        for step in sorted(self.waiting):
            late = now - self.waiting[step] > self.leader_wait_s
            if step in self.leader_msgs or force or not self.leader_present or late:
                if late and step not in self.leader_msgs:
                    for sid in self.ships:
                        self._event("leader_late", sid, step)
                del self.waiting[step]
                self._answer_step(step)

    def _put(self, pub: Publisher, key: str, data: bytes) -> None:
        if pub.put(data):  # not sent when the session closed under a late answer (the run is over)
            self.counts[key] = self.counts.get(key, 0) + 1

    def handle(self, sample: zenoh.Sample) -> bool:
        """Process one sample; False when the run has ended."""
        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        if key == self.keys.events:
            try:
                ev = m.decode("events", data)
            except m.BadMessage as exc:
                self._bad("events", exc.reason)
                return True
            # the plant ends a run after its last step; an end announced earlier is not the plant's
            if ev.kind == "run_ended" and (ev.step is None or ev.step < self.last_step):
                self._bad("events", "out_of_place")
                return True
            return ev.kind != "run_ended"
        if self.follow and key == self.keys.leader:
            self._take_leader(data)
            return True
        try:
            st = m.decode("state", data)
        except m.BadMessage as exc:
            self._bad("state", exc.reason)
            return True
        if st.ship not in self.core.ids or key != self.keys.state(st.ship):
            self._bad("state", "wrong_key")
            return True
        slot = self.pending.setdefault(st.step, {})
        slot[st.ship] = st
        if len(slot) == len(self.ships):
            if (self.follow and not self.realtime and st.step not in self.leader_msgs and self.leader_present
                    and not self._any_lost()):
                self.waiting[st.step] = time.monotonic()  # lockstep: answer with leader(k) when it comes
                return True
            self._answer_step(st.step)
        return True

    def _take_leader(self, data: bytes) -> None:
        try:
            lm = m.decode("leader", data)
        except m.BadMessage as exc:
            self._bad("leader", exc.reason)
            return
        if self.newest_leader is None or lm.step > self.newest_leader.step:
            self.newest_leader = lm
        if self.realtime:  # judged on each ship's link as it arrives; the answers take what got through
            self.core.receive(lm)
        self.leader_msgs[lm.step] = lm
        for old in [s for s in self.leader_msgs if s < lm.step - 1000]:
            del self.leader_msgs[old]
        if lm.step in self.waiting:
            del self.waiting[lm.step]
            self._answer_step(lm.step)

    def _answer_step(self, step: int) -> None:
        slot = self.pending.get(step)
        if slot is None or len(slot) < len(self.ships):
            return
        for old in [s for s in self.pending if s <= step]:
            del self.pending[old]
        lm = None
        if self.follow:
            lm = None if self.realtime else self.leader_msgs.get(step)  # realtime: in the core already
            if lm is not None and not self.leader_present:
                lm = None  # the last broadcast of a leader already gone does not bring it back
        was_lost = {sid for sid, c in self.core.controllers.items() if c.leader_lost} if self.follow else set()
        cmds, guid = self.core.answer([slot[sid] for sid in self.core.ids], lm)
        for sid in sorted(was_lost):
            if not self.core.controllers[sid].leader_lost:
                self._event("leader_back", sid, step)
        for c in cmds:  # commands first: they are on the plant's critical path, telemetry is not
            self._put(self.cmd_pubs[c.ship], self.keys.cmd(c.ship), m.encode(c))
        if self.follow:
            for fb in self.core.feedback():
                self._put(self.fb_pubs[fb.ship], self.keys.feedback(fb.ship), m.encode(fb))
        for g in guid:
            self._put(self.guid_pubs[g.ship], self.keys.guidance(g.ship), m.encode(g))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self.ended.is_set():
            return
        with self.lock:
            try:
                if not self.handle(sample):
                    self.ended.set()
            except m.DivergedError as exc:  # the law blew up: say so as the plant does, send nothing
                print(f"error: the simulation diverged ({exc}); {m.never_sent(exc)}", flush=True)
                self.failed = 3
                self.ended.set()
            except Exception:  # noqa: BLE001 - a vessel that cannot answer must leave, not linger stale
                traceback.print_exc()
                self.failed = 1
                self.ended.set()

    def plant_gone(self) -> None:
        print("vessel: the plant's token is gone; leaving", flush=True)
        self.ended.set()

    def run(self) -> None:
        """Wait for the end. Path following: also answer a step that waits for its leader message
        longer than leader_wait_s; sleeping until the oldest waiting step is due (and never longer
        than leader_wait_s, so that a step that begins to wait meanwhile is seen in time) instead of
        polling."""
        timeout = self.leader_wait_s if self.follow else 0.5
        while not self.ended.wait(timeout):
            if self.follow:
                with self.lock:
                    if self.waiting:
                        self._answer_ready()
                    due = min(self.waiting.values(), default=None)
                    now = time.monotonic()
                timeout = self.leader_wait_s if due is None else min(self.leader_wait_s,
                                                                     max(0.001, due + self.leader_wait_s - now + 0.001))


def add_arguments(ap: argparse.ArgumentParser) -> None:
    add_node_arguments(ap)
    ap.add_argument("--ship", required=True, help="ship id, or several: 1,2,3")
    ap.add_argument("--recorder-wait", type=non_negative_number, default=RECORDER_WAIT_S, metavar="S",
                    help=f"seconds to wait for a recorder before declaring itself alive (default {RECORDER_WAIT_S:g}; "
                         "0 with a plant run with --no-recorder)")


def run_from_args(a: argparse.Namespace) -> int:
    install_signal_handlers()
    try:
        ships = list(dict.fromkeys(int(x) for x in str(a.ship).split(",") if x.strip()))
    except ValueError:
        raise ValueError(f"--ship takes ship ids like 3 or 1,2,3; got {a.ship!r}") from None
    if not ships:
        raise ValueError("--ship needs at least one ship id")
    with node_session(a.connect, a.node_mode, auth=a) as s:
        text = fetch_scenario(s, m.Keys(a.run).scenario)
        node = VesselNode(s, text, a.run, ships, a.recorder_wait)
        print(f"vessel {ships}: subscribed to {node.subscribed}", flush=True)
        try:
            node.run()
        finally:
            print("COUNTS " + json.dumps({"node": f"vessel-{a.ship}", "published": node.counts, "bad": node.bad,
                                          "bad_by_reason": node.bad_by_reason,
                                          "leader_links": node.core.link_counts()}), flush=True)
    return node.failed
