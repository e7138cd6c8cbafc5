"""Strategic path following: what the leader costs, measured side by side in one run.

    .venv/bin/python bench/bench_leader.py [--quick]

Lockstep steps/s of the paper's case with trajectory tracking (no leader) and with path following
(a leader process, one more hop per step: feedback(k-1) -> leader(k), in parallel with the plant's
own barrier), and the bare Zenoh floor (bench/floor.py) without and with the same hop, with the
message sizes of the path-following recording; all four alternated so that they see the same
machine. Then realtime latency with the leader. The simulator runs with its defaults
(authenticated client nodes), the floor with client nodes on an open hub.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

from bench_distributed import fleet_run, floor_run
from common import ROOT, median_of, report

PF = '\n[formation]\nstrategy = "path_following"\n'


def scenario_file(d: str, path_following: bool) -> str:
    text = (ROOT / "scenarios" / "paper.toml").read_text()
    f = Path(d) / ("pf.toml" if path_following else "tt.toml")
    f.write_text(text + (PF if path_following else ""))
    return str(f)


def main() -> None:
    quick = "--quick" in sys.argv
    reps, duration = (1, 10.0) if quick else (3, 30.0)
    steps = int(round(duration / 0.01))
    names = ("floor", "floor + leader hop", "tracking", "path following")
    res: dict[str, list[float]] = {n: [] for n in names}
    sizes: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as d:
        files = {"tracking": scenario_file(d, False), "path following": scenario_file(d, True)}
        for _ in range(reps):
            run = fleet_run(files["path following"], duration, sizes=not sizes)
            sizes = sizes or run["sizes"]
            res["path following"].append(run["steps_per_s"])
            res["tracking"].append(fleet_run(files["tracking"], duration)["steps_per_s"])
            res["floor"].append(floor_run(3, steps, sizes=sizes))
            res["floor + leader hop"].append(floor_run(3, steps, with_leader=True, sizes=sizes))
        med = {n: median_of(v) for n, v in res.items()}
        fl, fh, tt, pf = (med[n] for n in names)
        report(f"lockstep, paper case, 3 ships, {steps} steps (medians of {reps}; load average "
               f"{os.getloadavg()[0]:.1f} at the end)", [
            ("floor, no leader", f"{fl:6.0f} steps/s"),
            ("floor + leader hop", f"{fh:6.0f} steps/s  the hop costs {100 * (1 - fh / fl):.1f} % of the steps/s"),
            ("simulator, trajectory tracking", f"{tt:6.0f} steps/s  {tt / fl:.2f} of its floor"),
            ("simulator, path following", f"{pf:6.0f} steps/s  {pf / fh:.2f} of its floor"),
            ("leader's cost", f"{100 * (1 - pf / tt):.1f} % of the steps/s (goal <= 25 %)"),
            ("each run", "; ".join(f"{n} " + ", ".join(f"{x:.0f}" for x in res[n]) for n in names)),
            ("message sizes (bytes, medians)", ", ".join(f"{k} {v}" for k, v in sorted(sizes.items()))),
        ])
        rt = [fleet_run(files["path following"], duration, "--mode", "realtime")["timing"] for _ in range(reps)]
        p50, p99 = (median_of([t["latency_ms"][q] for t in rt]) for q in ("p50", "p99"))
        report(f"realtime with the leader, 3 ships (medians of {reps})", [
            ("state -> command latency p50", f"{p50:.3f} ms"), ("p99", f"{p99:.3f} ms"),
            ("late steps", f"{median_of([100 * t['late_share'] for t in rt]):.3f} %"),
        ])


if __name__ == "__main__":
    main()
