"""Recorded runs: MCAP read back with the mcap library itself, values bit for bit, report == summary."""

import json
import subprocess
import sys

import jsonschema
import numpy as np
from conftest import ROOT
from mcap.reader import make_reader

from logging_tools.mcap_io import read_run


def test_mcap_channels_schemas_counts(paper_run):
    sc, res, path, sent = paper_run
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counts = summary.statistics.channel_message_counts
        topics = {ch.topic: ch for ch in summary.channels.values()}
        for ch in summary.channels.values():
            sch = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "json"
            assert sch.encoding == "jsonschema"
            assert json.loads(sch.data)["type"] == "object"
        n = sc.steps + 1
        for sid in sc.ship_ids:
            for kind in ("state", "cmd", "guidance"):
                assert counts[topics[f"ship/{sid}/{kind}"].id] == n  # topics relative to the run
        assert counts[topics["clock"].id] == n
        attachments = list(reader.iter_attachments())
        assert attachments[0].name == "scenario.toml"
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["fleetsim"]["ship_model"] == "cybership2-skjetne2004"
        assert meta["fleetsim"]["engine"] == "inprocess" and meta["fleetsim"]["run"] == "paper-test"
        # log time is simulation time (epoch 0)
        times = [m.log_time for _, ch, m in reader.iter_messages(topics=["ship/1/state"])]
        assert times[:3] == [0, 10_000_000, 20_000_000] and times[-1] == 200_000_000_000


def test_decoded_values_equal_the_engine_arrays_bit_for_bit(paper_run):
    sc, res, path, sent = paper_run
    data = read_run(path)
    for i, sid in enumerate(sc.ship_ids):
        s = data.ships[sid]
        assert np.array_equal(s.eta.view(np.int64), res.eta[:, i].view(np.int64))
        assert np.array_equal(s.nu.view(np.int64), res.nu[:, i].view(np.int64))
        assert np.array_equal(s.tau.view(np.int64), res.tau[:, i].view(np.int64))
        assert np.array_equal(s.state_step, res.steps)
    assert data.clock_steps == sc.steps + 1
    assert [e.kind for e in data.events if e.kind != "node_counts"] == ["run_started", "run_ended"]
    # and what each simulated process counted: the plant, and the fault-free vessels as one group
    assert sorted(e.detail["node"] for e in data.events if e.kind == "node_counts") == ["plant", "vessel-1-2-3"]


def test_every_message_validates_against_its_channel_schema(paper_run):
    _, _, path, _ = paper_run
    with open(path, "rb") as f:
        reader = make_reader(f)
        validators = {}
        seen = {}
        for schema, ch, msg in reader.iter_messages():
            if seen.get(ch.topic, 0) >= 50:  # a sample of every channel, from the start
                continue
            seen[ch.topic] = seen.get(ch.topic, 0) + 1
            v = validators.get(schema.id)
            if v is None:
                s = json.loads(schema.data)
                jsonschema.Draft202012Validator.check_schema(s)
                v = validators[schema.id] = jsonschema.Draft202012Validator(s)
            v.validate(json.loads(msg.data))
    # state/cmd/guidance per ship, clock, events (and the vessels' counts on their first ship's events);
    # Foxglove: a pose per ship, the frames, the scene
    assert set(seen) == ({f"ship/{i}/{k}" for i in (1, 2, 3) for k in ("state", "cmd", "guidance")}
                         | {"clock", "events", "ship/1/events", "foxglove/tf", "foxglove/scene"}
                         | {f"foxglove/ship/{i}/pose" for i in (1, 2, 3)})


def test_fleet_run_and_report_agree(tmp_path):
    out = tmp_path / "runs"
    p = subprocess.run([sys.executable, "-m", "launch.cli", "run", "--engine", "inprocess", "--duration", "30",
                        "--out", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr
    (run_dir,) = list(out.iterdir())
    summary = json.loads((run_dir / "summary.json").read_text())
    rep = subprocess.run([sys.executable, "-m", "launch.cli", "report", str(run_dir / "run.mcap"), "--json"],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert rep.returncode == 0, rep.stderr
    recomputed = json.loads(rep.stdout)
    assert recomputed["steps"] == summary["steps"] == 3000
    assert recomputed["messages"] == summary["messages"] and recomputed["completed"] is summary["completed"] is True
    for a, b in zip(summary["ships"], recomputed["ships"], strict=True):
        assert a == b
    table = subprocess.run([sys.executable, "-m", "launch.cli", "report", str(run_dir / "run.mcap")],
                           capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert "in formation (0.1 m)" in table.stdout and table.stdout.count("member throughout") == 3
    # the attachment records what was run, override included
    data = read_run(run_dir / "run.mcap")
    assert data.scenario.timing.duration == 30.0
