"""Runs as MCAP: one channel per key expression, its topic the key relative to the run's root
(`ship/1/state`; the run is named in the metadata), JSON messages with their JSON Schema, log time
the simulation time, publish time the wall time received; and the derived Foxglove channels
(logging_tools.foxglove).

`RunWriter` is used by the in-process engine and by the recorder node; `read_run` turns a file back
into typed messages and numpy arrays for the report, the replay and the tests. A file without a
footer (a recorder killed with SIGKILL) is read record by record, all complete chunks kept; in a
file with its summary a damaged chunk costs that chunk alone, and the reading says what it lost.
"""

from __future__ import annotations

import heapq
import json
import math
import os
import sys
import time
from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import msgspec
import numpy as np
from mcap.records import Attachment, Channel, Metadata, Schema
from mcap.writer import CompressionType, Writer

from fleet import messages as m
from fleet import topics
from fleet.files import open_regular
from fleet.plugins import MAX_TELEMETRY, telemetry_name_ok
from logging_tools import foxglove as fox
from logging_tools.mcap_reader import MAGIC, Damage, RawMessage, Reading, bulk
from logging_tools.mcap_reader import read as read_bytes
from logging_tools.mcap_writer import ChunkedWriter
from logging_tools.outputs import OutputError, Recording, atomic_path, cause, never

if TYPE_CHECKING:
    from fleet.scenario import Scenario

SCENARIO_ATTACHMENT = "scenario.toml"
# zstd level 1, not the library's 3: on fleetsim's small, repetitive JSON chunks the lower level is
# faster and compresses better, not worse (bench/ measures both side by side)
ZSTD_LEVEL = 1
# A message's log time is LOG_TIME_EPOCH_NS plus the run's simulation time when it was written. The epoch
# is 0 and not the run's start: a lockstep run then has the same log times every time it is run, and
# a viewer's clock (Foxglove's "seconds" format, `mcap info`) reads simulation seconds directly. The
# wall time a message was received is its publish time; the run's wall-clock start is in its metadata.
LOG_TIME_EPOCH_NS = 0


def topic_of_key(key: str, root: str) -> str | None:
    """The file's topic for a key of the run: 'fleet/<run>/ship/1/state' -> 'ship/1/state', so one
    viewer layout serves every run. None for a key outside the run."""
    prefix = root + "/"
    return key[len(prefix):] if key.startswith(prefix) and len(key) > len(prefix) else None


def key_of_topic(topic: str, root: str) -> str:
    """The key a file's topic was recorded from. Files written before topics were relative hold the
    key itself ('fleet/<run>/...'); the derived Foxglove channels keep their topic."""
    if topic.startswith("fleet/") or topic.startswith(fox.TOPIC_PREFIX):
        return topic
    return f"{root}/{topic}"


class _SimTime(msgspec.Struct):
    """The simulation time a fleet message carries (other fields are skipped while decoding)."""

    t: float | None = None


class _StatePose(msgspec.Struct):
    """The fields of a ship state a pose needs (other fields are skipped while decoding)."""

    step: int
    t: float
    eta: tuple[float, float, float]


class _StepOf(msgspec.Struct):
    """The step a guidance message is of (other fields are skipped while decoding)."""

    step: int


_time_decoder = msgspec.json.Decoder(_SimTime)
_pose_decoder = msgspec.json.Decoder(_StatePose)
_step_decoder = msgspec.json.Decoder(_StepOf)
_DECODE_ERRORS = (msgspec.DecodeError, msgspec.ValidationError, RecursionError)
T_SLACK_S = 1.0  # a message's t beyond the scenario's duration by more than this is not believed
REORDER_S = 0.5  # samples are held this long in simulation time to be written in order (see RunWriter.write)
MAX_HELD = 200_000  # samples held at most (a clock that stops moving cannot grow the buffer forever)
FEW = 8  # messages to write at once below which they go one by one
GUIDANCE_EVERY_KEY = "guidance_every"  # the file's metadata: guidance telemetry written at steps k % K == 0


def scene_of(sc: Scenario) -> Callable[[int], bytes]:
    """The run's foxglove.SceneUpdate at a simulation time: the path the leader covers (with room behind
    the slots' along-track offsets) and each ship's hull."""
    from fleet.metrics import leader_track
    from logging_tools.style import HULL, colour, hull_outline, names_models, ship_label

    w1 = leader_track(sc, sc.steps + 1)
    back = 10.0 + max(abs(s.slot[0]) for s in sc.ships)
    jp = sc.build_path().jet(np.linspace(float(w1.min()) - back, float(w1.max()) + 5.0, 1000))
    path = np.column_stack([jp.x, jp.y])
    colours = [colour(i) for i in range(len(sc.ship_ids))]
    models = [s.model for s in sc.ships]
    if not names_models(models):
        return lambda t_ns: fox.scene_message(t_ns, path, HULL, sc.ship_ids, colours)
    hulls = [hull_outline(mo) for mo in models]  # each hull to scale, its model named
    labels = [f"ship {ship_label(sid, mo, True)}" for sid, mo in zip(sc.ship_ids, models, strict=True)]
    return lambda t_ns: fox.scene_message(t_ns, path, hulls, sc.ship_ids, colours, labels)


class _Layout(NamedTuple):
    """How a step's list of keys is written (RunWriter.write_step), worked out once and reused while
    the next steps send the same keys in the same order."""

    keys: list[str]
    taken: list[int]  # positions of the keys of the run (the others are not written)
    channels: np.ndarray  # the channel of each taken position
    unique: bool  # no channel twice
    states: list[tuple[int, int]]  # (index into taken, ship) of each ship state
    guidance: np.ndarray  # bool per taken position: a guidance channel
    no_guidance: np.ndarray  # indexes into taken of the other positions


