"""Strategic path following: what the leader costs, measured side by side in one run.

    .venv/bin/python bench/bench_leader.py [--quick]

Lockstep steps/s of the paper's case with trajectory tracking (no leader) and with path following
(a leader process, one more hop per step: feedback(k-1) -> leader(k), in parallel with the plant's
own barrier), alternated so that both see the same machine; and realtime latency with the leader.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from bench_distributed import fleet_run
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
    res: dict[str, list] = {"tracking": [], "path following": []}
    with tempfile.TemporaryDirectory() as d:
        files = {"tracking": scenario_file(d, False), "path following": scenario_file(d, True)}
        for _ in range(reps):
            for name, f in files.items():
                res[name].append(fleet_run(f, duration)["steps_per_s"])
        tt, pf = median_of(res["tracking"]), median_of(res["path following"])
        report(f"lockstep, paper case, {duration:g} s (medians of {reps})", [
            ("trajectory tracking (no leader)", f"{tt:.0f} steps/s"),
            ("path following (leader process)", f"{pf:.0f} steps/s"),
            ("leader's cost", f"{100 * (1 - pf / tt):.1f} % of the steps/s"),
        ])
        rt = [fleet_run(files["path following"], duration, "--mode", "realtime")["timing"] for _ in range(reps)]
        p50, p99 = (median_of([t["latency_ms"][q] for t in rt]) for q in ("p50", "p99"))
        report(f"realtime with the leader, 3 ships (medians of {reps})", [
            ("state -> command latency p50", f"{p50:.3f} ms"), ("p99", f"{p99:.3f} ms"),
            ("late steps", f"{median_of([100 * t['late_share'] for t in rt]):.3f} %"),
        ])


if __name__ == "__main__":
    main()
