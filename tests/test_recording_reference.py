"""Today's writer against recordings made by the recorder of an earlier release (commit c2474b8,
tests/fixtures/reference_recordings): the same scenario run again writes every message, byte for
byte, on the same channel with the same sequence and times, batched (`StepSink`, what `fleet run`
uses) or one message at a time (and the two write the same file); with guidance every K steps,
exactly the guidance of every K-th step, and the file, the report and the replay say so; the old
files still read."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest
from conftest import ROOT
from mcap.reader import make_reader

from fleet.scenario_toml import parse_scenario, scenario_toml
from launch.inprocess import run_inprocess
from launch.runinfo import run_metadata
from logging_tools.mcap_io import SCENARIO_ATTACHMENT, RunWriter, StepSink, read_run

pytestmark = pytest.mark.timeout(600)

REFERENCE = ROOT / "tests" / "fixtures" / "reference_recordings"
CASES = ["paper", "path_following", "thirty_ships"]


def contents(path: Path) -> tuple[list, list, dict]:
    """Every message in file order as (topic, sequence, log time, publish time, data); the channels
    (topic, encoding, schema name, schema) in id order; the metadata."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        msgs = [(ch.topic, msg.sequence, msg.log_time, msg.publish_time, msg.data)
                for _, ch, msg in reader.iter_messages(log_time_order=False)]
        summary = reader.get_summary()
        channels = [(c.topic, c.message_encoding, summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].data)
                    for _, c in sorted(summary.channels.items())]
        meta = {r.name: dict(r.metadata) for r in reader.iter_metadata()}
    return msgs, channels, meta


def reference_scenario(name: str):
    with open(REFERENCE / f"{name}.mcap", "rb") as f:
        (att,) = [a for a in make_reader(f).iter_attachments() if a.name == SCENARIO_ATTACHMENT]
    text = att.data.decode()
    return parse_scenario(text, name), text


def record(name: str, out: Path, batched: bool, sc=None, text=None) -> Path:
    """The reference's scenario (or `sc`) run in-process and recorded as the reference was (publish
    time = simulation time), through StepSink or one `write` per message."""
    if sc is None:
        sc, text = reference_scenario(name)
    w = RunWriter.for_scenario(out, sc, text, run_metadata(sc, f"ref-{name}", "inprocess", "lockstep"))
    if batched:
        sink = StepSink(w, sc.timing.dt)
        run_inprocess(sc, f"ref-{name}", sink, progress=False)
        sink.flush()
    else:
        run_inprocess(sc, f"ref-{name}", lambda k, d, ns: w.write(k, d, ns, ns), progress=False)
    w.close()
    return out


def by_topic(rows: list) -> dict[str, list]:
    """(sequence, log time, publish time, data) of every message, per topic, in file order."""
    out: dict[str, list] = {}
    for topic, *rest in rows:
        out.setdefault(topic, []).append(tuple(rest))
    return out


@pytest.mark.parametrize("batched", [True, False], ids=["batched", "per-message"])
@pytest.mark.parametrize("name", CASES)
def test_every_message_is_the_reference_s_byte_for_byte(tmp_path, name, batched):
    """On every channel the same messages, sequences and times as the earlier release wrote; the
    events aside, which the engine (not the recorder) now words differently."""
    ref_msgs, ref_channels, ref_meta = contents(REFERENCE / f"{name}.mcap")
    msgs, channels, meta = contents(record(name, tmp_path / "run.mcap", batched))
    ref, got = by_topic(ref_msgs), by_topic(msgs)
    assert {"ship/1/state", "ship/1/cmd", "ship/1/guidance", "clock", "events", "foxglove/tf",
            "foxglove/scene", "foxglove/ship/1/pose"} <= set(ref)
    if name == "path_following":
        assert {"leader", "ship/1/feedback"} <= set(ref)
    # since the reference: the vessels' own counts on their first ship's events key (in-process as in
    # the distributed fleet), the leader's events on its own key, the guidance schema's optional fields
    # of the underactuated law, and the state schema's optional fields of the sea (absent from every
    # message without a [sea])
    extra = set(got) - set(ref)
    assert all(t.startswith("ship/") and t.endswith("/events") or t == "leader/events" for t in extra), extra
    assert all(json.loads(d)["kind"] == "node_counts" for t in extra if t != "leader/events" for *_, d in got[t])
    assert ("leader/events" in extra) == (name == "path_following")
    new_ch = {c[0]: c for c in channels if c[0] not in extra}
    old_ch = {c[0]: c for c in ref_channels}
    assert set(new_ch) == set(old_ch)
    for topic, c in old_ch.items():
        if not topic.endswith(("/guidance", "/state")):
            assert new_ch[topic] == c, topic
            continue
        assert new_ch[topic][:3] == c[:3], topic
        was, now = json.loads(c[3])["properties"], json.loads(new_ch[topic][3])["properties"]
        assert {k: now[k] for k in was} == was, topic  # every field as it was; new ones optional
        assert set(json.loads(new_ch[topic][3])["required"]) == set(json.loads(c[3])["required"])
    assert set(got) - extra == set(ref)
    for topic in ref:
        if topic != "events":
            assert got[topic] == ref[topic], topic
    assert sum(len(v) for v in ref.values()) > 1000
    # the metadata is the reference's, with the one new entry (and the start's own wall time)
    new = dict(meta["fleetsim"])
    assert new.pop("guidance_every") == "1"
    assert new.pop("leader_events_key") == "leader/events"
    assert {k: v for k, v in new.items() if k not in ("started_wall_ns", "fleetsim")} == \
        {k: v for k, v in ref_meta["fleetsim"].items() if k not in ("started_wall_ns", "fleetsim")}


