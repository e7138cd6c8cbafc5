"""Scale: 30 ships with one process each, 100 ships grouped K per process; still byte-exact."""

import pytest
from fleetrun import ROOT, assert_same_bytes, fleet, inprocess_bytes, run_dir, summary

from fleet.scenario_toml import load_scenario

# A lockstep vessel later than the deadline is marked stale for the step (its own tests: test_faults),
# which changes the run. Here 25 ships share a process and 30 processes share two cores: on a loaded
# machine a first step can take longer than the default 0.5 s, so the scale runs wait up to 20 s.
PATIENT = "[timing]\ndeadline_ms = 20000.0\n"


@pytest.mark.parametrize("name, per_process, processes", [("thirty_ships", 1, 30), ("hundred_ships", 25, 4)])
def test_large_fleet_runs_distributed_and_matches_inprocess(tmp_path, name, per_process, processes):
    text = (ROOT / "scenarios" / f"{name}.toml").read_text()
    assert text.count("[timing]\n") == 1
    f = tmp_path / f"{name}.toml"
    f.write_text(text.replace("[timing]\n", PATIENT))
    fleet("run", str(f), "--duration", "1", "--vessels-per-process", str(per_process), "--out", str(tmp_path),
          "--quiet", "--run-name", name, timeout=300)
    d = run_dir(tmp_path)
    s = summary(d)
    assert s["plant"]["stale_commands"] == 0 and "timing" not in s, s.get("timing")
    vessels = {k: v for k, v in s["pids"].items() if k.startswith("vessel-")}
    assert len(vessels) == processes and len(set(vessels.values())) == processes
    sc, _ = load_scenario(f)
    assert sc.timing.deadline_ms == 20000.0
    assert_same_bytes(d / "run.mcap", inprocess_bytes(sc, name, 100), name, sc.ship_ids)
