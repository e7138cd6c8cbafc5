"""The vessel node: one process running the guided law for its own ship (or a group of K ships,
each its own controller with its own keys). It subscribes to its own ships' state keys and the
run's events only (and watches the plant's liveliness token): no vessel ever hears another vessel."""

from __future__ import annotations

import argparse
import json
import threading
import traceback

import msgspec
import zenoh

from fleet import messages as m
from fleet.scenario import parse_scenario
from fleet.vessel import VesselCore
from launch.zsession import (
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
        self.core = VesselCore(sc, ships)
        self.pending: dict[int, dict[int, m.ShipState]] = {}
        self.counts: dict[str, int] = {}
        self.bad = 0
        self.cmd_pubs = {sid: publisher(session, self.keys.cmd(sid)) for sid in ships}
        self.guid_pubs = {sid: publisher(session, self.keys.guidance(sid)) for sid in ships}
        self.subscribed = [self.keys.state(sid) for sid in ships] + [self.keys.events]
        # The law runs right in the subscriber's callback (it takes microseconds): no hand-off to another thread
        # on the critical path of a lockstep step. One lock, as a group's keys have a thread each.
        self.lock = threading.Lock()
        self.ended = threading.Event()
        self.failed: int = 0  # the exit code the node leaves with: 3 diverged, 1 any other failure
        self.subs = [session.declare_subscriber(k, self._on_sample) for k in self.subscribed]
        self.subs.append(on_token_loss(session, self.keys.alive("plant", 0), self.plant_gone))
        self._wait_for_recorder(session, recorder_wait_s)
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

    def _put(self, pub: zenoh.Publisher, key: str, data: bytes) -> None:
        pub.put(data)
        self.counts[key] = self.counts.get(key, 0) + 1

    def handle(self, sample: zenoh.Sample) -> bool:
        """Process one sample; False when the run has ended."""
        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        if key == self.keys.events:
            try:
                ev = m.decode("events", data)
            except (msgspec.DecodeError, msgspec.ValidationError):
                return True
            return ev.kind != "run_ended"
        try:
            st = m.decode("state", data)
        except (msgspec.DecodeError, msgspec.ValidationError):
            self.bad += 1
            return True
        if st.ship not in self.core.ids:
            self.bad += 1
            return True
        slot = self.pending.setdefault(st.step, {})
        slot[st.ship] = st
        if len(slot) == len(self.ships):
            for old in [s for s in self.pending if s <= st.step]:
                del self.pending[old]
            cmds, guid = self.core.answer([slot[sid] for sid in self.core.ids])
            for c in cmds:  # commands first: they are on the plant's critical path, telemetry is not
                self._put(self.cmd_pubs[c.ship], self.keys.cmd(c.ship), m.encode(c))
            for g in guid:
                self._put(self.guid_pubs[g.ship], self.keys.guidance(g.ship), m.encode(g))
        return True

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self.ended.is_set():
            return
        with self.lock:
            try:
                if not self.handle(sample):
                    self.ended.set()
            except m.NonFiniteError as exc:  # the law blew up: say so as the plant does, send nothing
                print(f"error: the simulation diverged ({exc}); no non-finite number is ever sent", flush=True)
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
        while not self.ended.wait(0.5):
            pass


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
    with node_session(a.connect, a.node_mode) as s:
        text = fetch_scenario(s, m.Keys(a.run).scenario)
        node = VesselNode(s, text, a.run, ships, a.recorder_wait)
        print(f"vessel {ships}: subscribed to {node.subscribed}", flush=True)
        try:
            node.run()
        finally:
            print("COUNTS " + json.dumps({"node": f"vessel-{a.ship}", "published": node.counts, "bad": node.bad}),
                  flush=True)
    return node.failed
