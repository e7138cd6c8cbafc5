"""What authentication and access control cost: the same lockstep run with an authenticated hub
(the default: client nodes, user/password, default-deny ACL), an open hub with client nodes (the
same routing without the checks) and an open hub with peer nodes (direct links, the default before
authentication), alternating in one run.

    .venv/bin/python bench/bench_auth.py [--quick]
"""

from __future__ import annotations

import sys

from bench_distributed import fleet_run
from common import median_of, report

CONFIGS = {
    "authenticated (client)": (),
    "open hub, client nodes": ("--no-auth", "--node-mode", "client"),
    "open hub, peer nodes": ("--no-auth", "--node-mode", "peer"),
}


def main() -> None:
    quick = "--quick" in sys.argv
    reps = 1 if quick else 3
    for scen, n, dur in (("paper.toml", 3, 40.0), ("ten_ships.toml", 10, 10.0)):
        res: dict[str, list[float]] = {}
        step0: dict[str, list[float]] = {}
        for _ in range(reps):
            for name, extra in CONFIGS.items():
                s = fleet_run(scen, dur, *extra)
                res.setdefault(name, []).append(s["steps_per_s"])
                step0.setdefault(name, []).append(s["time_to_step0_s"])
        on = median_of(res["authenticated (client)"])
        rows = [(name, f"{median_of(v):7.0f} steps/s (runs: {', '.join(f'{x:.0f}' for x in v)}); "
                       f"step 0 after {median_of(step0[name]):.2f} s; authenticated / this {on / median_of(v):.3f}")
                for name, v in res.items()]
        report(f"{n} ships, lockstep, {dur:g} s simulated (medians of {reps}, alternating)", rows)


if __name__ == "__main__":
    main()