@pytest.mark.parametrize("name", CASES)
def test_a_step_at_a_time_writes_the_file_one_message_at_a_time_writes(tmp_path, name):
    """StepSink (write_step) against write per message, the same engine: every message in the same
    place of the file, events included."""
    one, c_one, _ = contents(record(name, tmp_path / "one.mcap", False))
    step, c_step, _ = contents(record(name, tmp_path / "step.mcap", True))
    assert c_step == c_one and len(one) > 1000
    first_bad = next((i for i, (a, b) in enumerate(zip(step, one, strict=True)) if a != b), None)
    assert first_bad is None, (first_bad, step[first_bad][:4], one[first_bad][:4])


@pytest.mark.parametrize("name", ["paper", "thirty_ships"])
def test_guidance_every_k_steps_records_exactly_every_k_th_step(tmp_path, name):
    """thirty_ships: the engine's array path, which does not make the guidance of the steps not
    recorded at all (StepSink.records_guidance); one `write` per message gets every step's and the
    writer thins them: the two files hold the same messages."""
    k = 7
    sc, text = reference_scenario(name)
    sc = msgspec.structs.replace(sc, recording=msgspec.structs.replace(sc.recording, guidance_every=k))
    text = scenario_toml(sc, f"{name}, guidance every 7 steps")
    msgs, _, meta = contents(record(name, tmp_path / "run.mcap", True, sc, text))
    ref, _, _ = contents(REFERENCE / f"{name}.mcap")

    def on(rows, kind):
        return {t: [r[4] for r in rows if r[0] == t] for t in {r[0] for r in rows} if t.endswith(kind)}

    for kind in ("/state", "/cmd", "clock", "/tf", "/pose"):
        assert on(msgs, kind) == on(ref, kind), kind
    got, want = on(msgs, "/guidance"), on(ref, "/guidance")
    assert set(got) == set(want) == {f"ship/{s}/guidance" for s in sc.ship_ids}
    for topic, payloads in want.items():
        kept = [p for p in payloads if json.loads(p)["step"] % k == 0]
        assert [json.loads(p)["step"] for p in got[topic]] == list(range(0, sc.steps + 1, k))
        assert got[topic] == kept
        seqs = [r[1] for r in msgs if r[0] == topic]
        assert seqs == list(range(len(kept)))  # sequences count what the channel holds
    assert meta["fleetsim"]["guidance_every"] == "7"
    one, _, _ = contents(record(name, tmp_path / "one.mcap", False, sc, text))
    assert one == msgs
    data = read_run(tmp_path / "run.mcap")
    assert data.guidance_every == 7
    assert list(data.ships[2].guidance["step"]) == list(range(0, sc.steps + 1, k))


def test_the_old_files_read(tmp_path):
    """The reference files are a release's files: they read, with guidance at every step."""
    for name in CASES:
        data = read_run(REFERENCE / f"{name}.mcap")
        sc = data.scenario
        assert data.guidance_every == 1
        for s in data.ships.values():
            assert list(s.state_step) == list(range(sc.steps + 1))
            assert list(s.guidance["step"]) == list(range(sc.steps + 1))
        # written before the leader had its own events key: its events, on the run's key, are read
        msgs, _, _ = contents(REFERENCE / f"{name}.mcap")
        written = sorted(json.loads(d)["kind"] for t, *_, d in msgs if t == "events")
        assert sorted(e.kind for e in data.events) == written and not data.misplaced
        assert any(k.startswith("leader_") for k in written) == (name == "path_following")


