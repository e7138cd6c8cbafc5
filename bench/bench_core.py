"""Core numerics and the in-process engine, measured side by side in one run.

    .venv/bin/python bench/bench_core.py
"""

from __future__ import annotations

import tempfile

import numpy as np
from common import ROOT, best_of, report

from fleet.law import controller_step, initial_state, split
from fleet.model import CYBERSHIP_II
from fleet.scenario_toml import load_scenario
from launch.inprocess import run_inprocess
from launch.runinfo import run_metadata
from logging_tools.mcap_io import RunWriter
from plant.core import PlantCore
from plant.integrator import rk4_step


def main() -> None:
    sc, text = load_scenario(ROOT / "scenarios" / "paper.toml")
    N = 5000
    # Bare step functions.
    x1 = np.array([[3.0, -7.0, 0.3, 0.1, 0.0, 0.0]])
    tau1 = np.array([[1.0, 0.5, 0.1]])
    b = sc.b()
    t_ship = best_of(lambda: [rk4_step(CYBERSHIP_II, x1, tau1, b, 0.01) for _ in range(N)]) / N
    ctl = sc.controller_of(1)
    st0 = initial_state(ctl, sc.ships[0].eta0)
    eta, nu = sc.ships[0].eta0, (0.1, 0.0, 0.0)
    t_ctl = best_of(lambda: [controller_step(ctl, st0, eta, nu) for _ in range(N)]) / N

    # The case study: bare loop (plant + controllers, no messages) against the engine (messages
    # encoded, decoded and recorded to MCAP), same steps.
    steps = 20000

    def bare() -> None:
        plant = PlantCore(sc)
        ctls = [sc.controller_of(s) for s in sc.ship_ids]
        sts = [initial_state(c, tuple(plant.x[i, :3])) for i, c in enumerate(ctls)]
        for _ in range(steps + 1):
            for i, c in enumerate(ctls):
                row = plant.x[i].tolist()
                tau, _, sts[i] = controller_step(c, sts[i], tuple(row[:3]), tuple(row[3:]))
                plant.tau[i] = tau
            plant.advance()

    def engine() -> None:
        with tempfile.TemporaryDirectory() as d:
            w = RunWriter(f"{d}/run.mcap", text, run_metadata(sc, "bench", "inprocess", "lockstep"))
            run_inprocess(sc, "bench", lambda k, data, ns: w.write(k, data, ns, ns), progress=False)
            w.close()

    def engine_no_sink() -> None:
        run_inprocess(sc, "bench", lambda k, data, ns: None, progress=False)

    t_bare = best_of(bare, 2)
    t_msgs = best_of(engine_no_sink, 2)
    t_engine = best_of(engine, 2)

    # 100 ships: the in-process engine (the fleet's law once per step on arrays, bit for bit the
    # per-vessel float law; messages encoded, then recorded or not) and the bare numerics (plant and
    # law on arrays, no messages), same steps. The first step's collaborator projection (about 2 ms
    # per ship, once per run) is in every figure.
    sc100, text100 = load_scenario(ROOT / "scenarios" / "hundred_ships.toml")
    steps100 = 1000

    def engine100(record: bool) -> None:
        with tempfile.TemporaryDirectory() as d:
            w = RunWriter(f"{d}/run.mcap", text100, run_metadata(sc100, "bench", "inprocess", "lockstep"))
            sink = (lambda k, data, ns: w.write(k, data, ns, ns)) if record else (lambda k, data, ns: None)
            run_inprocess(sc100, "bench", sink, steps=steps100, progress=False)
            w.close()

    def vector100() -> None:
        plant = PlantCore(sc100)
        ctlv = sc100.controller()
        st = initial_state(ctlv, split(plant.x[:, :3]))
        for _ in range(steps100 + 1):
            tau, _, st = controller_step(ctlv, st, split(plant.x[:, :3]), split(plant.x[:, 3:]))
            plant.tau[:] = np.stack(tau, axis=-1)
            plant.advance()

    t_e100 = best_of(lambda: engine100(True), 2)
    t_m100 = best_of(lambda: engine100(False), 2)
    t_v100 = best_of(vector100, 2)
    sim100 = steps100 * sc100.timing.dt
    report("core numerics and in-process engine", [
        ("RK4 ship-step (1 ship, floats)", f"{t_ship * 1e6:8.1f} us"),
        ("controller step (1 vessel, floats)", f"{t_ctl * 1e6:8.1f} us"),
        ("case study 200 s, bare step loop", f"{t_bare:8.2f} s  ({200 / t_bare:5.1f}x real time)"),
        ("case study 200 s, engine (messages encoded, no sink)", f"{t_msgs:8.2f} s  ({200 / t_msgs:5.1f}x real time)"),
        ("case study 200 s, in-process engine + MCAP", f"{t_engine:8.2f} s  ({200 / t_engine:5.1f}x real time)"),
        ("engine overhead over bare step functions", f"{t_msgs / t_bare:8.2f}x  (goal < 1.5x)"),
        ("engine + MCAP recording over bare step functions", f"{t_engine / t_bare:8.2f}x"),
        ("100 ships, in-process engine + MCAP (goal >= 10x)", f"{sim100 / t_e100:8.2f}x real time"),
        ("100 ships, in-process engine, messages, no sink", f"{sim100 / t_m100:8.2f}x real time"),
        ("100 ships, plant + law on arrays, numerics only", f"{sim100 / t_v100:8.2f}x real time"),
        ("100 ships, engine (no sink) over bare numerics", f"{t_m100 / t_v100:8.2f}x"),
    ])


if __name__ == "__main__":
    main()
