"""Scale: 30 ships with one process each, 100 ships grouped K per process; still byte-exact."""

import pytest
from fleetrun import ROOT, assert_same_bytes, fleet, inprocess_bytes, run_dir, summary

from fleet.scenario_toml import load_scenario


@pytest.mark.parametrize("name, per_process, processes", [("thirty_ships", 1, 30), ("hundred_ships", 25, 4)])
def test_large_fleet_runs_distributed_and_matches_inprocess(tmp_path, name, per_process, processes):
    f = ROOT / "scenarios" / f"{name}.toml"
    fleet("run", str(f), "--duration", "1", "--vessels-per-process", str(per_process), "--out", str(tmp_path),
          "--quiet", "--run-name", name, timeout=300)
    d = run_dir(tmp_path)
    s = summary(d)
    vessels = {k: v for k, v in s["pids"].items() if k.startswith("vessel-")}
    assert len(vessels) == processes and len(set(vessels.values())) == processes
    sc, _ = load_scenario(f)
    assert_same_bytes(d / "run.mcap", inprocess_bytes(sc, name, 100), name, sc.ship_ids)
