"""The vessel node: one process running the guided law for its own ship (or a group of K ships,
each its own controller with its own keys). It subscribes to its own ships' state keys and the
run's events only (and watches the plant's liveliness token): no vessel ever hears another vessel."""

from __future__ import annotations

import argparse
import threading
import time
import traceback

import zenoh

from fleet import messages as m
from fleet.scenario_toml import parse_scenario
from fleet.vessel_machine import VesselMachine
from launch import exitcodes
from launch.zsession import (
    add_node_arguments,
    fetch_scenario,
    install_signal_handlers,
    node_session,
    non_negative_number,
    on_token_loss,
    publisher,
)

PLUGIN_STOPS = "its vessel stops"  # said after a plug-in's failure
RECORDER_WAIT_S = 10.0  # a vessel waits this long for a recorder before it declares itself alive


class VesselNode:
    """A thin shell around `fleet.vessel_machine.VesselMachine`: decode, hand to the machine, encode
    and publish what it returns; the wall clock of a step waiting for its leader message."""

    def __init__(self, session: zenoh.Session, scenario_text: str, run: str, ships: list[int],
                 recorder_wait_s: float = RECORDER_WAIT_S):
        self.keys = m.Keys(run)
        sc = parse_scenario(scenario_text, self.keys.scenario)
        unknown = [s for s in ships if s not in sc.ship_ids]
        if unknown:
            raise SystemExit(f"error: ships {unknown} are not in scenario {sc.name!r} (ships {sc.ship_ids})")
        self.ships = ships
        self.sc = sc
        self.machine = VesselMachine(sc, ships)
        self.core = self.machine.core
        self.counts: dict[str, int] = {}
        self.state_keys = {self.keys.state(sid): sid for sid in ships}
        topics = ["cmd", "guidance", "ship_events"] + (["feedback"] if sc.path_following else [])
        self.pubs = {(t, sid): (getattr(self.keys, t)(sid), publisher(session, getattr(self.keys, t)(sid)))
                     for t in topics for sid in ships}
        self.ev_pub = self.pubs[("ship_events", ships[0])][1]
        own = [self.keys.state(sid) for sid in ships] + [self.keys.events]
        self.subscribed = list(own)
        # The law runs right in the subscriber's callback, far cheaper than a hop: no hand-off to another
        # thread on the critical path of a lockstep step. One lock, as a group's keys have a thread each.
        self.lock = threading.Lock()
        self.ended = threading.Event()
        self.failed: int = 0  # the exit code the node leaves with: 3 diverged, 8 its plug-in failed, 1 any other
        self.follow = sc.path_following
        self.waiting_since: dict[int, float] = {}  # step -> wall time it began waiting for its leader message
        # lockstep: how long a vessel holding state(k) waits for leader(k) while the leader's token is
        # there (a frozen leader's token goes at its lease, then the vessels fall back)
        self.leader_wait_s = sc.timing.deadline_ms / 1000.0
        self.subs: list = []
        if self.follow:
            self.leader_seen = threading.Event()
            self.subs.append(session.declare_subscriber(self.keys.leader, self._on_sample))
            self.subs.append(session.liveliness().declare_subscriber(self.keys.alive("leader", 0),
                                                                     self._on_leader_token, history=True))
            self.subscribed.append(self.keys.leader)
        self.subs += [session.declare_subscriber(k, self._on_sample) for k in own]
        self.subs.append(on_token_loss(session, self.keys.alive("plant", 0), self.plant_gone))
        self._wait_for_recorder(session, recorder_wait_s)
        if self.follow:
            self._wait_for_leader(recorder_wait_s)
        # The plant starts (or takes this member back) once it sees these tokens
        self.tokens = [session.liveliness().declare_token(self.keys.alive("vessel", sid)) for sid in ships]

    @property
    def bad(self) -> int:
        return self.machine.bad

    @property
    def bad_by_reason(self) -> dict[str, int]:
        return self.machine.bad_by_reason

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

    def _wait_for_leader(self, wait_s: float) -> None:
        """A fresh fleet starts with its leader: wait (at most wait_s) for its token, so that the
        first states are answered with leader(0); without one the vessels run the open-loop leader."""
        if wait_s > 0 and not self.leader_seen.wait(wait_s):
            print(f"vessel: no leader seen after {wait_s:g} s; dead-reckoning the open-loop leader", flush=True)

    def _on_leader_token(self, sample: zenoh.Sample) -> None:
        up = sample.kind == zenoh.SampleKind.PUT
        with self.lock:
            if up:
                self.leader_seen.set()
            self.machine.leader_token(up)
            self._publish()
            if self.machine.failed is not None:
                self._stopped()

    def _publish(self) -> None:
        """Encode and publish what the machine answered; time the steps that began to wait."""
        mach = self.machine
        for o in mach.take():
            key, pub = self.pubs[(o.topic, o.ship)]
            if pub.put(m.encode(o.msg)):  # not sent when the session closed under a late answer (run over)
                self.counts[key] = self.counts.get(key, 0) + 1
        if self.follow:
            now = time.monotonic()
            for step in mach.waiting:
                self.waiting_since.setdefault(step, now)
            for step in [s for s in self.waiting_since if s not in mach.waiting]:
                del self.waiting_since[step]

    def handle(self, sample: zenoh.Sample) -> bool:
        """Process one sample; False when the run has ended."""
        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        mach = self.machine
        kind = "events" if key == self.keys.events else "leader" if key == self.keys.leader else "state"
        try:
            msg = m.decode(kind, data)
        except m.BadMessage as exc:
            mach.bad_message(kind, exc.reason)
            return True
        if kind == "events":
            mach.event(msg)
        elif kind == "leader":
            mach.leader(msg)
        else:
            mach.state(msg, self.state_keys.get(key) == msg.ship)
        self._publish()
        return not mach.ended

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self.ended.is_set():
            return
        with self.lock:
            try:
                if not self.handle(sample):
                    self._stopped()
            except m.DivergedError as exc:  # the law blew up: say so as the plant does, send nothing
                print(f"error: the simulation diverged ({exc}); {m.never_sent(exc)}", flush=True)
                self.failed = 3
                self.ended.set()
            except Exception:  # noqa: BLE001 - a vessel that cannot answer must leave, not linger stale
                traceback.print_exc()
                self.failed = 1
                self.ended.set()

    def _stopped(self) -> None:
        """The run ended, or this vessel's plug-in controller failed (then one line, and its exit code)."""
        exc = self.machine.failed
        if exc is not None:
            print(f"error: {exc}; {PLUGIN_STOPS}", flush=True)
            self.failed = exitcodes.PLUGIN_FAILED
        self.ended.set()

    def say_counts(self, name: str) -> None:
        """Its counts, on the bus (its first ship's events key), as it leaves."""
        c = self.machine.counts()
        detail = {"node": name, "published": dict(self.counts), "bad": c["bad"], "bad_by_reason": c["bad_by_reason"],
                  "leader_links": c["leader_links"]}
        sid = self.ships[0]
        self.ev_pub.put(m.encode(m.Event(m.SCHEMA_VERSION, 0.0, m.NODE_COUNTS, sid, detail, None)))

    def plant_gone(self) -> None:
        print("vessel: the plant's token is gone; leaving", flush=True)
        self.ended.set()

    def run(self) -> None:
        """Wait for the end. Path following: also hand the machine the deadline of a step that waits
        for its leader message longer than leader_wait_s; sleeping until the oldest waiting step is
        due (and never longer than leader_wait_s, so that a step that begins to wait meanwhile is
        seen in time) instead of polling."""
        timeout = self.leader_wait_s if self.follow else 0.5
        while not self.ended.wait(timeout):
            if self.follow:
                with self.lock:
                    now = time.monotonic()
                    for step, since in sorted(self.waiting_since.items()):
                        if now - since > self.leader_wait_s:
                            self.machine.deadline(step)
                            if step in self.machine.waiting:  # (it waits for its leader's token instead)
                                self.waiting_since[step] = now
                    self._publish()
                    if self.machine.failed is not None:
                        self._stopped()
                    due = min(self.waiting_since.values(), default=None)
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
            node.say_counts("vessel-" + "-".join(map(str, ships)))  # as the launcher names it
    return node.failed
