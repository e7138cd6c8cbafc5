"""The MCAP file as other tools (Foxglove, the mcap library and CLI) see it: log time is simulation
time, in order on every channel and across the file; topics relative to the run; the Foxglove
channels agree with the states; files with the older absolute topics still read."""

import json
import math

import numpy as np
import pytest
from conftest import ROOT
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from fleet import messages as m
from logging_tools.mcap_io import REORDER_S, RunWriter, raw_messages, read_run


def file_order(path):
    """(topic, log_time, publish_time, data) of every message in file order, as the mcap library reads it."""
    with open(path, "rb") as f:
        return [(ch.topic, msg.log_time, msg.publish_time, msg.data)
                for _, ch, msg in make_reader(f).iter_messages(log_time_order=False)]


def assert_log_time_order(path):
    msgs = file_order(path)
    assert msgs
    times = [t for _, t, _, _ in msgs]
    back = [i for i in range(1, len(times)) if times[i] < times[i - 1]]
    assert not back, f"{len(back)} messages earlier than the one before them, first at {back[0]}: {msgs[back[0]][:2]}"
    last: dict[str, int] = {}
    for topic, t, _, _ in msgs:  # per channel too (what an MCAP doctor's NON_MONOTONIC_LOG_TIME checks)
        assert t >= last.get(topic, 0), topic
        last[topic] = t
    return msgs


