"""The underactuated controller's cost per step against the fully actuated law's, side by side in one
run, in-process: the bare controller step on one vessel, and a vessel's whole answer (the law, its
telemetry and the messages) along a closed loop. Target: at most 1.5x.

    .venv/bin/python bench/bench_underactuated.py
"""

from __future__ import annotations

from common import ROOT, best_of, report

from fleet import law_underactuated as ua
from fleet.law import controller_step, initial_state
from fleet.scenario_toml import load_scenario
from fleet.vessel import VesselCore
from plant.core import PlantCore

TARGET = 1.5


def loop_cost(sc, steps: int) -> float:
    """Seconds per vessel answer along `steps` steps of the closed loop (plant stepped outside the clock)."""
    import time

    plant = PlantCore(sc)
    vessels = VesselCore(sc, sc.ship_ids)
    spent = 0.0
    for _ in range(steps):
        states = plant.states()
        t0 = time.perf_counter()
        cmds, _ = vessels.answer(states)
        spent += time.perf_counter() - t0
        plant.apply_all([c.tau for c in cmds])
        plant.advance()
    return spent / (steps * len(sc.ship_ids))


def main() -> None:
    full, _ = load_scenario(ROOT / "scenarios" / "paper.toml")
    under, _ = load_scenario(ROOT / "scenarios" / "otter" / "sinusoid_force_course_minus_sideslip.toml")
    N = 5000
    c_full, c_under = full.controller_of(1), under.controller_of(1)
    s_full = initial_state(c_full, full.ships[0].eta0)
    s_under = ua.initial_state(c_under, under.ships[0].eta0, (0.0, 0.0, 0.0))
    nu = (0.3, 0.02, 0.01)
    t_full = best_of(lambda: [controller_step(c_full, s_full, full.ships[0].eta0, nu) for _ in range(N)]) / N
    t_under = best_of(lambda: [ua.controller_step(c_under, s_under, under.ships[0].eta0, nu) for _ in range(N)]) / N
    steps = 3000
    l_full = min(loop_cost(full, steps) for _ in range(3))
    l_under = min(loop_cost(under, steps) for _ in range(3))
    report("underactuated controller vs the fully actuated law, per vessel step (best of repeats)", [
        ("controller_step, fully actuated (Cybership II)", f"{t_full * 1e6:8.1f} us"),
        ("controller_step, underactuated (Otter)", f"{t_under * 1e6:8.1f} us"),
        ("ratio", f"{t_under / t_full:8.2f}x  (target <= {TARGET}x)"),
        ("vessel answer in the loop, fully actuated", f"{l_full * 1e6:8.1f} us"),
        ("vessel answer in the loop, underactuated", f"{l_under * 1e6:8.1f} us"),
        ("ratio", f"{l_under / l_full:8.2f}x  (target <= {TARGET}x)"),
    ])


if __name__ == "__main__":
    main()