class RunWriter:
    """Writes a run's traffic to MCAP with zstd chunks. Topics are the keys relative to the run's root
    (the run name is in the metadata); log time is simulation time (see LOG_TIME_EPOCH_NS), publish
    time the wall time the caller gives.

    Samples come one at a time (`write`: the recorder node, any order) or a step at a time
    (`write_step`: the in-process engine; `StepSink` makes one out of the per-message calls). Both
    write the same bytes. With `guidance_every` K > 1 the guidance telemetry is written only for
    the steps k with k % K == 0 (the choice is in the file's metadata); states, commands and the rest
    at every step.

    The file must not exist yet. A failed write (a full disk) raises OutputError once and closes the
    writer (`closed`, `failure`): the file keeps every chunk completed before it."""

    def __init__(self, path: str | Path, scenario_text: str, metadata: dict[str, str],
                 chunk_size: int = 262144, foxglove_every: int = 10,
                 scene: Callable[[int], bytes] | None = None, guidance_every: int = 1, background: bool = False):
        self.path = Path(path)
        self.root = m.Keys(str(metadata["run"])).root
        duration = float(metadata.get("duration", "inf"))
        self._t_max_ns = int((duration + T_SLACK_S) * 1e9) if math.isfinite(duration) else 2 ** 62
        self._f = Recording(self.path)
        self._w = ChunkedWriter(self._f, chunk_size=chunk_size, zstd_level=ZSTD_LEVEL, background=background,
                                fail=self._f.fail)
        self._w.start(profile="", library=f"fleetsim {metadata.get('fleetsim', '')}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}  # key (or Foxglove topic) -> channel id
        # per channel id: messages written (the next sequence), samples taken, samples kept (written or held)
        # per channel id: messages written (the next sequence); samples taken and kept (written or held),
        # counted on arrays by the batch calls and in lists by `write`
        self._seq = np.zeros(64, np.int64)
        self._taken = np.zeros(64, np.int64)
        self._kept = np.zeros(64, np.int64)
        self._taken_one: list[int] = [0] * 64
        self._kept_one: list[int] = [0] * 64
        self._keys: dict[str, int] = {}  # contract key -> channel, in the order first taken
        self._state_ship: dict[int, int] = {}  # state channel -> its ship (for the Foxglove poses)
        self._guidance: set[int] = set()  # guidance channels
        self.foxglove_every = foxglove_every  # Foxglove poses every this many steps (0: none)
        self.guidance_every = guidance_every
        self._scene = scene
        self._next_scene_ns = 0
        self._newest_ns = 0  # the newest simulation time seen
        self._written_ns = 0  # the simulation time of the last message written; log times never go back
        self._reorder_ns = int(REORDER_S * 1e9)
        self._held: list[tuple] = []  # heap of (sim ns, arrival, channel, data, publish ns, state or None)
        self._arrivals = 0
        self._layout: _Layout | None = None
        # messages to write at the next _flush: channel, data, log time, publish time
        self._p_channel: list[int] = []
        self._p_data: list[bytes] = []
        self._p_log: list[int] = []
        self._p_publish: list[int] = []
        self._fox: dict[int, tuple[int, int]] = {}  # ship -> (pose channel, frame channel)
        self._w.add_attachment(0, 0, SCENARIO_ATTACHMENT, "application/toml", scenario_text.encode())
        meta = {k: str(v) for k, v in metadata.items()}
        meta.update({"topics": f"relative to {self.root}/", "log_time": "simulation time in ns since "
                     "log_time_epoch_ns", "log_time_epoch_ns": str(LOG_TIME_EPOCH_NS),
                     "publish_time": "wall time in Unix ns when the message was received (recorder) or made "
                     "(in-process engine)", "started_wall_ns": str(time.time_ns()),
                     GUIDANCE_EVERY_KEY: str(guidance_every)})
        self._w.add_metadata("fleetsim", meta)
        self._closed = False

    @property
    def closed(self) -> bool:
        """Closed by `close`, or by a write that failed (nothing more is written then)."""
        return self._closed or self._f.closed

    @property
    def failure(self) -> OutputError | None:
        return self._f.failure

    def _schema(self, kind: str) -> int:
        if kind not in self._schemas:
            if kind.startswith("foxglove."):
                sch, name = fox.schema(kind), kind
            else:
                sch, name = m.json_schema(kind), f"fleetsim.{m.MESSAGE_TYPES[kind].__name__}"
            self._schemas[kind] = self._w.register_schema(name, "jsonschema", json.dumps(sch).encode())
        return self._schemas[kind]

    @classmethod
    def for_scenario(cls, path: str | Path, sc: Scenario, scenario_text: str, metadata: dict[str, str],
                     background: bool = False) -> RunWriter:
        """A writer with the scenario's recording options (chunk size, Foxglove pose rate, guidance
        every K steps) and its scene."""
        r = sc.recording
        every = 0 if r.foxglove_hz <= 0 else max(1, int(round(1.0 / (r.foxglove_hz * sc.timing.dt))))
        return cls(path, scenario_text, metadata, r.chunk_size, every, scene_of(sc) if every else None,
                   r.guidance_every, background)

    def _channel(self, name: str, topic: str, kind: str) -> int:
        ch = self._channels.get(name)
        if ch is None:
            ch = self._w.register_channel(topic, "json", self._schema(kind))
            self._channels[name] = ch
            if ch >= len(self._seq):
                n = len(self._seq)
                for counts in (self._taken_one, self._kept_one):
                    counts.extend([0] * n)
                grow = np.zeros(n, np.int64)
                self._seq, self._taken, self._kept = (np.concatenate([a, grow])
                                                      for a in (self._seq, self._taken, self._kept))
        return ch

    def _key_channel(self, key: str) -> int | None:
        """The channel of a contract key, made when first taken; None for a key of no known kind or
        outside the run."""
        ch = self._keys.get(key)
        if ch is None:
            tp, topic = topics.classify(key, self.root), topic_of_key(key, self.root)
            if tp is None or topic is None:
                return None
            ch = self._keys[key] = self._channel(key, topic, tp.kind)
            if tp.kind == "state" and tp.ship is not None:
                self._state_ship[ch] = tp.ship
            elif tp.kind == "guidance":
                self._guidance.add(ch)
        return ch

    def _refused(self, key: str) -> bool:
        """A key `write` takes nothing of: no known kind on its exact pattern, or outside the run."""
        return topics.classify(key, self.root) is None or topic_of_key(key, self.root) is None

    def _add(self, ch: int, data: bytes, log_ns: int, publish_ns: int) -> None:
        """A message to write at the next `_flush` (which every public call ends with)."""
        self._p_channel.append(ch)
        self._p_data.append(data)
        self._p_log.append(log_ns)
        self._p_publish.append(publish_ns)

    def _flush(self) -> None:
        """The messages `_add` collected, in one call to the chunked writer."""
        chs = self._p_channel
        if len(chs) > FEW:
            self._w.add_messages(chs, self._sequences(chs), self._p_log, self._p_publish, self._p_data)
        elif chs:  # one sample and the poses it brought: numpy's per-call cost would outweigh it
            seq, add = self._seq, self._w.add_message
            for ch, data, log_ns, pub in zip(chs, self._p_data, self._p_log, self._p_publish, strict=True):
                n = int(seq[ch])
                seq[ch] = n + 1
                add(ch, log_ns, data, pub, n)
        else:
            return
        for pending in (chs, self._p_data, self._p_log, self._p_publish):
            pending.clear()

    def records_guidance(self, step: int) -> bool:
        """Whether guidance telemetry of this step is written (guidance_every): an engine that asks
        need not encode what would not be kept."""
        return step % self.guidance_every == 0

    def _thinned(self, step: int | None) -> bool:
        """True for guidance of a step not recorded (guidance_every > 1); a step not known is recorded."""
        return step is not None and step % self.guidance_every != 0

    def write(self, key: str, data: bytes, publish_time_ns: int, sim_time_ns: int | None = None) -> bool:
        """Take one sample as received; it is written at its simulation time: `sim_time_ns` if given
        (the in-process engine, whose messages come in simulation-time order), else the message's own
        `t`, else the newest simulation time seen. Samples from many publishers arrive a little out of
        order, so they are held for REORDER_S of simulation time and written in order; one later than
        that, or older than what was written, is written at the time of the last one written. Returns
        False (and takes nothing) for a key of no known kind or outside the run."""
        ch = self._key_channel(key)
        if ch is None:
            return False
        self._taken_one[ch] += 1
        if self._take(ch, data, publish_time_ns, sim_time_ns):
            self._kept_one[ch] += 1
        self._flush()
        return True

    def write_many(self, samples: Iterable[tuple[str, bytes, int]]) -> int:
        """`write(key, data, publish_time_ns)` for each (key, data, publish_time_ns) in turn, the same
        bytes, in one call (the recorder node's blocks of samples). Returns how many were not taken.
        The loop is `_take` written out for samples without a simulation time: the recorder's hottest."""
        taken, kept = [], []
        refused = 0
        keys, states, guidance = self._keys, self._state_ship, self._guidance
        thin = self.guidance_every > 1
        held, push = self._held, heapq.heappush
        t_max, reorder = self._t_max_ns, self._reorder_ns
        newest = self._newest_ns
        for key, data, publish_ns in samples:
            ch = keys.get(key)
            if ch is None:
                ch = self._key_channel(key)
                if ch is None:
                    refused += 1
                    continue
            taken.append(ch)
            if thin and ch in guidance and self._thinned(_guidance_step(data)):
                continue
            kept.append(ch)
            st = None
            t: float | None = None
            if ch in states:
                try:
                    st = _pose_decoder.decode(data)
                    t = st.t
                except _DECODE_ERRORS:  # written as received
                    pass
            if st is None:
                try:
                    t = _time_decoder.decode(data).t
                except _DECODE_ERRORS:  # written as received
                    t = None
            sim = round(t * 1e9) if t is not None and 0.0 <= t < 1e10 else -1  # not NaN, not absurd
            if not 0 <= sim <= t_max:
                sim = newest
            if sim > newest:
                newest = sim
            self._arrivals += 1
            push(held, (sim, self._arrivals, ch, data, publish_ns, st))
            if held[0][0] <= newest - reorder or len(held) > MAX_HELD:
                self._newest_ns = newest
                self._release(newest - reorder)
        self._newest_ns = newest
        np.add.at(self._taken, taken, 1)
        np.add.at(self._kept, kept, 1)
        self._flush()
        return refused

    def _take(self, ch: int, data: bytes, publish_time_ns: int, sim_time_ns: int | None) -> bool:
        """One sample of a channel of the run (see `write`): held or written; False for guidance of a
        step not recorded (guidance_every)."""
        if self.guidance_every > 1 and ch in self._guidance and self._thinned(_guidance_step(data)):
            return False
        st = None
        t: float | None = None
        if ch in self._state_ship:
            try:
                st = _pose_decoder.decode(data)
                t = st.t
            except _DECODE_ERRORS:  # written as received
                pass
        if sim_time_ns is not None:
            self._newest_ns = max(self._newest_ns, sim_time_ns)
            self._emit(ch, data, sim_time_ns, publish_time_ns, st)  # in order already: nothing to hold
            return True
        if st is None:
            try:
                t = _time_decoder.decode(data).t
            except _DECODE_ERRORS:  # written as received
                t = None
        sim = int(round(t * 1e9)) if t is not None and 0.0 <= t < 1e10 else -1  # not NaN, not absurd
        if not 0 <= sim <= self._t_max_ns:
            sim = self._newest_ns
        if sim > self._newest_ns:
            self._newest_ns = sim
        self._arrivals += 1
        held = self._held
        heapq.heappush(held, (sim, self._arrivals, ch, data, publish_time_ns, st))
        if held[0][0] <= self._newest_ns - self._reorder_ns or len(held) > MAX_HELD:
            self._release(self._newest_ns - self._reorder_ns)
        return True

    def write_step(self, sim_time_ns: int, publish_time_ns: int, keys: list[str], datas: list[bytes],
                   step: int | None = None) -> None:
        """Take a step's samples at once, all of simulation time `sim_time_ns`, in order: the bytes
        `write(key, data, publish_time_ns, sim_time_ns)` writes for each in turn, in one Python call
        for the lot. `step`: the step every message of the batch is of (the in-process engine
        knows it); None decodes it from each state and guidance message, as `write` does."""
        lay = self._layout
        if lay is None or keys != lay.keys:
            if not all(k in self._keys or self._refused(k) for k in keys):
                lay = None  # a channel to make: its record goes where `write` puts it
            else:
                lay = self._layout = self._make_layout(keys)
        if lay is None or (self.foxglove_every > 0 and (step is None or step % self.foxglove_every == 0)
                           and not all(ship in self._fox for _, ship in lay.states)):
            for key, data in zip(keys, datas, strict=True):
                self.write(key, data, publish_time_ns, sim_time_ns)
            return
        taken = lay.taken
        if len(taken) != len(keys):
            datas = [datas[i] for i in taken]
        chs = lay.channels
        if lay.unique:
            self._taken[chs] += 1
        else:
            np.add.at(self._taken, chs, 1)
        if self.guidance_every > 1 and lay.guidance.any():
            if step is not None:
                keep = lay.no_guidance if self._thinned(step) else None
            else:  # each guidance message by its own step
                due = [not (g and self._thinned(_guidance_step(d))) for g, d in zip(lay.guidance, datas, strict=True)]
                keep = None if all(due) else np.flatnonzero(due)
            if keep is not None:
                datas, chs = [datas[i] for i in keep], chs[keep]
                lay = lay._replace(states=[(int(np.searchsorted(keep, i)), ship) for i, ship in lay.states])
        if lay.unique:
            self._kept[chs] += 1
        else:
            np.add.at(self._kept, chs, 1)
        if not len(chs):
            return
        sim_ns = max(sim_time_ns, self._written_ns)  # log times never go back
        self._newest_ns = max(self._newest_ns, sim_time_ns)
        self._written_ns = sim_ns
        log_ns = LOG_TIME_EPOCH_NS + sim_ns
        if self._scene is not None and sim_ns >= self._next_scene_ns:
            self._add_scene(sim_ns, log_ns, publish_time_ns)
            self._flush()
        channels: list[int] | np.ndarray = chs
        if self.foxglove_every > 0 and lay.states:
            channels, datas = self._with_poses(lay.states, chs, datas, step, log_ns)
        channels = np.asarray(channels, np.int64)
        self._w.add_messages(channels, self._sequences(channels), log_ns, publish_time_ns, datas)

    def _make_layout(self, keys: list[str]) -> _Layout:
        taken, channels = [], []
        for i, key in enumerate(keys):
            ch = self._keys.get(key)
            if ch is not None:
                taken.append(i)
                channels.append(ch)
        chs = np.array(channels, np.int64)
        states = [(i, self._state_ship[c]) for i, c in enumerate(channels) if c in self._state_ship]
        guidance = np.array([c in self._guidance for c in channels], bool)
        return _Layout(list(keys), taken, chs, len(set(channels)) == len(channels), states, guidance,
                       np.flatnonzero(~guidance))

    def _sequences(self, chs: list[int] | np.ndarray) -> np.ndarray:
        """Each message's sequence on its channel, in order (a channel may come more than once)."""
        chs = np.asarray(chs, np.int64)
        seq = self._seq
        out = seq[chs]
        order = np.argsort(chs, kind="stable")
        ordered = chs[order]
        again = ordered[1:] == ordered[:-1]
        if again.any():  # the n-th message of a channel in the batch: n more
            first = np.flatnonzero(np.concatenate(([True], ~again)))
            out[order] += np.arange(len(chs)) - np.repeat(first, np.diff(np.append(first, len(chs))))
            seq += np.bincount(chs, minlength=len(seq))
        else:
            seq[chs] += 1
        return out

    def _with_poses(self, states: list[tuple[int, int]], chs: np.ndarray, datas: list[bytes], step: int | None,
                    log_ns: int) -> tuple[list[int] | np.ndarray, list[bytes]]:
        """The batch with each state followed by its ship's Foxglove pose and frame, where the state's
        step is one of the poses' (every `foxglove_every`); as `write` places them."""
        every = self.foxglove_every
        if step is not None and step % every != 0:
            return chs, datas
        poses = []  # (index, ship, state)
        for i, ship in states:
            try:
                st = _pose_decoder.decode(datas[i])
            except _DECODE_ERRORS:
                continue
            if st.step % every == 0:
                poses.append((i, ship, st))
        if not poses:
            return chs, datas
        t_ns = [int(round(st.t * 1e9)) if 0.0 <= st.t < 1e10 else log_ns - LOG_TIME_EPOCH_NS for _, _, st in poses]
        made = fox.pose_and_frame_messages([ship for _, ship, _ in poses], t_ns, [st.eta for _, _, st in poses])
        out_ch: list[int] = chs.tolist()
        out_data = list(datas)
        for (i, ship, _), (pose, frame) in sorted(zip(poses, made, strict=True), key=lambda x: -x[0][0]):
            pose_ch, frame_ch = self._fox_channels(ship)
            out_ch[i + 1:i + 1] = (pose_ch, frame_ch)
            out_data[i + 1:i + 1] = (pose, frame)
        return out_ch, out_data

    def _fox_channels(self, ship: int) -> tuple[int, int]:
        chans = self._fox.get(ship)
        if chans is None:
            topic = fox.pose_topic(ship)
            pose = self._channel(topic, topic, fox.POSE)
            chans = self._fox[ship] = (pose, self._channel(fox.TF_TOPIC, fox.TF_TOPIC, fox.FRAME_TRANSFORM))
        return chans

    def _release(self, upto_ns: int) -> None:
        """Write every held sample of simulation time <= upto_ns (all of them past MAX_HELD), as
        `_emit` does one by one (written out here: the recorder's hottest loop)."""
        held, pop = self._held, heapq.heappop
        add_ch, add_data, add_log, add_pub = (self._p_channel.append, self._p_data.append, self._p_log.append,
                                              self._p_publish.append)
        every = self.foxglove_every
        written = self._written_ns
        while held and (held[0][0] <= upto_ns or len(held) > MAX_HELD):
            sim, _, ch, data, pub, st = pop(held)
            if sim < written:
                sim = written  # log times never go back
            written = sim
            log_ns = LOG_TIME_EPOCH_NS + sim
            if self._scene is not None and sim >= self._next_scene_ns:
                self._add_scene(sim, log_ns, pub)
            add_ch(ch)
            add_data(data)
            add_log(log_ns)
            add_pub(pub)
            if st is not None and every > 0 and st.step % every == 0:
                self._foxglove(self._state_ship[ch], st, log_ns, pub)
        self._written_ns = written

    def _add_scene(self, sim_ns: int, log_ns: int, publish_ns: int) -> None:
        self._next_scene_ns = sim_ns + int(fox.SCENE_EVERY_S * 1e9)
        self._add(self._channel(fox.SCENE_TOPIC, fox.SCENE_TOPIC, fox.SCENE_UPDATE), self._scene(sim_ns), log_ns,
                  publish_ns)

    def _emit(self, ch: int, data: bytes, sim_ns: int, publish_ns: int, st: _StatePose | None) -> None:
        sim_ns = max(sim_ns, self._written_ns)  # log times never go back
        self._written_ns = sim_ns
        log_ns = LOG_TIME_EPOCH_NS + sim_ns
        if self._scene is not None and sim_ns >= self._next_scene_ns:
            self._add_scene(sim_ns, log_ns, publish_ns)
        self._add(ch, data, log_ns, publish_ns)
        if st is not None and self.foxglove_every > 0 and st.step % self.foxglove_every == 0:
            self._foxglove(self._state_ship[ch], st, log_ns, publish_ns)

    def _foxglove(self, ship: int, st: _StatePose, log_ns: int, publish_ns: int) -> None:
        """The ship's pose and frame for Foxglove, stamped with the state's own time."""
        t_ns = int(round(st.t * 1e9)) if 0.0 <= st.t < 1e10 else log_ns - LOG_TIME_EPOCH_NS
        ((pose, frame),) = fox.pose_and_frame_messages([ship], [t_ns], [st.eta])
        pose_ch, frame_ch = self._fox_channels(ship)
        self._add(pose_ch, pose, log_ns, publish_ns)
        self._add(frame_ch, frame, log_ns, publish_ns)

    @property
    def counts(self) -> dict[str, int]:
        """Samples taken per contract key (held ones included: all are written by `close`; guidance
        not recorded under guidance_every included)."""
        return {k: int(self._taken[c]) + self._taken_one[c] for k, c in self._keys.items()}

    @property
    def topic_counts(self) -> dict[str, int]:
        """What `read_run` counts once the file is closed: messages per key, and per topic for the
        derived Foxglove channels (those written so far)."""
        fox_counts = {k: int(self._seq[c]) for k, c in self._channels.items() if k.startswith(fox.TOPIC_PREFIX)}
        return {**{k: int(self._kept[c]) + self._kept_one[c] for k, c in self._keys.items()}, **fox_counts}

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        self._flush()
        self._w.add_metadata(name, {k: str(v) for k, v in values.items()})

    def cut(self) -> None:
        """Stop as a killed recorder does: the chunks completed so far stay, the samples held and the
        open chunk are lost, no summary, no footer (read back as a cut file, `recovered`)."""
        if not self.closed:
            self._closed = True
            try:
                self._w.close_chunks()  # completed, if still compressing
            finally:
                self._f.close()

    def close(self) -> None:
        """The last chunk, the summary and the footer. Raises OutputError if they cannot be written
        (the file then ends after its last complete chunk); once the writer has failed, does nothing."""
        if not self.closed:
            self._closed = True
            try:
                self._release(2 ** 63)
                self._flush()
                self._w.finish()
            finally:
                self._f.close()
                self._w.close_chunks(write=False)  # the thread, if the file failed first


def _guidance_step(data: bytes) -> int | None:
    try:
        return _step_decoder.decode(data).step
    except _DECODE_ERRORS:  # written as received
        return None


class StepSink:
    """The in-process engine's per-message sink `(key, payload, simulation ns)` made into one
    `RunWriter.write_step` call per step: messages are collected while their time stays the same and
    written when it moves on, and at `flush` (call it before closing the writer). `dt`: the run's step,
    from which each batch's step is known; `publish`: the publish time of a batch (default: its
    simulation time; `time.time_ns` for the wall time it was handed over)."""

    def __init__(self, writer: RunWriter, dt: float, publish: Callable[[int], int] | None = None):
        self.writer = writer
        self._dt_ns = dt * 1e9
        self._publish = publish
        self._ns: int | None = None
        self._keys: list[str] = []
        self._datas: list[bytes] = []

    def __call__(self, key: str, data: bytes, ns: int) -> None:
        if ns != self._ns:
            self.flush()
            self._ns = ns
        self._keys.append(key)
        self._datas.append(data)

    def extend(self, keys: list[str], datas: list[bytes], ns: int) -> None:
        """Many messages of one simulation time: the same as a call for each in turn."""
        if ns != self._ns:
            self.flush()
            self._ns = ns
        self._keys.extend(keys)
        self._datas.extend(datas)

    def records_guidance(self, step: int) -> bool:
        """Whether the writer keeps the guidance telemetry of this step (`RunWriter.records_guidance`):
        the engine need not make the rest (they are not counted as taken then)."""
        return self.writer.records_guidance(step)

    def flush(self) -> None:
        if self._keys and self._ns is not None:
            ns = self._ns
            keys, datas = self._keys, self._datas
            self._keys, self._datas = [], []
            self.writer.write_step(ns, ns if self._publish is None else self._publish(ns), keys, datas,
                                   int(round(ns / self._dt_ns)))


class RunReadError(Exception):
    """A file that is not a readable fleetsim run (not MCAP, empty, no fleet channels)."""


@dataclass
class ShipSeries:
    """One ship's recorded series as arrays (rows in step order)."""

    ship: int
    state_step: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    state_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    eta: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    nu: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    cmd_step: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    cmd_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tau: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    guidance: dict[str, np.ndarray] = field(default_factory=dict)
    # per state row, the tau the plant held over the step that led to it (None: a file whose states
    # lack the field, recorded before it existed)
    tau_applied: np.ndarray | None = None
    # per state row, with a [sea]: the sea's force on the ship as the law's model sees it (earth-fixed
    # X, Y, N: what b_hat estimates) and the water's velocity (north, east); None without a sea
    b_env: np.ndarray | None = None
    current: np.ndarray | None = None


@dataclass
class RunData:
    path: Path
    scenario_text: str
    metadata: dict[str, dict[str, str]]
    ships: dict[int, ShipSeries]
    events: list[m.Event]
    stats: list[m.StepStats]
    clock_steps: int
    counts: dict[str, int]  # messages per topic
    undecodable: dict[str, int]  # messages per topic that did not decode
    recovered: bool = False  # True if the file had no footer and was read record by record
    topics: list[str] = field(default_factory=list)
    damage: list[Damage] = field(default_factory=list)  # unreadable chunks/records of a file with a footer
    messages_lost: int | None = 0  # messages written but not read (None: not known)
    read_note: str = ""  # why a file with a footer was read without its summary
    leader: list[m.Leader] = field(default_factory=list)  # the formation leader's broadcasts, by step (path following)
    misplaced: dict[str, int] = field(default_factory=dict)  # per key: messages whose content does not fit it

    @cached_property
    def scenario(self) -> Scenario:
        from fleet.scenario_toml import parse_scenario

        return parse_scenario(self.scenario_text, f"{self.path}:{SCENARIO_ATTACHMENT}")

    @cached_property
    def guidance_every(self) -> int:
        """Guidance telemetry was recorded for the steps k with k % guidance_every == 0: as the file's
        metadata says, else (older files, the engine's own run data) as its scenario says."""
        text = self.metadata.get("fleetsim", {}).get(GUIDANCE_EVERY_KEY, "")
        if text.isdigit() and int(text) >= 1:
            return int(text)
        return self.scenario.recording.guidance_every


def read_file(path: str | Path) -> Reading:
    """All records of a file in order (messages as RawMessage tuples, see mcap_reader), by its
    summary's chunk index when it has one that holds; what was cut or damaged, and how it was read.
    Raises RunReadError, one line naming the file, for a file that cannot be read or is no MCAP."""
    path = Path(path)
    try:
        with open_regular(path) as f:
            size = os.fstat(f.fileno()).st_size
            if size > MAX_RUN_BYTES:
                raise RunReadError(f"{path}: {size:,} bytes; a run file is read whole, at most {MAX_RUN_BYTES:,} "
                                   f"bytes (set ${MAX_RUN_BYTES_ENV} to read a larger one)")
            data = f.read(size)  # what it holds now: a file still growing is read as far as it was
    except OSError as exc:
        raise RunReadError(f"{path}: cannot read: {cause(exc)}") from None
    if len(data) == 0:
        raise RunReadError(f"{path}: empty file, not an MCAP run")
    if data[:8] != MAGIC:
        raise RunReadError(f"{path}: not an MCAP file (bad magic bytes)")
    return read_bytes(data)


MAX_RUN_BYTES_ENV = "FLEET_MAX_RUN_BYTES"
# a run file is read whole into memory: 8 GiB by default, the most a reader should ask of a host
MAX_RUN_BYTES = int(os.environ.get(MAX_RUN_BYTES_ENV, 8 << 30))


def iter_records(path: Path) -> tuple[list, bool]:
    """All records of a file in order, and whether every record written was read (see read_file)."""
    r = read_file(path)
    return r.records, r.complete


def damage_line(path: str | Path, r: Reading | RunData) -> str:
    """One line on what a damaged file lost and where, or "" if nothing was lost."""
    damage = r.damage
    if not damage:
        return ""
    lost = r.messages_lost
    chunks = [d for d in damage if d.what == "chunk"]
    where = ", ".join(f"{d.what} at byte {d.offset} ({d.length} bytes: {d.reason})" for d in damage[:3])
    more = f" and {len(damage) - 3} more" if len(damage) > 3 else ""
    lost_text = "an unknown number of" if lost is None else f"{lost}"
    others = len(damage) - len(chunks)
    stretches = f" and {others} unreadable stretch(es) of other records" if others else ""
    return (f"{path} is damaged: {lost_text} messages lost in {len(chunks)} unreadable chunk(s){stretches}: "
            f"{where}{more}; everything else was read")


def read_run(path: str | Path, quiet: bool = False, kinds: Collection[str] | None = None) -> RunData:
    """A recorded run as arrays. With `kinds` (channel kinds such as 'state', 'events'), only those
    channels are decoded; the others are still counted."""
    with bulk():  # a million records and their decoded messages: no collector passes over them
        return _read_run(Path(path), quiet, kinds)


BIG_FILE = 50_000_000  # bytes: reading a file this large takes seconds, so say so first


def _read_run(path: Path, quiet: bool, kinds: Collection[str] | None) -> RunData:
    try:
        size = path.stat().st_size
    except OSError:
        size = 0  # read_file says why it cannot be read
    if not quiet and size >= BIG_FILE:
        print(f"reading {path} ({size / 1e6:.0f} MB)...", file=sys.stderr, flush=True)
    reading = read_file(path)
    records, complete = reading.records, not reading.cut
    channels: dict[int, Channel] = {}
    by_channel: dict[int, list[bytes]] = {}  # message payloads per channel id, in file order
    scenario_text = ""
    metadata: dict[str, dict[str, str]] = {}
    for rec in records:
        if type(rec) is RawMessage:  # most records: checked first
            ch = by_channel.get(rec[0])
            if ch is None:
                ch = by_channel[rec[0]] = []
            ch.append(rec[4])
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Attachment) and rec.name == SCENARIO_ATTACHMENT:
            try:
                scenario_text = rec.data.decode()
            except UnicodeDecodeError as exc:
                raise RunReadError(f"{path}: attachment {SCENARIO_ATTACHMENT} is not UTF-8 text "
                                   f"(byte {exc.start})") from None
        elif isinstance(rec, Metadata):
            metadata[rec.name] = dict(rec.metadata)
    root = run_root(metadata, path)
    per_topic: dict[str, list[bytes]] = {}  # by key: the file's topic under the run's root
    for cid, payloads in by_channel.items():  # a message whose channel record never came has no topic
        if cid in channels:
            per_topic.setdefault(key_of_topic(channels[cid].topic, root), []).extend(payloads)
    if not complete and not channels:
        raise RunReadError(f"{path}: cut or damaged before its first channel ({len(records)} records "
                           f"readable); nothing to recover")
    if not any(is_fleet_topic(c.topic) for c in channels.values()):
        raise RunReadError(f"{path}: an MCAP file with no fleet channels (topics: "
                           f"{sorted(c.topic for c in channels.values()) or 'none'})")
    if reading.damage and not any(per_topic.get(k) for k in per_topic if is_fleet_topic(k)):
        raise RunReadError(f"{path}: damaged beyond use: {damage_line(path, reading)}; no fleet message left")
    if not scenario_text:
        lost = f" ({damage_line(path, reading)})" if reading.damage else ""
        raise RunReadError(f"{path}: no scenario attachment; not a complete fleetsim run{lost}")
    if not quiet:
        if not complete:
            n = sum(len(v) for v in per_topic.values())
            print(f"warning: {path} has no valid footer (writer killed?); recovered {n} messages "
                  f"from complete chunks", file=sys.stderr)
        if reading.damage:
            print(f"warning: {damage_line(path, reading)}", file=sys.stderr)
        if reading.note:
            print(f"warning: {path}: {reading.note}", file=sys.stderr)
    ships: dict[int, ShipSeries] = {}
    events: list[m.Event] = []
    stats: list[m.StepStats] = []
    leader: list[m.Leader] = []
    undecodable: dict[str, int] = {}
    clock_steps = 0
    ignored: dict[str, int] = {}  # messages on a key of the run's kinds that did not fit their key
    # written before the leader had its own events key: its events are on the run's (fleet.topics)
    legacy = topics.LEADER_EVENTS_META not in metadata.get("fleetsim", {})
    for topic, msgs in per_topic.items():
        tp = topics.classify(topic, root)
        kind = tp.kind if tp is not None else None
        if kind is None or (kinds is not None and kind not in kinds):
            continue
        decoded, bad = m.decode_all(kind, msgs)
        if bad:
            undecodable[topic] = bad
        if kind == "clock":
            clock_steps = len(decoded)
        elif kind == "events":
            fits = [e for e in decoded if topics.event_belongs(tp, e.kind, e.ship, e.detail, legacy)]
            if len(fits) < len(decoded):
                ignored[topic] = len(decoded) - len(fits)
            events.extend(fits)
        elif kind == "stats":
            stats.extend(decoded)
        elif kind == "leader":
            leader.extend(decoded)
        else:
            sid = tp.ship
            if sid is None:
                continue
            s = ships.setdefault(sid, ShipSeries(sid))
            fits = [d for d in decoded if d.ship == sid]
            if len(fits) < len(decoded):
                ignored[topic] = len(decoded) - len(fits)
            decoded = fits
            decoded.sort(key=lambda d: d.step)
            if kind == "state" and decoded:
                s.state_step = np.array([d.step for d in decoded])
                s.state_t = np.array([d.t for d in decoded])
                s.eta = np.array([d.eta for d in decoded])
                s.nu = np.array([d.nu for d in decoded])
                if b'"tau_applied"' in msgs[0]:
                    s.tau_applied = np.array([d.tau_applied for d in decoded])
                if all(d.b_env is not msgspec.UNSET and d.current is not msgspec.UNSET for d in decoded):
                    s.b_env = np.array([d.b_env for d in decoded], dtype=float)
                    s.current = np.array([d.current for d in decoded], dtype=float)
            elif kind == "cmd" and decoded:
                s.cmd_step = np.array([d.step for d in decoded])
                s.cmd_t = np.array([d.t for d in decoded])
                s.tau = np.array([d.tau for d in decoded])
            elif kind == "guidance" and decoded:
                s.guidance = guidance_arrays(decoded)
    events.sort(key=lambda e: e.t)
    stats.sort(key=lambda s: s.step)
    leader.sort(key=lambda x: x.step)
    return RunData(path, scenario_text, metadata, dict(sorted(ships.items())), events, stats, clock_steps,
                   {t: len(v) for t, v in per_topic.items()}, undecodable, not complete, sorted(per_topic),
                   reading.damage, reading.messages_lost, reading.note, leader, ignored)