def test_fleet_run_report_and_replay_say_guidance_every_k(tmp_path):
    scen = tmp_path / "thin.toml"
    text = (ROOT / "scenarios" / "paper.toml").read_text()
    scen.write_text(text + "\n[recording]\nguidance_every = 10\n" if "[recording]" not in text else text)
    out = tmp_path / "runs"
    p = subprocess.run([sys.executable, "-m", "launch.cli", "run", str(scen), "--engine", "inprocess", "--duration",
                        "5", "--out", str(out), "--quiet"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr
    (run_dir,) = list(out.iterdir())
    assert "guidance telemetry every 10 steps" in p.stdout
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["recording"]["guidance_every"] == 10
    rep = subprocess.run([sys.executable, "-m", "launch.cli", "report", str(run_dir / "run.mcap")],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert rep.returncode == 0, rep.stderr
    assert "guidance telemetry every 10 steps" in rep.stdout
    data = read_run(run_dir / "run.mcap")
    assert list(data.ships[1].guidance["step"]) == list(range(0, 501, 10))
    note = "guidance telemetry recorded every 10 steps (steps 0, 10, 20, ...)"
    rrd = tmp_path / "run.rrd"
    rp = subprocess.run([sys.executable, "-m", "launch.cli", "replay", str(run_dir / "run.mcap"), "--output", str(rrd)],
                        capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert rp.returncode == 0, rp.stderr
    assert note in rp.stdout
    from rrd_read import read_component

    steps, texts = read_component(rrd, "/events", "TextLog:text")
    assert note in [str(x) for x in texts.ravel()] and 0 in steps
    # the series are not broken between guidance rows 10 steps apart (no Clear at 1, 11, ...)
    cleared, _ = read_component(rrd, "/errors/omega_tilde/ship1", "Clear:is_recursive")
    assert len(cleared) == 0


def test_a_bad_guidance_every_names_the_field(tmp_path):
    from fleet.scenario import ScenarioError

    text = (ROOT / "scenarios" / "paper.toml").read_text() + "\n[recording]\nguidance_every = 0\n"
    with pytest.raises(ScenarioError, match=r"recording\.guidance_every.*>= 1"):
        parse_scenario(text, "thin.toml")


def test_the_recorder_s_blocks_write_what_one_sample_at_a_time_writes(tmp_path):
    """RunWriter.write_many (the recorder node's blocks) against write per sample, on what a recorder
    gets from a fleet: a 3-ship run's samples a little out of order, some late beyond the reorder
    window, some without a time or with a forged one, keys of another run, guidance every 3 steps."""
    import random

    sc, text = reference_scenario("paper")
    sc = msgspec.structs.replace(sc, recording=msgspec.structs.replace(sc.recording, guidance_every=3))
    cap: list[tuple[str, bytes]] = []
    run_inprocess(sc, "rec", lambda k, d, ns: cap.append((k, d)), progress=False)
    rnd = random.Random(4)
    samples = []
    for i, (k, d) in enumerate(cap):
        r = rnd.random()
        if r < 0.01:
            d = b"not json"
        elif r < 0.015:
            d = d.replace(b'"t":', b'"t":1e7,"x":')
        elif r < 0.02:
            k = k.replace("fleet/rec/", "fleet/other/")
        samples.append((k, d, 10**18 + i))
    for i in range(0, len(samples) - 40, 7):  # a little out of order, and now and then far behind
        j = i + (rnd.randint(1, 6) if rnd.random() < 0.9 else 35)
        samples[i], samples[j] = samples[j], samples[i]
    meta = run_metadata(sc, "rec", "distributed", "lockstep")
    one = RunWriter.for_scenario(tmp_path / "one.mcap", sc, text, meta)
    refused = sum(not one.write(k, d, pub) for k, d, pub in samples)
    one.close()
    many = RunWriter.for_scenario(tmp_path / "many.mcap", sc, text, meta)
    i, refused_many = 0, 0
    while i < len(samples):
        n = rnd.choice((1, 5, 64, 300))
        refused_many += many.write_many(samples[i:i + n])
        i += n
    many.close()
    assert many.counts == one.counts and many.topic_counts == one.topic_counts
    assert refused_many == refused > 0
    a, ca, _ = contents(tmp_path / "one.mcap")
    b, cb, _ = contents(tmp_path / "many.mcap")
    assert ca == cb and len(a) > 1000
    assert a == b
    assert {json.loads(r[4])["step"] % 3 for r in a if r[0].endswith("/guidance") and r[4] != b"not json"} == {0}
