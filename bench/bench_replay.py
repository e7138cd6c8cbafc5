"""Replay, side by side in one run: reading the case study's MCAP, a bare
`send_columns` of the same arrays, and `fleet replay` end to end; the .rrd size.

    .venv/bin/python bench/bench_replay.py
"""

from __future__ import annotations

import io
import tempfile
import time
from pathlib import Path

import numpy as np
from common import ROOT, report
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from launch.inprocess import run_inprocess
from launch.runinfo import run_metadata
from logging_tools.mcap_io import RunWriter, read_run
from logging_tools.mcap_reader import read, records
from logging_tools.replay import replay


def main() -> None:
    import rerun as rr

    from fleet.scenario_toml import load_scenario

    sc, text = load_scenario(ROOT / "scenarios" / "paper.toml")
    with tempfile.TemporaryDirectory() as d:
        mcap = Path(d) / "run.mcap"
        w = RunWriter(mcap, text, run_metadata(sc, "bench", "inprocess", "lockstep"))
        run_inprocess(sc, "bench", lambda k, data, ns: w.write(k, data, ns, ns), progress=False)
        w.close()
        t0 = time.perf_counter()
        data = read_run(mcap)
        t_read = time.perf_counter() - t0
        # The records alone: the mcap library's stream reader against fleetsim's (logging_tools.mcap_reader).
        raw = mcap.read_bytes()
        t0 = time.perf_counter()
        n_lib = sum(1 for _ in StreamReader(io.BytesIO(raw), skip_magic=False, emit_chunks=False).records)
        t_lib = time.perf_counter() - t0
        t0 = time.perf_counter()
        n_fast = len(records(raw)[0])
        t_fast = time.perf_counter() - t0
        # What the file check cost before the chunk index was used (the scan, then the library's
        # summary read to tell a whole file), against the reading by the summary's chunk index.
        t0 = time.perf_counter()
        make_reader(io.BytesIO(raw)).get_summary()
        t_summary = time.perf_counter() - t0
        best_scan, best_indexed = float("inf"), float("inf")
        for _ in range(5):  # alternated, best of five: the two read the same bytes under the same load
            t0 = time.perf_counter()
            records(raw)
            best_scan = min(best_scan, time.perf_counter() - t0)
            t0 = time.perf_counter()
            reading = read(raw)
            best_indexed = min(best_indexed, time.perf_counter() - t0)
        assert reading.indexed and reading.complete
        # Bare columnar logging of the same arrays (every series the replay sends, no computation).
        t0 = time.perf_counter()
        rec = rr.RecordingStream("bench", recording_id="bare")
        rec.save(str(Path(d) / "bare.rrd"))
        for sid, s in data.ships.items():
            ns = np.round(s.state_t * 1e9).astype(np.int64).astype("timedelta64[ns]")
            tc = [rr.TimeColumn("sim_time", duration=ns),
                  rr.TimeColumn("step", sequence=s.state_step)]
            rec.send_columns(f"/s{sid}/eta", indexes=tc, columns=rr.Scalars.columns(scalars=s.eta))
            rec.send_columns(f"/s{sid}/tau", indexes=tc, columns=rr.Scalars.columns(scalars=s.tau))
            for name, arr in s.guidance.items():
                if name not in ("step", "t"):
                    rec.send_columns(f"/s{sid}/{name}", indexes=tc, columns=rr.Scalars.columns(scalars=arr))
        rec.disconnect()
        t_bare = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = replay(mcap, Path(d) / "run.rrd", quiet=True).path
        t_replay = time.perf_counter() - t0
        size = out.stat().st_size
        msize = mcap.stat().st_size
    report("replay of the 200 s, 3-ship case study", [
        ("records, mcap library StreamReader", f"{t_lib:6.2f} s  ({n_lib} records, indexes included)"),
        ("records, fleetsim's reader", f"{t_fast:6.2f} s  ({n_fast} records)  {t_lib / t_fast:4.1f}x faster"),
        ("records, sequential scan + library summary check (before)", f"{best_scan + t_summary:6.3f} s  "
         f"(scan {best_scan:.3f} s, summary {t_summary:.3f} s)"),
        ("records, by the summary's chunk index (now)", f"{best_indexed:6.3f} s  "
         f"({(best_scan + t_summary) / best_indexed:4.2f}x the before; {len(reading.records)} records)"),
        ("read the MCAP (read_run: records and decoding)", f"{t_read:6.2f} s"),
        ("bare send_columns of the same arrays", f"{t_bare:6.2f} s"),
        ("fleet replay end to end", f"{t_replay:6.2f} s"),
        ("replay / (read + bare logging)", f"{t_replay / (t_read + t_bare):6.2f}x  (goal <= 2x)"),
        ("run.rrd size", f"{size / 1e6:6.1f} MB  (goal < 20 MB); run.mcap {msize / 1e6:.1f} MB"),
    ])


if __name__ == "__main__":
    main()
