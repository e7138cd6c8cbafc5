"""The run's picture (`run.svg`), side by side in one run: the case study and 100 ships, drawn with
the label placement `logging_tools.figure` uses (every candidate against every box at once, the
nearest-track test against all tracks in one call) and with the scalar placement it replaced (one
box and one candidate at a time, every place sorted by its nearest track first), which this file
keeps as the baseline. Both must give the same SVG bytes; the script checks it.

    .venv/bin/python bench/bench_figure.py [--quick]
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from common import ROOT, report

from fleet.scenario_toml import load_scenario
from launch.inprocess import run_inprocess
from launch.runinfo import run_metadata
from logging_tools import figure
from logging_tools.mcap_io import RunWriter, read_run


def scalar_free_spot(candidates: list, text: str, size: float, panel: tuple, taken: list, segs: np.ndarray,
                     prefer: object = None) -> tuple | None:
    for x, y, anchor in candidates:
        b = figure.text_box(x, y, size, text, anchor)
        if figure.inside(b, panel) and not any(figure.overlaps(b, t) for t in taken) and not figure.crosses(b, segs):
            return x, y, anchor, b
    return None


def scalar_label_spot(places: list, text: str, size: float, panel: tuple, taken: list, segs: np.ndarray,
                      prefer: object = None) -> tuple:
    if prefer is not None:  # the places nearer their own track first, as the scalar code sorted them
        places = sorted(places, key=lambda q: not prefer(figure.text_box(q[0], q[1], size, text, q[2])))
    x, y, _ = places[0]
    x0, y0, w, h = panel
    gx, gy = np.meshgrid(np.arange(x0, x0 + w, 6.0), np.arange(y0 + 12, y0 + h, 6.0))
    order = np.argsort(np.hypot(gx - x, gy - y), axis=None)
    grid = [(float(gx.flat[i]), float(gy.flat[i]), a) for i in order for a in ("start", "end")]
    none = np.zeros((0, 4))
    for cands, curves in ((places, segs), (grid, segs), (places, none), (grid, none)):
        spot = scalar_free_spot(cands, text, size, panel, taken, curves)
        if spot is not None:
            return spot
    return (*grid[0], figure.text_box(grid[0][0], grid[0][1], size, text, grid[0][2]))


class ScalarNearest:
    def __init__(self, tracks: dict):
        self.tracks = tracks

    def is_own(self, b: tuple, own: int) -> bool:
        c = ((b[0] + b[2]) / 2, (b[1] + b[3]) / 2)
        d = {k: float(np.hypot(*(tr - c).T).min()) for k, tr in self.tracks.items()}
        return d[own] == min(d.values())


@contextlib.contextmanager
def scalar_placement() -> Iterator[None]:
    saved = figure.free_spot, figure.label_spot, figure.NearestTrack
    figure.free_spot, figure.label_spot, figure.NearestTrack = scalar_free_spot, scalar_label_spot, ScalarNearest
    try:
        yield
    finally:
        figure.free_spot, figure.label_spot, figure.NearestTrack = saved


def recorded(name: str, duration: float | None, d: Path) -> object:
    import msgspec

    sc, text = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    if duration is not None:
        sc = msgspec.structs.replace(sc, timing=msgspec.structs.replace(sc.timing, duration=duration))
    path = d / f"{name}.mcap"
    w = RunWriter(path, text, run_metadata(sc, "bench", "inprocess", "lockstep"))
    run_inprocess(sc, "bench", lambda k, data, ns: w.write(k, data, ns, ns), progress=False)
    w.close()
    return read_run(path, kinds=figure.KINDS)


def main() -> None:
    quick = "--quick" in sys.argv
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        runs = {"case study, 3 ships, 200 s": recorded("paper", 40.0 if quick else None, d),
                "hundred_ships, 100 ships, 1 s": recorded("hundred_ships", 1.0, d)}
        rows = []
        for label, data in runs.items():
            t0 = time.perf_counter()
            new = figure.run_svg(data)
            t_new = time.perf_counter() - t0
            with scalar_placement():
                t0 = time.perf_counter()
                old = figure.run_svg(data)
                t_old = time.perf_counter() - t0
            assert new == old, f"{label}: the two placements drew different pictures"
            rows.append((label, f"{t_new:.2f} s now, {t_old:.2f} s scalar: {t_old / t_new:.1f}x faster, "
                                "the same bytes"))
    report(f"the run's picture (load average {os.getloadavg()[0]:.1f})", rows)


if __name__ == "__main__":
    main()
