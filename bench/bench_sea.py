"""What the sea costs the in-process engine, measured side by side in one run: the whole engine
(`launch.inprocess.run_inprocess`: the plant machine, the vessels' machines, every message encoded
for a sink that keeps nothing) on a scenario as it is, and on the same scenario with every sea model
on (scenarios/sea/paper_sea.toml's [sea]: a varying current with shear through the relative-velocity
RK4, gusty wind and waves added to tau, b_env and the current on every state), for 3 and 100
ships. Off and on alternate within each repeat, best of the repeats, in this process's CPU time
(the engine is one thread; on a shared, loaded machine wall time mostly measures the others) and in
wall time beside it. The issue's goal: at least 0.7x.

    .venv/bin/python bench/bench_sea.py [--quick]
"""

from __future__ import annotations

import os
import sys
import time

from common import ROOT, report

from fleet.scenario_toml import parse_scenario
from launch.inprocess import run_inprocess

SEA_TEXT = (ROOT / "scenarios" / "sea" / "paper_sea.toml").read_text()
SEA_TABLE = SEA_TEXT[SEA_TEXT.index("\n[sea]\n"):]


def engine(text: str, steps: int):
    sc = parse_scenario(text)

    def run() -> None:
        run_inprocess(sc, "bench", lambda *_: None, steps=steps, progress=False)

    return run, steps * sc.timing.dt


def main() -> None:
    quick = "--quick" in sys.argv
    repeats = 2 if quick else 3
    rows = []
    for scenario, steps in (("paper.toml", 1000 if quick else 4000), ("hundred_ships.toml", 100 if quick else 400)):
        text = (ROOT / "scenarios" / scenario).read_text()
        off, sim = engine(text, steps)
        on, _ = engine(text + "\n" + SEA_TABLE, steps)
        best = {("off", "cpu"): float("inf"), ("on", "cpu"): float("inf"), ("off", "wall"): float("inf"),
                ("on", "wall"): float("inf")}
        for _ in range(repeats):  # side by side: off and on alternate
            for fn, which in ((off, "off"), (on, "on")):
                c0, w0 = time.process_time(), time.perf_counter()
                fn()
                best[which, "cpu"] = min(best[which, "cpu"], time.process_time() - c0)
                best[which, "wall"] = min(best[which, "wall"], time.perf_counter() - w0)
        for which, name in (("off", "in-process engine, no sea"), ("on", "with current, wind, waves")):
            c, w = best[which, "cpu"], best[which, "wall"]
            rows.append((f"{scenario}: {name}", f"{c:7.2f} s CPU ({sim / c:6.1f}x real time), {w:7.2f} s wall"))
        rows.append((f"{scenario}: speed kept (goal >= 0.7)",
                     f"{best['off', 'cpu'] / best['on', 'cpu']:7.2f}x CPU, "
                     f"{best['off', 'wall'] / best['on', 'wall']:.2f}x wall"))
    load = os.getloadavg()[0]
    report(f"the sea in the in-process engine (best of {repeats}, side by side; load {load:.1f} on "
           f"{os.cpu_count()} cores)", rows)


if __name__ == "__main__":
    main()
