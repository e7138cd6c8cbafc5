"""Sweep throughput, side by side in one run: the same runs as a plain loop in one process, on a
multiprocessing pool, and through `fleet sweep` on its local Dask cluster; and the cost of a run
with its MCAP recorded against one without.

    .venv/bin/python bench/bench_sweep.py [--runs 24] [--duration 20] [--workers N]

The pool and the loop run `launch.sweep.run_one`, the sweep's own task, so all three do the same
work; the sweep's figure leaves out its cluster's start (reported apart) but keeps everything
else: the CLI, submitting, results.csv row by row, summary.json and sweep.svg.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import ROOT, report

from fleet.sweep import load_sweep
from launch.sweep import run_one

SWEEP = """
name = "bench"
base = "{base}"
samples = {runs}
seed = 2
duration = {duration}

[[random]]
field = "ships[*].eta0"
low = [-20.0, -20.0, -3.14159]
high = [20.0, 20.0, 3.14159]

[[random]]
field = "disturbance.from_deg"
low = 0.0
high = 360.0
"""


def _task(args: tuple[int, str]) -> dict:
    return run_one(args[0], args[1], "none", None)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=24)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "bench.toml"
        f.write_text(SWEEP.format(base=ROOT / "scenarios" / "paper.toml", runs=a.runs, duration=a.duration))
        sweep = load_sweep(f)
        jobs = [(r.run_id, r.text) for r in sweep.runs]
        load0 = os.getloadavg()[0]

        t0 = time.perf_counter()
        loop_rows = [_task(j) for j in jobs]
        t_loop = time.perf_counter() - t0

        with mp.get_context("spawn").Pool(a.workers) as pool:
            pool.map(_task, jobs[: a.workers])  # started and warm, as the sweep's figure leaves its start out
            t0 = time.perf_counter()
            pool_rows = list(pool.imap_unordered(_task, jobs, chunksize=1))
            t_pool = time.perf_counter() - t0

        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "launch.cli", "sweep", str(f), "--workers", str(a.workers),
                            "--out", str(Path(d) / "runs")], capture_output=True, text=True, cwd=ROOT)
        t_cli = time.perf_counter() - t0
        if p.returncode != 0:
            raise SystemExit(p.stdout + p.stderr)
        summary = json.loads((Path(d) / "runs" / "bench" / "summary.json").read_text())
        t_sweep = summary["wall_time_s"] - summary["cluster_start_s"]

        # recorded against not: the same runs in this process
        n_rec = min(6, a.runs)
        t0 = time.perf_counter()
        for j in jobs[:n_rec]:
            run_one(j[0], j[1], "none", None)
        t_none = (time.perf_counter() - t0) / n_rec
        t0 = time.perf_counter()
        for j in jobs[:n_rec]:
            run_one(j[0], j[1], "all", str(Path(d) / "rec"))
        t_all = (time.perf_counter() - t0) / n_rec
        mb = sum(p.stat().st_size for p in (Path(d) / "rec").glob("*/run.mcap")) / n_rec / 1e6
        load1 = os.getloadavg()[0]

    same = {r["run_id"]: r["settle_s"] for r in loop_rows} == {r["run_id"]: r["settle_s"] for r in pool_rows}
    n = a.runs
    report(f"sweep throughput: {n} runs of the paper's fleet, {a.duration:g} s each, {a.workers} workers, "
           f"{os.cpu_count()} cores (load average {load0:.1f} before, {load1:.1f} after)", [
               ("plain loop, one process", f"{n / t_loop:6.2f} runs/s  ({t_loop:.1f} s)"),
               (f"multiprocessing pool ({a.workers})", f"{n / t_pool:6.2f} runs/s  ({t_pool:.1f} s)"),
               (f"fleet sweep, local cluster ({a.workers})", f"{n / t_sweep:6.2f} runs/s  ({t_sweep:.1f} s; cluster "
                f"start {summary['cluster_start_s']:.1f} s, whole command {t_cli:.1f} s)"),
               ("sweep / pool", f"{t_pool / t_sweep:6.2f}x  (goal >= 0.9)"),
               ("sweep / plain loop", f"{t_loop / t_sweep:6.2f}x  (goal >= 1.8 on 2 cores)"),
               ("loop and pool rows equal", str(same)),
           ])
    report("per-run cost of recording (in one process)", [
        ("--record none", f"{1000 * t_none:7.0f} ms a run"),
        ("--record all", f"{1000 * t_all:7.0f} ms a run  ({t_all / t_none:.2f}x, {mb:.1f} MB MCAP a run)"),
    ])


if __name__ == "__main__":
    main()
