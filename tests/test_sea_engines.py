"""The sea in both engines: the distributed lockstep fleet (real processes, real Zenoh) and the
in-process engine give the same run, to the last byte of every state, command and guidance message,
with every sea model on (a varying current with shear, gusty wind, waves)."""

from __future__ import annotations

import json

import pytest
from fleetrun import ROOT, assert_same_bytes, fleet, inprocess_bytes, run_dir, summary

from fleet.scenario_toml import load_scenario

SEA = ROOT / "scenarios" / "sea" / "paper_sea.toml"
DURATION = 1.5  # s: 150 lockstep steps, every process drawn from at each


@pytest.mark.timeout(600)
def test_distributed_lockstep_equals_inprocess_in_every_byte_with_every_sea_model_on(tmp_path):
    sc, _ = load_scenario(str(SEA))
    assert sc.sea.current.sigma > 0 and sc.sea.current.shear != 0 and sc.sea.wind.gust_sigma > 0
    assert sc.sea.waves is not None
    fleet("run", str(SEA), "--duration", str(DURATION), "--out", str(tmp_path / "runs"), "--quiet",
          "--run-name", "sea")
    d = run_dir(tmp_path / "runs")
    steps = round(DURATION / sc.timing.dt)
    sent = inprocess_bytes(sc, "sea", steps)
    got = assert_same_bytes(d / "run.mcap", sent, "sea", sc.ship_ids)
    for s in sc.ship_ids:
        states = got[f"fleet/sea/ship/{s}/state"]
        assert len(states) == steps + 1
        first, last = json.loads(states[0]), json.loads(states[-1])
        assert "b_env" in first and "current" in first and first["b_env"] != last["b_env"]
    assert summary(d)["completed"]
