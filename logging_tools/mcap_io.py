"""Runs as MCAP: one channel per key expression, JSON messages with their JSON Schema.

`RunWriter` is used by the in-process engine and by the recorder node; `read_run` turns a file back
into typed messages and numpy arrays for the report, the replay and the tests. A file without a
footer (a recorder killed with SIGKILL) is read record by record, all complete chunks kept.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Collection
from dataclasses import dataclass, field
from functools import cached_property
from io import BytesIO
from pathlib import Path
from typing import IO, TYPE_CHECKING

import msgspec
import numpy as np
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Metadata, Schema
from mcap.writer import CompressionType, Writer

from fleet import messages as m
from logging_tools.mcap_reader import MAGIC, RawMessage, bulk
from logging_tools.mcap_reader import records as read_records
from logging_tools.mcap_writer import ChunkedWriter

if TYPE_CHECKING:
    from fleet.scenario import Scenario

FOXGLOVE_POSES = "foxglove.PosesInFrame"
FOXGLOVE_TOPIC_SUFFIX = "foxglove/ships"
SCENARIO_ATTACHMENT = "scenario.toml"
# zstd level 1, not the library's 3: on fleetsim's small, repetitive JSON chunks the lower level is
# faster and compresses better, not worse (bench/ measures both side by side)
ZSTD_LEVEL = 1
MAX_POSES = 1000  # poses per Foxglove message at most (a stream that repeats a step cannot grow one forever)


def foxglove_poses_schema() -> dict:
    time = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                              "nsec": {"type": "integer", "minimum": 0}},
            "required": ["sec", "nsec"]}
    vec = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}, "required": list("xyz")}
    quat = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}, "required": list("xyzw")}
    pose = {"type": "object", "properties": {"position": vec, "orientation": quat},
            "required": ["position", "orientation"]}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": FOXGLOVE_POSES,
            "type": "object",
            "properties": {"timestamp": time, "frame_id": {"type": "string"},
                           "poses": {"type": "array", "items": pose}},
            "required": ["timestamp", "frame_id", "poses"]}


class _Time(msgspec.Struct):
    sec: int
    nsec: int


class _Vec(msgspec.Struct):
    x: float
    y: float
    z: float


class _Quat(msgspec.Struct):
    x: float
    y: float
    z: float
    w: float


class _Pose(msgspec.Struct):
    position: _Vec
    orientation: _Quat


class _PosesInFrame(msgspec.Struct):
    timestamp: _Time
    frame_id: str
    poses: list[_Pose]


def foxglove_pose(eta: tuple[float, float, float]) -> _Pose:
    """A ship's pose for Foxglove's 3D panel. Foxglove frames are ENU-like (x, y, z up); NED x north,
    y east, psi clockwise maps to x = east, y = north, yaw = pi/2 - psi."""
    half = 0.5 * (math.pi / 2 - eta[2])
    return _Pose(_Vec(eta[1], eta[0], 0.0), _Quat(0.0, 0.0, math.sin(half), math.cos(half)))


def foxglove_poses_message(t: float, poses: list[_Pose]) -> bytes:
    ns = int(round(t * 1e9))
    return _fox_encoder.encode(_PosesInFrame(_Time(ns // 1_000_000_000, ns % 1_000_000_000), "ned_enu", poses))


_fox_encoder = msgspec.json.Encoder()


class _StatePose(msgspec.Struct):
    """The fields of a ship state a pose needs (other fields are skipped while decoding)."""

    step: int
    t: float
    eta: tuple[float, float, float]


_pose_decoder = msgspec.json.Decoder(_StatePose)


class RunWriter:
    """Writes a run's traffic to MCAP with zstd chunks; log/publish times are given by the caller."""

    def __init__(self, path: str | Path, scenario_text: str, metadata: dict[str, str],
                 chunk_size: int = 262144, foxglove_every: int = 10):
        self.path = Path(path)
        self._f: IO[bytes] = open(self.path, "wb")
        self._w = ChunkedWriter(self._f, chunk_size=chunk_size, zstd_level=ZSTD_LEVEL)
        self._w.start(profile="", library=f"fleetsim {metadata.get('fleetsim', '')}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._state_channels: set[int] = set()
        self.foxglove_every = foxglove_every  # a Foxglove poses message every this many steps (0: none)
        self._poses: list = []  # [step, t, poses, log time, publish time, topic] of the step being collected
        self._w.add_attachment(0, 0, SCENARIO_ATTACHMENT, "application/toml", scenario_text.encode())
        self._w.add_metadata("fleetsim", {k: str(v) for k, v in metadata.items()})
        self.closed = False

    def _schema(self, kind: str) -> int:
        if kind not in self._schemas:
            if kind == FOXGLOVE_POSES:
                sch, name = foxglove_poses_schema(), FOXGLOVE_POSES
            else:
                sch, name = m.json_schema(kind), f"fleetsim.{m.MESSAGE_TYPES[kind].__name__}"
            self._schemas[kind] = self._w.register_schema(name, "jsonschema", json.dumps(sch).encode())
        return self._schemas[kind]

    @classmethod
    def for_scenario(cls, path: str | Path, sc: Scenario, scenario_text: str, metadata: dict[str, str]) -> RunWriter:
        """A writer with the scenario's recording options (chunk size, Foxglove pose rate)."""
        r = sc.recording
        every = 0 if r.foxglove_hz <= 0 else max(1, int(round(1.0 / (r.foxglove_hz * sc.timing.dt))))
        return cls(path, scenario_text, metadata, r.chunk_size, every)

    def _channel(self, key: str, kind: str) -> int:
        ch = self._channels.get(key)
        if ch is None:
            ch = self._w.register_channel(key, "json", self._schema(kind))
            self._channels[key] = ch
            self._seq[ch] = 0
        return ch

    def write(self, key: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> bool:
        """Write one sample as received. Returns False (and writes nothing) for a key of no known kind."""
        ch = self._channels.get(key)
        if ch is None:
            kind = m.kind_of_key(key)
            if kind is None:
                return False
            ch = self._channel(key, kind)
            if kind == "state" and self.foxglove_every > 0:
                self._state_channels.add(ch)
        seq = self._seq[ch]
        self._seq[ch] = seq + 1
        pub = log_time_ns if publish_time_ns is None else publish_time_ns
        self._w.add_message(ch, log_time=log_time_ns, data=data, publish_time=pub, sequence=seq)
        if ch in self._state_channels:
            self._foxglove(key, data, log_time_ns, pub)
        return True

    @property
    def topic_counts(self) -> dict[str, int]:
        """Messages written per topic, the derived Foxglove channel included (what a reader counts)."""
        return {k: self._seq[c] for k, c in self._channels.items()}

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per contract channel (the derived Foxglove channel not included)."""
        return {k: n for k, n in self.topic_counts.items() if not k.endswith(FOXGLOVE_TOPIC_SUFFIX)}

    def _foxglove(self, key: str, data: bytes, log_time_ns: int, pub: int) -> None:
        """Collect each step's ship poses into one foxglove.PosesInFrame message for the fleet."""
        try:
            st = _pose_decoder.decode(data)
        except (msgspec.DecodeError, msgspec.ValidationError):
            return
        if self._poses and (self._poses[0] != st.step or len(self._poses[2]) >= MAX_POSES):
            self._flush_poses()
        if st.step % self.foxglove_every:
            return
        if not self._poses:
            root = key.split("/ship/", 1)[0]
            self._poses = [st.step, st.t, [], log_time_ns, pub, f"{root}/{FOXGLOVE_TOPIC_SUFFIX}"]
        self._poses[2].append(foxglove_pose(st.eta))

    def _flush_poses(self) -> None:
        if not self._poses:
            return
        _, t, poses, log_ns, pub, fkey = self._poses
        self._poses = []
        ch = self._channels.get(fkey)
        if ch is None:
            ch = self._w.register_channel(fkey, "json", self._schema(FOXGLOVE_POSES))
            self._channels[fkey] = ch
            self._seq[ch] = 0
        self._seq[ch] += 1
        self._w.add_message(ch, log_time=log_ns, data=foxglove_poses_message(t, poses), publish_time=pub,
                            sequence=self._seq[ch])

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        self._w.add_metadata(name, {k: str(v) for k, v in values.items()})

    def close(self) -> None:
        if not self.closed:
            self._flush_poses()
            self.closed = True
            self._w.finish()
            self._f.close()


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

    @cached_property
    def scenario(self) -> Scenario:
        from fleet.scenario import parse_scenario

        return parse_scenario(self.scenario_text, f"{self.path}:{SCENARIO_ATTACHMENT}")


def iter_records(path: Path) -> tuple[list, bool]:
    """All records of a file in order (messages as RawMessage tuples, see mcap_reader), and whether
    it is complete: read to its footer, and its summary readable by the library's indexed reader.
    A cut file gives the records before the cut."""
    data = path.read_bytes()
    if len(data) == 0:
        raise RunReadError(f"{path}: empty file, not an MCAP run")
    if data[:8] != MAGIC:
        raise RunReadError(f"{path}: not an MCAP file (bad magic bytes)")
    records, complete = read_records(data)
    if complete:
        try:
            make_reader(BytesIO(data)).get_summary()
        except Exception:  # noqa: BLE001 - any failure of the summary means the file is not whole
            complete = False
    return records, complete


def read_run(path: str | Path, quiet: bool = False, kinds: Collection[str] | None = None) -> RunData:
    """A recorded run as arrays. With `kinds` (channel kinds such as 'state', 'events'), only those
    channels are decoded; the others are still counted."""
    with bulk():  # a million records and their decoded messages: no collector passes over them
        return _read_run(Path(path), quiet, kinds)


BIG_FILE = 50_000_000  # bytes: reading a file this large takes seconds, so say so first


def _read_run(path: Path, quiet: bool, kinds: Collection[str] | None) -> RunData:
    size = path.stat().st_size if path.exists() else 0
    if not quiet and size >= BIG_FILE:
        print(f"reading {path} ({size / 1e6:.0f} MB)...", file=sys.stderr, flush=True)
    records, complete = iter_records(path)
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
            scenario_text = rec.data.decode()
        elif isinstance(rec, Metadata):
            metadata[rec.name] = dict(rec.metadata)
    per_topic: dict[str, list[bytes]] = {}
    for cid, payloads in by_channel.items():  # a message whose channel record never came has no topic
        if cid in channels:
            per_topic.setdefault(channels[cid].topic, []).extend(payloads)
    fleet_topics = [t for t in per_topic if t.startswith("fleet/") and m.kind_of_key(t)]
    if not complete and not channels:
        raise RunReadError(f"{path}: cut or damaged before its first channel ({len(records)} records "
                           f"readable); nothing to recover")
    if not fleet_topics and not any(c.topic.startswith("fleet/") for c in channels.values()):
        raise RunReadError(f"{path}: an MCAP file with no fleet channels (topics: "
                           f"{sorted(c.topic for c in channels.values()) or 'none'})")
    if not scenario_text:
        raise RunReadError(f"{path}: no scenario attachment; not a complete fleetsim run")
    if not complete and not quiet:
        n = sum(len(v) for v in per_topic.values())
        print(f"warning: {path} has no valid footer (writer killed?); recovered {n} messages "
              f"from complete chunks", file=sys.stderr)
    ships: dict[int, ShipSeries] = {}
    events: list[m.Event] = []
    stats: list[m.StepStats] = []
    undecodable: dict[str, int] = {}
    clock_steps = 0
    for topic, msgs in per_topic.items():
        kind = m.kind_of_key(topic)
        if kind is None or (kinds is not None and kind not in kinds):
            continue
        decoded, bad = m.decode_all(kind, msgs)
        if bad:
            undecodable[topic] = bad
        if kind == "clock":
            clock_steps = len(decoded)
        elif kind == "events":
            events.extend(decoded)
        elif kind == "stats":
            stats.extend(decoded)
        else:
            sid = m.ship_of_key(topic)
            if sid is None:
                continue
            s = ships.setdefault(sid, ShipSeries(sid))
            decoded = [d for d in decoded if d.ship == sid]
            decoded.sort(key=lambda d: d.step)
            if kind == "state" and decoded:
                s.state_step = np.array([d.step for d in decoded])
                s.state_t = np.array([d.t for d in decoded])
                s.eta = np.array([d.eta for d in decoded])
                s.nu = np.array([d.nu for d in decoded])
            elif kind == "cmd" and decoded:
                s.cmd_step = np.array([d.step for d in decoded])
                s.cmd_t = np.array([d.t for d in decoded])
                s.tau = np.array([d.tau for d in decoded])
            elif kind == "guidance" and decoded:
                s.guidance = guidance_arrays(decoded)
    events.sort(key=lambda e: e.t)
    stats.sort(key=lambda s: s.step)
    return RunData(path, scenario_text, metadata, dict(sorted(ships.items())), events, stats, clock_steps,
                   {t: len(v) for t, v in per_topic.items()}, undecodable, not complete, sorted(per_topic))


def guidance_arrays(msgs: list[m.Guidance]) -> dict[str, np.ndarray]:
    """Guidance messages as one array per field (rows in the messages' order): step, t, and each
    telemetry field as floats."""
    names = m.Guidance.__struct_fields__
    columns = list(zip(*map(msgspec.structs.astuple, msgs), strict=True)) or [()] * len(names)
    g = {"step": np.array(columns[names.index("step")], dtype=int), "t": np.array(columns[names.index("t")])}
    for name, column in zip(names, columns, strict=True):
        if name not in ("version", "ship", "step", "t"):
            g[name] = np.array(column, dtype=float)
    return g


def raw_messages(path: str | Path) -> dict[str, list[bytes]]:
    """topic -> message bytes in file order (for byte-for-byte comparisons)."""
    records, _ = iter_records(Path(path))
    channels: dict[int, str] = {}
    out: dict[str, list[bytes]] = {}
    for rec in records:
        if isinstance(rec, Channel):
            channels[rec.id] = rec.topic
        elif isinstance(rec, RawMessage) and rec.channel_id in channels:
            out.setdefault(channels[rec.channel_id], []).append(rec.data)
    return out


def recover(broken: str | Path, fixed: str | Path) -> tuple[int, bool]:
    """Rewrite every record a (possibly footer-less) file still holds into a valid MCAP file.

    Returns (messages written, whether the source was already complete).
    """
    records, complete = iter_records(Path(broken))
    with open(fixed, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="fleetsim recover")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        schemas: dict[int, Schema] = {}
        n = 0
        for rec in records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
                schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                channel_ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                         schema_ids.get(rec.schema_id, 0), dict(rec.metadata))
            elif isinstance(rec, RawMessage) and rec.channel_id in channel_ids:
                w.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                n += 1
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
        w.finish()
    return n, complete