def test_log_time_is_simulation_time_in_order_on_every_channel(paper_run):
    sc, _, path, _ = paper_run
    msgs = assert_log_time_order(path)
    dt_ns = 10_000_000
    for topic, log_t, _, data in msgs:
        doc = json.loads(data)
        if topic.startswith("ship/") and doc.get("kind") == m.NODE_COUNTS:
            # a process's own counts have no step: said as it leaves, at the run's end
            assert doc["step"] is None and log_t == 200 * 10**9, topic
        elif topic.startswith("ship/") or topic == "clock":
            # the engine emits every message of step k at k dt: exactly the message's own time
            assert log_t == doc["step"] * dt_ns, topic
        elif topic == "foxglove/tf" or topic.startswith("foxglove/ship/"):
            assert log_t == doc["timestamp"]["sec"] * 10**9 + doc["timestamp"]["nsec"], topic
    assert msgs[-1][1] == 200 * 10**9  # the case study's 200 s, not a wall-clock span
    with open(path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert (stats.message_start_time, stats.message_end_time) == (0, 200 * 10**9)


def test_topics_are_relative_to_the_run_and_the_run_is_named_in_metadata(paper_run):
    sc, _, path, _ = paper_run
    with open(path, "rb") as f:
        reader = make_reader(f)
        topics = {ch.topic for ch in reader.get_summary().channels.values()}
        meta = {r.name: r.metadata for r in reader.iter_metadata()}
    assert meta["fleetsim"]["run"] == "paper-test" and meta["fleetsim"]["log_time_epoch_ns"] == "0"
    assert not [t for t in topics if "paper-test" in t or t.startswith("/")]
    assert {f"ship/{i}/state" for i in sc.ship_ids} <= topics and {"clock", "events"} <= topics
    # the layout in docs/ names only topics a run has
    layout = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    named = set(layout["configById"]["3D!fleet"]["topics"])
    for cfg in layout["configById"].values():
        named |= {p["value"].split(".", 1)[0] for p in cfg.get("paths", [])}
        if "topicPath" in cfg:
            named.add(cfg["topicPath"])
    assert named <= topics, named - topics


def _rotate(q: dict, v: tuple[float, float, float]) -> np.ndarray:
    """v rotated by the unit quaternion q (Hamilton, as Foxglove uses it)."""
    w, u = q["w"], np.array([q["x"], q["y"], q["z"]])
    v = np.asarray(v, dtype=float)
    return v + 2 * w * np.cross(u, v) + 2 * np.cross(u, np.cross(u, v))


def test_foxglove_poses_frames_and_scene_agree_with_the_states(paper_run):
    sc, res, path, _ = paper_run
    msgs = file_order(path)
    states = {(json.loads(d)["ship"], json.loads(d)["step"]): json.loads(d)["eta"]
              for topic, _, _, d in msgs if topic.endswith("/state")}
    poses = [(topic, json.loads(d)) for topic, _, _, d in msgs if topic.startswith("foxglove/ship/")]
    frames = [json.loads(d) for topic, _, _, d in msgs if topic == "foxglove/tf"]
    scenes = [json.loads(d) for topic, _, _, d in msgs if topic == "foxglove/scene"]
    assert len(poses) == len(frames) == 3 * 2001  # 10 Hz of 200 s, each ship, and the last state
    assert len(scenes) == 21  # every 10 s of simulation, from 0 to 200 s
    for topic, p in poses:
        ship = int(topic.split("/")[2])
        t_ns = p["timestamp"]["sec"] * 10**9 + p["timestamp"]["nsec"]
        north, east, psi = states[(ship, round(t_ns / 10_000_000))]
        pos, q = p["pose"]["position"], p["pose"]["orientation"]
        assert (pos["x"], pos["y"], pos["z"]) == (east, north, 0.0) and p["frame_id"] == "world"
        # the ship's heading, psi clockwise from north, is yaw pi/2 - psi counterclockwise from east
        fwd = _rotate(q, (1.0, 0.0, 0.0))
        assert fwd == pytest.approx([math.sin(psi), math.cos(psi), 0.0], abs=1e-12)
    assert {f["child_frame_id"] for f in frames} == {"ship_1", "ship_2", "ship_3"}
    scene = scenes[-1]
    by_id = {e["id"]: e for e in scene["entities"]}
    # the path is the paper's x = 10 sin(0.1 y) (north = 10 sin(0.1 east))
    pts = by_id["path"]["lines"][0]["points"]
    assert len(pts) > 100 and by_id["path"]["frame_id"] == "world"
    assert max(abs(p["y"] - 10 * math.sin(0.1 * p["x"])) for p in pts) < 1e-9
    # each hull is drawn in its ship's frame and moves with it: Cybership II's 1.255 m, bow forward
    last = {f["child_frame_id"]: f for f in frames[-3:]}
    for sid in sc.ship_ids:
        hull = by_id[f"ship_{sid}"]
        assert hull["frame_id"] == f"ship_{sid}" and hull["frame_locked"] is True
        xs = [p["x"] for p in hull["lines"][0]["points"]]
        assert max(xs) - min(xs) == pytest.approx(1.255, abs=0.01)
        bow = max(hull["lines"][0]["points"], key=lambda p: p["x"])
        f = last[f"ship_{sid}"]
        tr = f["translation"]
        world = _rotate(f["rotation"], (bow["x"], bow["y"], 0.0)) + [tr["x"], tr["y"], tr["z"]]
        north, east, psi = res.eta[-1, sc.ship_ids.index(sid)]
        assert world[:2] == pytest.approx([east + max(xs) * math.sin(psi), north + max(xs) * math.cos(psi)], abs=1e-9)


def test_samples_out_of_order_are_written_in_order_and_late_ones_at_the_newest_time(tmp_path, paper):
    """What a recorder gets from many publishers: a little out of order (held REORDER_S and sorted),
    late beyond that (written at the time of the last one written), without a time of its own, or
    with a forged one past the run's end (both at the newest time seen)."""
    sc, text = paper
    keys = m.Keys("late")
    path = tmp_path / "late.mcap"
    w = RunWriter(path, text, {"run": "late", "duration": "200.0"}, foxglove_every=0)
    assert REORDER_S == 0.5  # the times below are chosen about it

    def state(step: int, t: float) -> bytes:
        return m.encode(m.ShipState(m.SCHEMA_VERSION, 1, step, t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))

    def cmd(step: int, t: float) -> bytes:
        return m.encode(m.Command(m.SCHEMA_VERSION, 1, step, t, (1.0, 0.0, 0.0)))

    wall = 1_800_000_000 * 10**9
    w.write(keys.state(1), state(5, 0.05), wall)
    w.write(keys.cmd(1), cmd(1, 0.01), wall + 1)  # a little late: put before the state
    w.write(keys.events, b"not json", wall + 2)  # no time of its own
    w.write(keys.state(1), state(10**9, 1e7), wall + 3)  # forged: past the run's end
    w.write(keys.state(1), state(100, 1.0), wall + 4)  # everything up to 0.5 s is written now
    w.write(keys.cmd(1), cmd(20, 0.2), wall + 5)  # older than 1.0 s but newer than what was written
    w.write(keys.state(1), state(160, 1.6), wall + 6)  # the state at 1.0 s is written
    w.write(keys.cmd(1), cmd(30, 0.3), wall + 7)  # later than the window: at 1.0 s
    assert not w.write("fleet/other/ship/1/state", state(7, 0.07), wall + 8)  # another run's key
    assert w.counts == {keys.state(1): 4, keys.cmd(1): 3, keys.events: 1}
    w.close()
    got = [(topic, log_t, pub - wall) for topic, log_t, pub, _ in file_order(path)]
    ms = 1_000_000
    assert got == [("ship/1/cmd", 10 * ms, 1), ("ship/1/state", 50 * ms, 0), ("events", 50 * ms, 2),
                   ("ship/1/state", 50 * ms, 3), ("ship/1/cmd", 200 * ms, 5), ("ship/1/state", 1000 * ms, 4),
                   ("ship/1/cmd", 1000 * ms, 7), ("ship/1/state", 1600 * ms, 6)]


def test_a_file_with_the_older_absolute_topics_still_reads(paper_run, tmp_path):
    """The same run rewritten with the topic scheme of older files ('fleet/<run>/ship/1/state', the
    derived poses on 'fleet/<run>/foxglove/ships') reads back as the same run."""
    _, _, path, _ = paper_run
    old = tmp_path / "old.mcap"
    with open(path, "rb") as src, open(old, "wb") as dst:
        reader = make_reader(src)
        w = Writer(dst, compression=CompressionType.ZSTD)
        w.start()
        for a in reader.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        meta = {r.name: dict(r.metadata) for r in reader.iter_metadata()}
        older = {k: v for k, v in meta["fleetsim"].items() if k not in ("topics", "log_time_epoch_ns")}
        w.add_metadata("fleetsim", older)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, ch, msg in reader.iter_messages(log_time_order=False):
            if ch.topic.startswith("foxglove/"):
                continue
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if ch.id not in channels:
                channels[ch.id] = w.register_channel(f"fleet/paper-test/{ch.topic}", "json", schemas[schema.id])
            w.add_message(channels[ch.id], msg.log_time, msg.data, msg.publish_time)
        w.finish()
    new, back = read_run(path), read_run(old)
    assert {k: v for k, v in new.counts.items() if not k.startswith("foxglove/")} == back.counts
    assert "fleet/paper-test/ship/1/state" in back.counts
    for sid, s in new.ships.items():
        assert np.array_equal(s.eta, back.ships[sid].eta) and np.array_equal(s.tau, back.ships[sid].tau)
        assert np.array_equal(s.guidance["b_hat"], back.ships[sid].guidance["b_hat"])
    assert [e.kind for e in back.events] == [e.kind for e in new.events]
    assert raw_messages(old)["fleet/paper-test/ship/2/cmd"] == raw_messages(path)["fleet/paper-test/ship/2/cmd"]
