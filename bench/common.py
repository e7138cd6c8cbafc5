"""Benchmark helpers: timing with repeats, side-by-side ratios, a results table."""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def best_of(fn: Callable[[], object], repeats: int = 5, clock: Callable[[], float] = time.perf_counter) -> float:
    """Minimum time of `repeats` calls (the least disturbed by a noisy machine): wall time, or another
    `clock` (time.process_time: this process's CPU time)."""
    times = []
    for _ in range(repeats):
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return min(times)


def median_of(values: list[float]) -> float:
    return statistics.median(values)


def report(title: str, rows: list[tuple[str, str]]) -> None:
    print(f"\n== {title}")
    w = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"  {name:<{w}}  {value}", flush=True)


def numerics_loop(sc: object, steps: int) -> None:
    """The plant and the law on arrays for `steps` steps, no messages: the numerics-only floor the
    recording and the sea benchmarks are measured against."""
    import numpy as np

    from fleet.law import controller_step, initial_state, split
    from plant.core import PlantCore

    plant = PlantCore(sc)
    ctl = sc.controller()
    st = initial_state(ctl, split(plant.x[:, :3]))
    for _ in range(steps + 1):
        tau, _, st = controller_step(ctl, st, split(plant.x[:, :3]), split(plant.x[:, 3:]))
        plant.tau[:] = np.stack(tau, axis=-1)
        plant.advance()
