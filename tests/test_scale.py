"""Scale: 30 ships with one process each, 100 ships grouped K per process; still byte-exact."""

import pytest
from fleetrun import ROOT, fleet, run_dir, summary

from fleet.scenario import load_scenario
from launch.inprocess import run_inprocess
from logging_tools.mcap_io import raw_messages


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
    sent: dict[str, list[bytes]] = {}
    run_inprocess(sc, name, lambda k, b, ns: sent.setdefault(k, []).append(b), steps=100, progress=False)
    got = raw_messages(d / "run.mcap")
    for sid in sc.ship_ids:
        for kind in ("state", "cmd", "guidance"):
            key = f"fleet/{name}/ship/{sid}/{kind}"
            assert got[key] == sent[key], key