def run_root(metadata: dict[str, dict[str, str]], path: Path) -> str:
    """The root key of a file's run, from its metadata (a file without one: its folder's name)."""
    return m.Keys(metadata.get("fleetsim", {}).get("run") or path.parent.name).root


def is_fleet_topic(topic: str) -> bool:
    """A topic of the fleet's own channels, relative ('ship/1/state') or, in older files, a whole key."""
    return (topics.classify_key(topic) if topic.startswith("fleet/") else topics.classify_relative(topic)) is not None


def guidance_arrays(msgs: list[m.Guidance]) -> dict[str, np.ndarray]:
    """Guidance messages as one array per field (rows in the messages' order): step, t, and each
    telemetry field as floats."""
    names = m.Guidance.__struct_fields__
    columns = list(zip(*map(msgspec.structs.astuple, msgs), strict=True)) or [()] * len(names)
    g = {"step": np.array(columns[names.index("step")], dtype=int), "t": np.array(columns[names.index("t")])}
    for name, column in zip(names, columns, strict=True):
        if name == "telemetry":  # a plug-in's own fields: one array each, NaN at a step without it; the
            # first MAX_TELEMETRY well-formed names only (what a plug-in may give: the rest is a forged message's)
            names = dict.fromkeys(k for d in column if d for k in d if telemetry_name_ok(k))
            for k in list(names)[:MAX_TELEMETRY]:
                g[f"telemetry.{k}"] = np.array([d.get(k, np.nan) if d else np.nan for d in column], dtype=float)
        elif name not in ("version", "ship", "step", "t"):
            g[name] = np.array(column, dtype=float)
    return g


