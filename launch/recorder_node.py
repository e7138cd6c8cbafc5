"""The recorder node: every sample under fleet/<run>/** into run.mcap, bytes as received.

Log time is simulation time (the newest the recorder has seen, see mcap_io.LOG_TIME_EPOCH_NS), publish
time the wall time the sample was received (Unix ns), for latency analysis. It finishes the
file cleanly when the run ends, on SIGINT and on SIGTERM, and counts what it got per channel.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
import traceback
from collections import deque
from pathlib import Path

import zenoh

from fleet import messages as m
from fleet import topics
from fleet.scenario import Scenario
from fleet.scenario_toml import parse_scenario
from launch import exitcodes
from launch.runinfo import run_metadata
from launch.zsession import add_node_arguments, fetch_scenario, install_signal_handlers, node_session, on_token_loss
from logging_tools.mcap_io import RunWriter
from logging_tools.outputs import OutputError

END_GRACE_S = 0.5  # after run_ended, wait this long for the last samples still in flight
LEAVE_WAIT_S = 10.0  # after run_ended, wait at most this long for the other nodes to leave (their counts)
DRAIN_IDLE_S = 0.002  # with nothing queued, look again after this long
MAX_KEYS_CACHED = 10_000  # keys whose size limit is remembered
MAX_QUEUED = 50_000  # samples received and not yet written: past this, zenoh's thread waits (no loss)


class Recorder:
    """Zenoh's thread only queues each sample with the time it came (`_on_sample`); `drain`, called
    in a loop by the node's main thread, takes everything queued at once and writes it. A writer
    behind by MAX_QUEUED samples holds zenoh's thread up, which holds the publishers up (they put with
    CongestionControl.BLOCK), as a callback that wrote each sample itself did."""

    def __init__(self, session: zenoh.Session | None, run: str, out: Path, sc: Scenario, scenario_text: str,
                 engine: str, extra_meta: dict | None = None):
        self.keys = m.Keys(run)
        self.events_key = self.keys.events
        self.last_step = sc.steps
        mode = sc.timing.mode
        self.writer = RunWriter.for_scenario(out, sc, scenario_text, run_metadata(sc, run, engine, mode, extra_meta))
        self.lock = threading.Lock()
        self.ended = threading.Event()
        self.ignored = 0
        self.oversized: dict[str, int] = {}
        self.failed = 0  # the exit code a failure gives (0: none)
        self.queue: deque[tuple[str, bytes, int]] = deque()
        self._limits: dict[str, int | None] = {}  # key -> the largest payload of its kind (None: no kind)
        # every vessel key one message per step (and a burst): a member flooding its own keys costs the
        # recorder a dictionary look-up per message, and the record of the others nothing
        self.budget = topics.KeyBudget([k for i in sc.ship_ids for k in topics.vessel_keys(self.keys.root, i)])
        # and the leader's two keys alike; its burst also holds one membership event per ship (at
        # its start, or rebuilt, it says each member's inclusion in one step)
        self.leader_budget = topics.KeyBudget(topics.leader_keys(self.keys.root) if sc.path_following else [],
                                              topics.KEY_BURST + len(sc.ship_ids))
        self.clock_key = self.keys.clock
        self.others: set[str] = set()  # the other nodes' liveliness tokens (each leaves its counts as it goes)
        self.own = self.keys.alive("recorder", 0)
        if session is not None:  # None: fed by hand (bench/bench_recording.py measures this loop)
            self.sub = session.declare_subscriber(self.keys.all, self._on_sample)
            self.token = session.liveliness().declare_token(self.own)
            self.plant_watch = on_token_loss(session, self.keys.alive("plant", 0), self._plant_gone)
            self.alive_sub = session.liveliness().declare_subscriber(f"{self.keys.root}/alive/**", self._on_alive,
                                                                     history=True)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key != self.own:
            with self.lock:
                (self.others.add if sample.kind == zenoh.SampleKind.PUT else self.others.discard)(key)

    def others_gone(self) -> bool:
        with self.lock:
            return not self.others

    def _plant_gone(self) -> None:
        print("recorder: the plant's token is gone; finishing the file", flush=True)
        self.ended.set()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        recv = time.time_ns()
        key = str(sample.key_expr)
        if key == self.clock_key:
            self.budget.step()
            self.leader_budget.step()
        elif key in self.budget.tokens and not self.budget.admit(key):
            return  # over one per step: counted (budget.dropped), never read
        elif key in self.leader_budget.tokens and not self.leader_budget.admit(key):
            return
        q = self.queue
        q.append((key, sample.payload.to_bytes(), recv))
        while len(q) > MAX_QUEUED and not self.ended.is_set():
            time.sleep(0.001)

    def drain(self) -> int:
        """Write every sample queued so far; how many there were."""
        q = self.queue
        n = len(q)
        if n:
            samples = [q.popleft() for _ in range(n)]
            try:
                self.take(samples)
            except OutputError as exc:  # a full disk: the file keeps what was written; say so in one line
                print(f"recorder: {exc}", flush=True)
                self.failed = exitcodes.OUTPUT_FAILED
                self.ended.set()
            except Exception:  # noqa: BLE001 - a recorder that cannot write must say so and stop
                traceback.print_exc()
                self.failed = exitcodes.RUN_FAILED
                self.ended.set()
        return n

    def take(self, samples: list[tuple[str, bytes, int]]) -> None:
        """Samples (key, payload, wall ns received) in the order they came, written to the file."""
        limits = self._limits
        kept, ends = [], []
        for sample in samples:
            key, data = sample[0], sample[1]
            limit = limits.get(key, 0)
            if limit == 0:
                tp = topics.classify(key, self.keys.root)
                limit = None if tp is None else m.max_payload(tp.kind)
                if len(limits) < MAX_KEYS_CACHED:  # keys a member makes up cannot grow it for ever
                    limits[key] = limit
            if limit is not None and len(data) > limit:
                # no node would take it either; kept out of the file, counted in its metadata
                self.oversized[key] = self.oversized.get(key, 0) + 1
                continue
            kept.append(sample)
            if key == self.events_key:
                ends.append(data)
        with self.lock:
            if self.writer.closed:
                return
            self.ignored += self.writer.write_many(kept)
        for data in ends:
            try:
                ev = m.decode("events", data)
            except m.BadMessage:
                continue  # recorded as it came; the report counts what does not decode
            # the plant ends a run after its last step: an earlier end is not the plant's, and ignored
            if ev.kind == "run_ended" and ev.step is not None and ev.step >= self.last_step:
                self.ended.set()

    def close(self) -> dict[str, int]:
        with self.lock:
            counts = dict(self.writer.counts)
            if not self.writer.closed:
                try:
                    over = self.budget.dropped + self.leader_budget.dropped
                    self.writer.add_metadata("recorder", {"counts": json.dumps(counts), "ignored": str(self.ignored),
                                                            "over_budget": str(over),
                                                            "oversized": json.dumps(self.oversized)})
                    self.writer.close()
                except OutputError as exc:
                    print(f"recorder: {exc}", flush=True)
                    self.failed = exitcodes.OUTPUT_FAILED
        return counts


def add_arguments(ap: argparse.ArgumentParser) -> None:
    add_node_arguments(ap)
    ap.add_argument("--out", required=True, help="MCAP file to write")
    ap.add_argument("--engine", default="distributed", help="engine name written to the metadata (default distributed)")


def run_from_args(a: argparse.Namespace) -> int:
    install_signal_handlers()
    with node_session(a.connect, a.node_mode, auth=a) as s:
        text = fetch_scenario(s, m.Keys(a.run).scenario)
        sc = parse_scenario(text, m.Keys(a.run).scenario)
        try:
            rec = Recorder(s, a.run, Path(a.out), sc, text, a.engine, {"zenoh_mode": a.node_mode})
        except OutputError as exc:
            print(f"recorder: {exc}", flush=True)
            return exitcodes.OUTPUT_FAILED
        print(f"recorder: writing {a.out}", flush=True)
        try:
            while not rec.ended.is_set():
                if not rec.drain():
                    rec.ended.wait(DRAIN_IDLE_S)
            # every other node says its counts as it leaves: record until they all left (or a while)
            until = time.monotonic() + LEAVE_WAIT_S
            while not rec.others_gone() and time.monotonic() < until:
                if not rec.drain():
                    time.sleep(DRAIN_IDLE_S)
            end = time.monotonic() + END_GRACE_S
            while time.monotonic() < end:
                if not rec.drain():
                    time.sleep(DRAIN_IDLE_S)
        finally:
            rec.sub.undeclare()
            rec.drain()
            rec.close()  # its counts go into the file's metadata
    return rec.failed
