"""What the sea and the sensors would cost the in-process engine, measured side by side in one run
before they are wired in: the paper's bare step loop (plant and the three vessels' law, no
messages) as it is, and the same loop with the pure layer of fleet.sea on (the current through
the relative-velocity RK4, wind with gusts and waves added to tau, every vessel reading a noisy
measurement), for 3 and 100 ships. The issue's goal for the wired engine: at least 0.7x.

    .venv/bin/python bench/bench_sea.py [--quick]
"""

from __future__ import annotations

import sys

import numpy as np
from common import ROOT, best_of, numerics_loop, report

from fleet import sea
from fleet.law import controller_step, initial_state, split
from fleet.scenario_toml import load_scenario
from fleet.sea_spec import CurrentSpec, SeaSpec, SensorSpec, WaveSpec, WindSpec, sea_models, sensor_model
from plant.core import PlantCore

SEA = SeaSpec(seed=1, current=CurrentSpec(speed=0.05, direction_deg=45.0, mu=0.01, sigma=0.01, direction_sigma_deg=5),
              wind=WindSpec(speed=1.0, from_deg=20.0, gust_sigma=0.2, gust_tau=5.0),
              waves=WaveSpec(height=0.02, period=1.2, from_deg=10.0))
SENSORS = SensorSpec(seed=1, position_sigma=0.01, heading_sigma=0.005, velocity_sigma=0.005, yaw_rate_sigma=0.002)


def loops(scenario: str, steps: int):
    sc, _ = load_scenario(ROOT / "scenarios" / scenario)
    dt, ids = sc.timing.dt, sc.ship_ids
    p = PlantCore(sc).model

    def bare() -> None:
        numerics_loop(sc, steps)

    def with_sea() -> None:
        plant = PlantCore(sc)
        ctl = sc.controller()
        st = initial_state(ctl, split(plant.x[:, :3]))
        water = sea.Sea(sea_models(SEA, [s.model for s in sc.ships]), SEA.seed, ids, dt)
        sensors, normals = sensor_model(SENSORS, dt, ids), sea.ShipNormals(SENSORS.seed, "sensors", ids)
        b = plant.b
        x = plant.x.copy()  # (x, y, psi, u_r, v_r, r): relative to the water
        held = None
        no_drop = np.zeros(len(ids), dtype=bool)
        for step in range(steps + 1):
            vc = water.water(x[:, 0], x[:, 1])
            nu = np.stack(sea.ground_from_relative(x[:, 2], tuple(x[:, 3:].T), vc), axis=1)
            held, _ = sea.measure(sensors, held, step, x[:, :3], nu, normals, no_drop)
            eta_m, nu_m = sea.seen(sensors, held, step, dt)
            tau, _, st = controller_step(ctl, st, split(eta_m), split(nu_m))
            X, Y, N = water.loads(x[:, 2], nu[:, 0], nu[:, 1])
            total = (tau[0] + X, tau[1] + Y, tau[2] + N)
            x = sea.rk4_relative_rows(p, x, total, b, vc, dt)
            water.advance()

    return bare, with_sea, steps * dt


def main() -> None:
    quick = "--quick" in sys.argv
    rows = []
    for scenario, steps in (("paper.toml", 2000 if quick else 10000), ("hundred_ships.toml", 200 if quick else 1000)):
        bare, with_sea, sim = loops(scenario, steps)
        t_bare = best_of(bare, 2 if quick else 3)
        t_sea = best_of(with_sea, 2 if quick else 3)
        rows += [(f"{scenario}: bare step loop", f"{t_bare:7.2f} s ({sim / t_bare:6.1f}x real time)"),
                 (f"{scenario}: with current, wind, waves, sensors", f"{t_sea:7.2f} s ({sim / t_sea:6.1f}x real time)"),
                 (f"{scenario}: speed kept (goal >= 0.7)", f"{t_bare / t_sea:7.2f}x")]
    report("the sea's pure layer in the bare step loop (best of repeats, side by side)", rows)


if __name__ == "__main__":
    main()