def raw_messages(path: str | Path) -> dict[str, list[bytes]]:
    """key -> message bytes in file order (for byte-for-byte comparisons); keys as in `read_run`."""
    records, _ = iter_records(Path(path))
    channels: dict[int, str] = {}
    metadata: dict[str, dict[str, str]] = {}
    out: dict[int, list[bytes]] = {}
    for rec in records:
        if isinstance(rec, Channel):
            channels[rec.id] = rec.topic
        elif isinstance(rec, Metadata):
            metadata[rec.name] = dict(rec.metadata)
        elif isinstance(rec, RawMessage) and rec.channel_id in channels:
            out.setdefault(rec.channel_id, []).append(rec.data)
    root = run_root(metadata, Path(path))
    return {key_of_topic(channels[c], root): v for c, v in out.items()}


class Recovered(NamedTuple):
    messages: int  # messages written to the fixed file
    reading: Reading  # how the broken file was read: cut, damage, note


def recover(broken: str | Path, fixed: str | Path) -> Recovered:
    """Rewrite every record a cut or damaged file still holds into a valid MCAP file: every complete
    chunk of a file without a footer, every intact chunk of a file with one. `fixed` must not exist;
    it appears only once complete. Raises RunReadError (the input) or OutputError (the output)."""
    reading = read_file(broken)
    records = reading.records
    # schemas and channels first: a damaged chunk may have held the first copy of a channel whose
    # messages are in later chunks (the summary's copy comes last)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    for rec in records:
        if isinstance(rec, Schema):
            schemas.setdefault(rec.id, rec)
        elif isinstance(rec, Channel):
            channels.setdefault(rec.id, rec)
    with atomic_path(fixed, never) as tmp:
        with open(tmp, "wb") as f:
            w = Writer(f, compression=CompressionType.ZSTD)
            w.start(profile="", library="fleetsim recover")
            schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in sorted(schemas.items())}
            channel_ids = {cid: w.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0),
                                                   dict(c.metadata)) for cid, c in sorted(channels.items())}
            n = 0
            for rec in records:
                if type(rec) is RawMessage:
                    if rec.channel_id in channel_ids:
                        w.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time,
                                      rec.sequence)
                        n += 1
                elif isinstance(rec, Attachment):
                    w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, dict(rec.metadata))
            w.finish()
    return Recovered(n, reading)
