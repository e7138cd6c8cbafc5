"""`fleet sweep`: the runs of a sweep file on Dask distributed, one task per whole in-process run.

The embedded default is a local cluster (one worker process per core, one thread each, on loopback,
no dashboard); `--scheduler tcp://HOST:8786` uses a running one (every worker needs fleetsim
installed, and with `--record` a file system shared with the machine running `fleet sweep`).
A worker that dies mid-task has its task run again elsewhere by the scheduler (up to Dask's
`distributed.scheduler.allowed-failures`); a task that raises is retried (RETRIES). Each row is
appended to results.csv and flushed as it arrives, keyed by run id, so a row is never lost or
written twice; summary.json is replaced atomically at the end, and on an interrupt.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import logging
import os
import signal
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import TextIO

from fleet.scenario import ScenarioError
from fleet.scenario_toml import find_scenario
from fleet.sweep import STATUSES, Sweep, SweepError, load_sweep, result_row, row_columns, summarize_rows
from launch import exitcodes
from launch.progress import StatusLine
from launch.zsession import positive_int
from logging_tools.outputs import OutputError, always, cause, write_atomic

RETRIES = 2
RECORD_MODES = ("none", "failures", "all")


def run_one(run_id: int, text: str, record: str, record_dir: str | None) -> dict:
    """One whole run (the Dask task): the drawn scenario in the in-process engine, its result row.
    With record 'all' the run writes its MCAP; with 'failures' a run that is not ok is run again with
    it (the engine is deterministic: the same run, now recorded)."""
    from fleet.scenario_toml import parse_scenario

    sc = parse_scenario(text, f"run {run_id}")
    t0 = time.perf_counter()
    row = _simulate(sc, text, run_id, record == "all", record_dir)
    if record == "failures" and row["status"] != "ok":
        _simulate(sc, text, run_id, True, record_dir)
    row["run_id"] = run_id
    row["wall_s"] = time.perf_counter() - t0
    return row


def _simulate(sc: object, text: str, run_id: int, record: bool, record_dir: str | None) -> dict:
    from fleet.messages import DivergedError
    from fleet.scenario import Scenario
    from launch.inprocess import run_inprocess
    from launch.runinfo import run_metadata
    from logging_tools.mcap_io import RunWriter, StepSink

    assert isinstance(sc, Scenario)
    run = sc.name
    writer = None
    sink = _discard
    if record and record_dir is not None:
        d = Path(record_dir) / str(run_id)
        d.mkdir(parents=True, exist_ok=True)
        # a file left here is this run's own, unfinished (its row is missing: an interrupt, or a
        # worker that died mid-run and whose task Dask runs again); the run is made again, whole
        (d / "run.mcap").unlink(missing_ok=True)
        (d / "scenario.toml").write_text(text)
        writer = RunWriter.for_scenario(d / "run.mcap", sc, text, run_metadata(sc, run, "inprocess", "lockstep"))
        sink = batched = StepSink(writer, sc.timing.dt)
    res = None
    try:
        res = run_inprocess(sc, run, sink, progress=False)
    except DivergedError as exc:  # a non-finite number, or a thrust no hull could give
        return {"status": "diverged", "error": str(exc)}
    except Exception as exc:  # noqa: BLE001 - any other failure of one run is that run's row, not the sweep's end
        return {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
    finally:
        if writer is not None:
            try:
                batched.flush()
            finally:
                if res is not None and res.recording_cut_at is not None:
                    writer.cut()  # a recorder_kill: the file as the killed recorder leaves it (as `fleet run` does)
                else:
                    writer.close()
    ids = sc.ship_ids
    return result_row(sc, res.steps, {sid: res.eta[:, i] for i, sid in enumerate(ids)},
                      {sid: (res.t, res.tau[:, i]) for i, sid in enumerate(ids)}, res.events, res.leader)


def _discard(key: str, data: bytes, ns: int) -> None:
    pass


# -- results on disk ----------------------------------------------------------------------------------

def _cell(v: object) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)  # the shortest text that reads back to the same float
    if isinstance(v, list | tuple | dict):
        return json.dumps(v)
    return " ".join(str(v).split())  # one line


def format_row(columns: list[str], row: dict) -> dict[str, str]:
    return {c: _cell(row.get(c)) for c in columns}


def read_results(path: Path, columns: list[str]) -> dict[int, dict[str, str]]:
    """The rows of an earlier (maybe interrupted) sweep, by run id; a last line cut short is dropped
    (and cut from the file, so appending goes on at a line's start)."""
    if not path.exists():
        return {}
    raw = path.read_bytes()
    if raw and not raw.endswith(b"\n"):
        raw = raw[: raw.rfind(b"\n") + 1]
        path.write_bytes(raw)
    reader = csv.DictReader(io.StringIO(raw.decode()))
    have = list(reader.fieldnames or [])
    if have and have != columns and not set(have) < set(columns):
        raise SweepError(f"{path}: its columns are not this sweep's; it holds another study")
    out = {}
    for r in reader:
        if r.get("status") in STATUSES and r.get("run_id", "").isdigit():
            out[int(r["run_id"])] = {c: r.get(c) or "" for c in columns}
    return out


def added_columns(path: Path, columns: list[str]) -> list[str]:
    """The columns of this sweep that the results file on disk lacks: a row written by an earlier
    release, before those columns existed (its other cells are the same study's, the fingerprint
    says so)."""
    if not path.exists():
        return []
    with open(path, newline="") as f:
        have = next(csv.reader(f), [])
    return [c for c in columns if have and c not in have]


def widen_results(path: Path, columns: list[str], rows: dict[int, dict[str, str]]) -> None:
    """Rewrite the results file under this sweep's header, every kept row as it was, the columns it
    lacks left empty; atomically, so an interrupted rewrite leaves the old file whole."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for run_id in sorted(rows):
        writer.writerow(rows[run_id])
    write_atomic(path, buf.getvalue(), replace=always)


# -- progress -------------------------------------------------------------------------------------------

class SweepProgress:
    """done/total, runs not ok so far, time left, on the one progress line of every long command
    (`launch.progress.StatusLine`: stderr, redrawn in place on a terminal as runs finish and every
    second; a plain line a second in a pipe, and the last)."""

    def __init__(self, total: int, done: int, stream: TextIO | None = None):
        self.total, self.start_done = total, done
        self.status = StatusLine(stream=stream)
        self.t0 = time.perf_counter()
        self.done, self.counts = done, {s: 0 for s in STATUSES}
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._tick, daemon=True)
        self.thread.start()

    def _tick(self) -> None:
        while not self.stop.wait(min(self.status.every, 1.0)):
            self.show()

    def update(self, done: int, counts: dict[str, int]) -> None:
        with self.lock:
            self.done, self.counts = done, dict(counts)
        if self.status.tty or done == self.total:
            self.show()

    def line(self) -> str:
        el = time.perf_counter() - self.t0
        new = self.done - self.start_done
        left = f"about {el / new * (self.total - self.done):.0f} s left" if new else "time left unknown yet"
        bad = ", ".join(f"{self.counts[s]} {s}" for s in STATUSES[1:] if self.counts.get(s))
        n_bad = sum(self.counts.get(s, 0) for s in STATUSES[1:])
        return f"sweep: {self.done}/{self.total} runs, {n_bad} not ok{f' ({bad})' if bad else ''}, {el:.0f} s, {left}"

    def show(self) -> None:
        with self.lock:
            self.status.show(self.line())

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        with self.lock:
            self.status.close()


# -- the command ----------------------------------------------------------------------------------------

class _Terminated(Exception):
    pass


def _on_sigterm(signum: int, frame: object) -> None:
    raise _Terminated


def _err(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr, flush=True)


def check_inprocess(sweep: Sweep) -> None:
    """Every run can go through the in-process engine (lockstep; every fault kind)."""
    from launch.inprocess import unsupported_faults

    for r in sweep.runs:
        if r.scenario.timing.mode != "lockstep":
            raise SweepError(f"{sweep.source}: run {r.run_id}: $.timing.mode: a sweep runs lockstep only "
                             f"(the in-process engine), got {r.scenario.timing.mode!r}")
        bad = unsupported_faults(r.scenario)
        if bad:
            raise SweepError(f"{sweep.source}: run {r.run_id}: $.faults: {', '.join(bad)} act on processes and "
                             "links, which a sweep's in-process runs do not have")


def _client(a: argparse.Namespace) -> tuple[object, object | None]:
    from distributed import Client, LocalCluster

    if a.scheduler:
        return Client(a.scheduler, timeout=a.connect_timeout), None
    n = a.workers or os.cpu_count() or 1
    # no dashboard; the scheduler's HTTP endpoints (health, metrics) on a free loopback port
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None, silence_logs=logging.ERROR,
                           scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"})
    return Client(cluster), cluster


def cmd_sweep(a: argparse.Namespace) -> int:
    try:
        sweep = load_sweep(a.sweep)
        check_inprocess(sweep)
    except ScenarioError as exc:  # the sweep file's, its base scenario's or a drawn run's: one line
        _err(str(exc))
        return exitcodes.BAD_INPUT
    out = Path(a.out) / sweep.spec.name
    columns = row_columns(sweep)
    meta_path = out / "sweep.json"
    csv_path = out / "results.csv"
    fingerprint = sweep.fingerprint()
    resuming = a.resume and out.exists()
    if out.exists() and not a.resume:
        _err(f"{out} already exists (an earlier sweep): give --resume to finish it, or another --out")
        return exitcodes.OUTPUT_FAILED
    done: dict[int, dict[str, str]] = {}
    if resuming:
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError):
            _err(f"{out} holds no sweep to resume (no readable sweep.json)")
            return exitcodes.BAD_INPUT
        if meta.get("fingerprint") != fingerprint:
            _err(f"{out} holds another study (its runs differ from {sweep.source}'s): not resumed; give another --out")
            return exitcodes.BAD_INPUT
        try:
            done = read_results(csv_path, columns)
            added = added_columns(csv_path, columns)
            if added:
                widen_results(csv_path, columns, done)
                print(f"sweep {sweep.spec.name}: the {len(done)} rows kept were written before the columns "
                      f"{', '.join(added)} existed; theirs are left empty", file=sys.stderr, flush=True)
        except SweepError as exc:
            _err(str(exc))
            return exitcodes.BAD_INPUT
        except OutputError as exc:
            _err(str(exc))
            return exitcodes.OUTPUT_FAILED
        except OSError as exc:
            _err(f"{csv_path}: {exc.strerror or exc}")
            return exitcodes.OUTPUT_FAILED
    # sample by sample across the grid points, so that a sweep stopped early (and resumed) holds
    # the same first draws at every grid point, comparable, rather than all of the first points
    todo = sorted((r for r in sweep.runs if r.run_id not in done), key=lambda r: (r.sample, r.grid_index))
    record_dir = str((out / "runs").resolve()) if a.record != "none" else None
    print(f"sweep {sweep.spec.name}: {len(sweep.runs)} runs ({len(done)} done before, {len(todo)} to run), "
          f"{sweep.base.timing.dt:g} s steps, results in {csv_path}", flush=True)
    t0 = time.perf_counter()
    client = cluster = None
    t_cluster = 0.0
    interrupted = terminated = False
    old_term = signal.signal(signal.SIGTERM, _on_sigterm)  # a SIGTERM also keeps the rows and writes the summary
    # A SIGINT stops the sweep even where it was started ignored (a job a non-interactive shell put in
    # the background inherits SIGINT ignored, and Python then leaves it so), as it stops `fleet run`
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    rows = dict(done)
    try:
        if todo:  # the cluster first: a scheduler out of reach leaves no folder behind
            try:
                client, cluster = _client(a)
            except (OSError, TimeoutError) as exc:
                _err(f"cannot reach the Dask scheduler {a.scheduler or '(local cluster)'}: {exc}")
                return exitcodes.NETWORK
            t_cluster = time.perf_counter() - t0
        try:
            if not resuming:
                out.mkdir(parents=True)
                (out / "sweep.toml").write_text(sweep.text)
                write_atomic(meta_path, json.dumps({"sweep": sweep.spec.name, "file": sweep.source,
                                                    "base": str(sweep.base_path), "runs": len(sweep.runs),
                                                    "columns": columns, "fingerprint": fingerprint}, indent=2))
            fresh = not csv_path.exists() or csv_path.stat().st_size == 0
            f = open(csv_path, "a", newline="")  # noqa: SIM115 - closed below, after the last row
        except OSError as exc:
            _err(f"{out}: cannot write there: {cause(exc)}")
            return exitcodes.OUTPUT_FAILED
        except OutputError as exc:
            _err(str(exc))
            return exitcodes.OUTPUT_FAILED
        with f:
            writer = csv.DictWriter(f, fieldnames=columns, lineterminator="\n")
            if fresh:
                writer.writeheader()
                f.flush()
            if todo:
                _run_all(client, sweep, todo, rows, writer, f, a.record, record_dir)
    except KeyboardInterrupt:
        interrupted = True
    except _Terminated:
        interrupted = terminated = True
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)
        for c in (client, cluster):
            if c is not None:
                try:
                    c.close()  # type: ignore[attr-defined]
                except (Exception, KeyboardInterrupt):  # noqa: BLE001 - after an interrupt: nothing left to save
                    pass
    if not out.exists():  # stopped while the cluster was starting: nothing written
        print("interrupted before any run", file=sys.stderr, flush=True)
        return exitcodes.TERMINATED if terminated else exitcodes.INTERRUPTED
    wall = time.perf_counter() - t0
    summary = summarize_rows(sweep, list(rows.values()), wall, interrupted)
    summary["cluster_start_s"] = t_cluster  # of wall_time_s: connecting to (or starting) the cluster
    try:
        write_atomic(out / "summary.json", json.dumps(summary, indent=2, allow_nan=False) + "\n", replace=always)
    except OutputError as exc:
        _err(str(exc))
        return exitcodes.OUTPUT_FAILED
    if interrupted:
        print(f"{'terminated' if terminated else 'interrupted'}: {len(rows)} of {len(sweep.runs)} runs done "
              f"and kept in {csv_path}; finish with: fleet sweep {a.sweep} --out {a.out} --resume",
              file=sys.stderr, flush=True)
        return exitcodes.TERMINATED if terminated else exitcodes.INTERRUPTED
    from logging_tools.sweep_figure import format_outcomes, sweep_figure_line

    print(format_outcomes(sweep, summary))
    print(f"results: {csv_path}; summary: {out / 'summary.json'}")
    print(sweep_figure_line(sweep, list(rows.values()), out / "sweep.svg"))
    if record_dir is not None and any(Path(record_dir).glob("*/run.mcap")):
        print(f"recorded runs: {record_dir}/<run id>/run.mcap (open one with fleet replay)")
    return exitcodes.RUN_FAILED if summary["counts"]["failed"] else exitcodes.OK  # type: ignore[index]


def _run_all(client: object, sweep: Sweep, todo: list, rows: dict, writer: csv.DictWriter, f: io.TextIOBase,
             record: str, record_dir: str | None) -> None:
    """Submit every missing run, write each row as it arrives."""
    from distributed import as_completed

    token = uuid.uuid4().hex[:8]  # keys unique to this invocation (a shared scheduler may know older ones)
    futures = {}
    for r in todo:
        fut = client.submit(run_one, r.run_id, r.text, record, record_dir,  # type: ignore[attr-defined]
                            key=f"fleet-run-{sweep.spec.name}-{r.run_id}-{token}", pure=False, retries=RETRIES)
        futures[fut] = r.run_id
    counts = {s: sum(1 for x in rows.values() if x["status"] == s) for s in STATUSES}
    prog = SweepProgress(len(sweep.runs), len(rows))
    prog.update(len(rows), counts)
    try:
        for fut in as_completed(list(futures)):
            run_id = futures[fut]
            try:
                row = fut.result()
            except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker: the task's workers kept dying
                row = {"run_id": run_id, "status": "failed", "error": f"{type(exc).__name__}: {exc}"}
            if run_id in rows:
                continue  # never twice (a task is one key: Dask returns it once; this is the file's rule)
            row = {**sweep.runs[run_id].values, **row}
            cells = format_row(writer.fieldnames, row)  # type: ignore[arg-type]
            writer.writerow(cells)
            f.flush()
            rows[run_id] = cells
            counts[cells["status"]] += 1
            prog.update(len(rows), counts)
    finally:
        prog.close()
        for fut in futures:
            if not fut.done():
                fut.cancel()


def add_sweep_parser(sub: argparse._SubParsersAction) -> None:
    from launch.zsession import positive_number

    s = sub.add_parser("sweep", help="run a Monte-Carlo / grid study of a scenario on Dask")
    s.add_argument("sweep", type=lambda arg: str(find_scenario(arg, "sweeps")),
                   help="sweep TOML, or the name of a shipped study (scenarios/sweeps/NAME.toml)")
    s.add_argument("--workers", type=positive_int, default=None,
                   help="local cluster: worker processes (default: one per core)")
    s.add_argument("--scheduler", default=None,
                   help="an existing Dask scheduler, e.g. tcp://HOST:8786 (default: none, start a local cluster)")
    s.add_argument("--connect-timeout", type=positive_number, default=30.0, help=argparse.SUPPRESS)
    s.add_argument("--out", default="runs", help="directory for the sweep's folder (default runs/)")
    s.add_argument("--resume", action="store_true", help="finish an earlier, interrupted sweep: only missing runs")
    s.add_argument("--record", choices=RECORD_MODES, default="none",
                   help="write the MCAP of no run, of the runs that are not ok, or of all (default: none)")
    s.set_defaults(func=cmd_sweep)


