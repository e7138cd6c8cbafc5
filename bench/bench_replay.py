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
from mcap.stream_reader import StreamReader

from launch.inprocess import run_inprocess
from launch.runinfo import run_metadata
from logging_tools.mcap_io import RunWriter, read_run
from logging_tools.mcap_reader import records
from logging_tools.replay import replay


def main() -> None:
    import rerun as rr

    from fleet.scenario import load_scenario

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
        out = replay(mcap, Path(d) / "run.rrd", quiet=True)
        t_replay = time.perf_counter() - t0
        size = out.stat().st_size
        msize = mcap.stat().st_size
    report("replay of the 200 s, 3-ship case study", [
        ("records, mcap library StreamReader", f"{t_lib:6.2f} s  ({n_lib} records, indexes included)"),
        ("records, fleetsim's reader", f"{t_fast:6.2f} s  ({n_fast} records)  {t_lib / t_fast:4.1f}x faster"),
        ("read the MCAP (read_run: records and decoding)", f"{t_read:6.2f} s"),
        ("bare send_columns of the same arrays", f"{t_bare:6.2f} s"),
        ("fleet replay end to end", f"{t_replay:6.2f} s"),
        ("replay / (read + bare logging)", f"{t_replay / (t_read + t_bare):6.2f}x  (goal <= 2x)"),
        ("run.rrd size", f"{size / 1e6:6.1f} MB  (goal < 20 MB); run.mcap {msize / 1e6:.1f} MB"),
    ])


if __name__ == "__main__":
    main()
