"""Sweep throughput, side by side in one run: the same runs as a plain loop in one process, on a
multiprocessing pool, and through `fleet sweep` on its local Dask cluster; and the cost of a run
with its MCAP recorded against one without.

    .venv/bin/python bench/bench_sweep.py [--runs 24] [--duration 20] [--workers N] [--rounds 3]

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
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "bench.toml"
        f.write_text(SWEEP.format(base=ROOT / "scenarios" / "paper.toml", runs=a.runs, duration=a.duration))
        sweep = load_sweep(f)
        jobs = [(r.run_id, r.text) for r in sweep.runs]
        load0 = os.getloadavg()[0]

        t_loop, t_pool, t_sweep, t_cluster, t_cli = [], [], [], [], []
        with mp.get_context("spawn").Pool(a.workers) as pool:
            pool.map(_task, jobs[: a.workers])  # started and warm, as the sweep's figure leaves its start out
            for k in range(a.rounds):  # interleaved rounds: on a shared machine the load moves between them
                t0 = time.perf_counter()
                loop_rows = [_task(j) for j in jobs]
                t_loop.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                pool_rows = list(pool.imap_unordered(_task, jobs, chunksize=1))
                t_pool.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                p = subprocess.run([sys.executable, "-m", "launch.cli", "sweep", str(f), "--workers", str(a.workers),
                                    "--out", str(Path(d) / f"runs{k}")], capture_output=True, text=True, cwd=ROOT)
                t_cli.append(time.perf_counter() - t0)
                if p.returncode != 0:
                    raise SystemExit(p.stdout + p.stderr)
                summary = json.loads((Path(d) / f"runs{k}" / "bench" / "summary.json").read_text())
                t_sweep.append(summary["wall_time_s"] - summary["cluster_start_s"])
                t_cluster.append(summary["cluster_start_s"])

        # recorded against not: the same runs in this process
        n_rec = min(6, a.runs)
        t_none = t_all = 0.0
        for j in jobs[:n_rec]:  # alternated, run by run
            t0 = time.perf_counter()
            run_one(j[0], j[1], "none", None)
            t_none += time.perf_counter() - t0
            t0 = time.perf_counter()
            run_one(j[0], j[1], "all", str(Path(d) / "rec"))
            t_all += time.perf_counter() - t0
        t_none /= n_rec
        t_all /= n_rec
        mb = sum(p.stat().st_size for p in (Path(d) / "rec").glob("*/run.mcap")) / n_rec / 1e6
        load1 = os.getloadavg()[0]

    same = {r["run_id"]: r["settle_s"] for r in loop_rows} == {r["run_id"]: r["settle_s"] for r in pool_rows}
    n = a.runs
    lo, po, sw = min(t_loop), min(t_pool), min(t_sweep)

    def each(ts: list[float]) -> str:
        return ", ".join(f"{x:.1f}" for x in ts)

    report(f"sweep throughput: {n} runs of the paper's fleet, {a.duration:g} s each, {a.workers} workers, "
           f"{os.cpu_count()} cores, best of {a.rounds} interleaved rounds (load average {load0:.1f} before, "
           f"{load1:.1f} after)", [
               ("plain loop, one process", f"{n / lo:6.2f} runs/s  (rounds: {each(t_loop)} s)"),
               (f"multiprocessing pool ({a.workers})", f"{n / po:6.2f} runs/s  (rounds: {each(t_pool)} s)"),
               (f"fleet sweep, local cluster ({a.workers})", f"{n / sw:6.2f} runs/s  (rounds: {each(t_sweep)} s; "
                f"cluster start {each(t_cluster)} s; whole command {each(t_cli)} s)"),
               ("sweep / pool", f"{po / sw:6.2f}x  (goal >= 0.9)"),
               ("sweep / plain loop", f"{lo / sw:6.2f}x  (goal >= 1.8 on 2 cores)"),
               ("loop and pool rows equal", str(same)),
           ])
    report("per-run cost of recording (in one process)", [
        ("--record none", f"{1000 * t_none:7.0f} ms a run"),
        ("--record all", f"{1000 * t_all:7.0f} ms a run  ({t_all / t_none:.2f}x, {mb:.1f} MB MCAP a run)"),
    ])


if __name__ == "__main__":
    main()
