"""The recording path, measured side by side in one run: what recording costs the in-process engine
at 100 ships, where each microsecond of a recorded message goes, chunk size and zstd level against
file size, and the recorder node's own loop against a bare MCAP writer.

    .venv/bin/python bench/bench_recording.py [--quick]

Times are CPU times of this process (`time.process_time`; every variant runs on one thread but
zstd on a worker thread, measured in wall time beside its CPU of all threads), ratios
are taken within one round (every variant once, one after the other) and the median of the rounds is
printed with each round's own figure: the machine is shared and noisy.
"""

from __future__ import annotations

import io
import sys
import tempfile
import time
from pathlib import Path

import msgspec
from common import ROOT, median_of, numerics_loop, report

from fleet.scenario_toml import load_scenario, with_overrides
from launch.inprocess import run_inprocess
from launch.runinfo import run_metadata
from logging_tools.mcap_io import RunWriter, StepSink, scene_of
from logging_tools.mcap_writer import ChunkedWriter


def timed(fn) -> float:
    """The CPU time `fn` takes in this process (nothing here runs on other threads): on a shared
    machine it moves far less with the others' load than wall time does."""
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def with_guidance_every(sc, k: int):
    return msgspec.structs.replace(sc, recording=msgspec.structs.replace(sc.recording, guidance_every=k))


class NoSink:
    """A sink that keeps nothing, taking a step's messages in one call as StepSink does (the engine's
    own cost: every message made and encoded)."""

    def __call__(self, key: str, data: bytes, ns: int) -> None:
        pass

    def extend(self, keys: list[str], datas: list[bytes], ns: int) -> None:
        pass


def inprocess_rows(rounds: int, steps: int) -> list[tuple[str, str]]:
    sc, text = load_scenario(ROOT / "scenarios" / "hundred_ships.toml")
    # the run as long as the steps measured: the writer's set-up (the scene's path over the leader's
    # whole track) weighs what it weighs in a whole run
    sc, text = with_overrides(sc, "hundred_ships.toml", duration=steps * sc.timing.dt)
    sc10 = with_guidance_every(sc, 10)
    sizes: dict[str, int] = {}

    def numerics() -> None:  # plant and law on arrays, no messages (as bench_core.py)
        numerics_loop(sc, steps)

    def engine(name: str, scen, how: str) -> None:
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "run.mcap"
            if how == "none":
                run_inprocess(scen, "bench", NoSink(), steps=steps, progress=False)
                return
            w = RunWriter.for_scenario(path, scen, text, run_metadata(scen, "bench", "inprocess", "lockstep"))
            if how == "per-message":
                run_inprocess(scen, "bench", lambda k, data, ns: w.write(k, data, ns, ns), steps=steps, progress=False)
            else:
                sink = StepSink(w, scen.timing.dt)
                run_inprocess(scen, "bench", sink, steps=steps, progress=False)
                sink.flush()
            w.close()
            sizes[name] = path.stat().st_size

    variants = {"numerics": numerics,
                "no sink": lambda: engine("no sink", sc, "none"),
                "per-message": lambda: engine("per-message", sc, "per-message"),
                "batched": lambda: engine("batched", sc, "batched"),
                "batched, guidance every 10": lambda: engine("batched, guidance every 10", sc10, "batched")}
    times: dict[str, list[float]] = {k: [] for k in variants}
    for r in range(rounds):
        for name, fn in variants.items():
            times[name].append(timed(fn))
        print(f"  round {r + 1}/{rounds}: " + ", ".join(f"{k} {v[-1]:.2f} s" for k, v in times.items()), flush=True)
    sim = steps * sc.timing.dt
    ship_s = sim * len(sc.ship_ids)
    rows = []
    for name in variants:
        ratios = [a / b for a, b in zip(times["numerics"], times[name], strict=True)]
        size = f", {sizes[name] / ship_s / 1e3:.2f} kB per ship-second" if name in sizes else ""
        rows.append((f"100 ships, {name}", f"{sim / median_of(times[name]):6.2f}x real time (CPU); "
                     f"{median_of(ratios):.2f}x numerics (rounds: {', '.join(f'{x:.2f}' for x in ratios)}){size}"))
    return rows


def background_rows(rounds: int, steps: int) -> list[tuple[str, str]]:
    """zstd on a worker thread (`RunWriter(background=True)`) against zstd in line, each beside the
    numerics in the same round: WALL time (what the thread can shorten where a second core is free),
    the CPU of the main thread (the wall time's floor with a core free for the worker) and of all
    the process's threads."""
    import os

    sc, text = load_scenario(ROOT / "scenarios" / "hundred_ships.toml")
    sc, text = with_overrides(sc, "hundred_ships.toml", duration=steps * sc.timing.dt)

    def recorded(background: bool) -> None:
        with tempfile.TemporaryDirectory() as d:
            meta = run_metadata(sc, "bench", "inprocess", "lockstep")
            w = RunWriter.for_scenario(Path(d) / "run.mcap", sc, text, meta, background=background)
            sink = StepSink(w, sc.timing.dt)
            run_inprocess(sc, "bench", sink, steps=steps, progress=False)
            sink.flush()
            w.close()

    variants = {"numerics": lambda: numerics_loop(sc, steps), "zstd in line": lambda: recorded(False),
                "zstd on a thread": lambda: recorded(True)}
    wall: dict[str, list[float]] = {k: [] for k in variants}
    cpu: dict[str, list[float]] = {k: [] for k in variants}
    main: dict[str, list[float]] = {k: [] for k in variants}
    loads = []
    for _ in range(rounds):
        for name, fn in variants.items():
            w0, c0, m0 = time.perf_counter(), time.process_time(), time.thread_time()
            fn()
            wall[name].append(time.perf_counter() - w0)
            cpu[name].append(time.process_time() - c0)
            main[name].append(time.thread_time() - m0)
        loads.append(os.getloadavg()[0])
    rows = []
    for name in list(variants)[1:]:
        rw = [a / b for a, b in zip(wall["numerics"], wall[name], strict=True)]
        rm = [a / b for a, b in zip(main["numerics"], main[name], strict=True)]
        rc = [a / b for a, b in zip(cpu["numerics"], cpu[name], strict=True)]
        rows.append((f"100 ships, {steps} steps, {name}",
                     f"wall {median_of(wall[name]):5.2f} s: {median_of(rw):.2f}x numerics (rounds: "
                     f"{', '.join(f'{x:.2f}' for x in rw)}); CPU of the main thread {median_of(main[name]):5.2f} s: "
                     f"{median_of(rm):.2f}x; of all threads {median_of(cpu[name]):5.2f} s: {median_of(rc):.2f}x"))
    rows.append(("load average (1 min) after each round", ", ".join(f"{x:.1f}" for x in loads)))
    return rows


def captured(scenario: str, steps: int) -> tuple[object, str, list[tuple[str, bytes, int]]]:
    sc, text = load_scenario(ROOT / "scenarios" / scenario)
    cap: list[tuple[str, bytes, int]] = []
    run_inprocess(sc, "bench", lambda k, d, ns: cap.append((k, d, ns)), steps=steps, progress=False)
    return sc, text, cap


def breakdown_rows(rounds: int, steps: int) -> list[tuple[str, str]]:
    """The recording of a 100-ship run's messages (captured first), one stage at a time."""
    import zstandard

    sc, text, cap = captured("hundred_ships.toml", steps)
    n = len(cap)
    meta = run_metadata(sc, "bench", "inprocess", "lockstep")
    scene = scene_of(sc)
    by_step: list[tuple[int, list[str], list[bytes]]] = []
    for k, d, ns in cap:
        if not by_step or by_step[-1][0] != ns:
            by_step.append((ns, [], []))
        by_step[-1][1].append(k)
        by_step[-1][2].append(d)
    raw: list[bytes] = []

    def per_message(fox: bool) -> None:
        with tempfile.TemporaryDirectory() as d:
            w = RunWriter(f"{d}/r.mcap", text, meta, foxglove_every=10 if fox else 0, scene=scene if fox else None)
            for k, data, ns in cap:
                w.write(k, data, ns, ns)
            w.close()

    def batched(fox: bool) -> None:
        with tempfile.TemporaryDirectory() as d:
            w = RunWriter(f"{d}/r.mcap", text, meta, foxglove_every=10 if fox else 0, scene=scene if fox else None)
            dt_ns = sc.timing.dt * 1e9
            for ns, keys, datas in by_step:
                w.write_step(ns, ns, keys, datas, int(round(ns / dt_ns)))
            w.close()

    chans = {k: i + 1 for i, k in enumerate(dict.fromkeys(k for k, _, _ in cap))}

    def bare_batches() -> None:
        buf = io.BytesIO()
        w = ChunkedWriter(buf, chunk_size=262144, zstd_level=1)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        for k in chans:
            w.register_channel(k, "json", sid)
        for ns, keys, datas in by_step:
            cs = [chans[k] for k in keys]
            w.add_messages(cs, [0] * len(cs), ns, ns, datas)
        w.finish()

    def library() -> None:
        from mcap.writer import CompressionType, Writer

        w = Writer(io.BytesIO(), chunk_size=262144, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        ids = {k: w.register_channel(k, "json", sid) for k in chans}
        for k, data, ns in cap:
            w.add_message(ids[k], ns, data, ns)
        w.finish()

    def framing_only() -> None:  # the message records of every chunk, no compression, no index
        raw.clear()
        w = ChunkedWriter(io.BytesIO(), chunk_size=1 << 62)
        for ns, keys, datas in by_step:
            cs = [chans[k] for k in keys]
            w.add_messages(cs, [0] * len(cs), ns, ns, datas)
        data = bytes(w._chunk)
        raw.extend(data[i:i + 262144] for i in range(0, len(data), 262144))

    framing_only()
    z1 = zstandard.ZstdCompressor(level=1)
    stages = {"RunWriter.write per message, Foxglove on (the earlier path)": lambda: per_message(True),
              "RunWriter.write per message, no Foxglove": lambda: per_message(False),
              "RunWriter.write_step per step, Foxglove on (fleet run)": lambda: batched(True),
              "RunWriter.write_step per step, no Foxglove": lambda: batched(False),
              "ChunkedWriter.add_messages alone (framing, index, zstd 1, summary)": bare_batches,
              "  of which message framing (no index, no zstd)": framing_only,
              "  of which zstd level 1 of the chunks": lambda: [z1.compress(c) for c in raw],
              "mcap library Writer, one add_message each (zstd 3)": library}
    times: dict[str, list[float]] = {k: [] for k in stages}
    for _ in range(rounds):
        for name, fn in stages.items():
            times[name].append(timed(fn))
    size = sum(len(d) for _, d, _ in cap) / n
    rows = [(f"{n} messages of {steps} steps at 100 ships ({size:.0f} B on average)", "")]
    for name in stages:
        t = median_of(times[name])
        rows.append((name, f"{t / n * 1e6:6.2f} us/message  ({t / steps * 1e3:6.3f} ms/step)"))
    return rows


def chunk_rows(steps: int) -> list[tuple[str, str]]:
    """File size and writing time per chunk size and zstd level (the same 100-ship messages)."""
    sc, text, cap = captured("hundred_ships.toml", steps)
    chans = {k: i + 1 for i, k in enumerate(dict.fromkeys(k for k, _, _ in cap))}
    ship_s = steps * sc.timing.dt * len(sc.ship_ids)
    rows = []
    for level in (1, 3, -1):
        for chunk in (65536, 262144, 1 << 20):
            buf = io.BytesIO()

            def write() -> None:
                w = ChunkedWriter(buf, chunk_size=chunk, zstd_level=level)  # noqa: B023 - called at once
                w.start()
                sid = w.register_schema("s", "jsonschema", b"{}")
                for k in chans:
                    w.register_channel(k, "json", sid)
                for k, data, ns in cap:
                    w.add_message(chans[k], ns, data, ns)
                w.finish()

            t = timed(write)
            rows.append((f"zstd level {level:2d}, chunks of {chunk // 1024:5d} KiB",
                         f"{len(buf.getvalue()) / ship_s / 1e3:6.2f} kB per ship-second, "
                         f"{t / len(cap) * 1e6:5.2f} us/message"))
    return rows


def recorder_rows(rounds: int, steps: int) -> list[tuple[str, str]]:
    """The recorder node's own loop (Recorder.drain, the code its main thread runs on what zenoh
    queued), fed a 3-ship run's payloads in blocks of 64, against the mcap library's Writer fed the
    same payloads one by one (the node's receiving, zenoh's own work, is in neither)."""
    from mcap.writer import CompressionType, Writer

    from launch.recorder_node import Recorder

    sc, text, cap = captured("paper.toml", steps)
    samples = [(k.replace("fleet/bench/", "fleet/rec/"), d, 1_800_000_000_000_000_000 + i)
               for i, (k, d, _) in enumerate(cap)]
    blocks = [samples[i:i + 64] for i in range(0, len(samples), 64)]  # as drain finds them queued

    def recorder() -> float:
        """CPU time of the loop: the samples queued as zenoh's thread queues them, drained and written
        as the node's main thread does, and the file closed (not the writer's set-up before the run:
        the scene's path, the schemas)."""
        with tempfile.TemporaryDirectory() as d:
            rec = Recorder(None, "rec", Path(d) / "run.mcap", sc, text, "distributed")
            t0 = time.process_time()
            for b in blocks:
                rec.queue.extend(b)
                rec.drain()
            rec.close()
            return time.process_time() - t0

    def bare() -> None:
        with tempfile.TemporaryDirectory() as d, open(Path(d) / "bare.mcap", "wb") as f:
            w = Writer(f, chunk_size=262144, compression=CompressionType.ZSTD)
            w.start()
            sid = w.register_schema("s", "jsonschema", b"{}")
            ids: dict[str, int] = {}
            for k, data, recv in samples:
                ch = ids.get(k)
                if ch is None:
                    ch = ids[k] = w.register_channel(k, "json", sid)
                w.add_message(ch, recv, data, recv)
            w.finish()

    t_rec, t_bare = [], []
    for _ in range(rounds):
        t_rec.append(recorder())
        t_bare.append(timed(bare))
    n = len(samples)
    ratios = [b / r for r, b in zip(t_rec, t_bare, strict=True)]
    return [(f"recorder's loop, {n} samples of a 3-ship run", f"{n / median_of(t_rec):9.0f} msgs/s"),
            ("mcap library Writer, same payloads", f"{n / median_of(t_bare):9.0f} msgs/s"),
            ("ratio (goal >= 0.5)", f"{median_of(ratios):.2f} (rounds: {', '.join(f'{x:.2f}' for x in ratios)})")]


def step_rows(repeats: int) -> list[tuple[str, str]]:
    """Where a recorded in-process step's time goes at 100 ships, one stage at a time on the same
    step's data (each stage alone, best of `repeats` rounds of 100 calls: CPU time)."""
    import numpy as np

    from fleet import messages as m
    from fleet.law import controller_step, initial_state, split
    from fleet.vessel import FleetBatch
    from plant.core import PlantCore
    from plant.machine import PlantMachine

    sc, text = load_scenario(ROOT / "scenarios" / "hundred_ships.toml")

    def best(fn, n: int = 100) -> float:
        ts = []
        for _ in range(repeats):
            t0 = time.process_time()
            for _ in range(n):
                fn()
            ts.append((time.process_time() - t0) / n)
        return min(ts) * 1e6

    plant = PlantCore(sc)
    ctl = sc.controller()
    st = initial_state(ctl, split(plant.x[:, :3]))
    rows = []
    law = best(lambda: controller_step(ctl, st, split(plant.x[:, :3]), split(plant.x[:, 3:])))
    adv = best(plant.advance)
    rows.append(("numerics: the law on arrays (controller_step)", f"{law:7.0f} us/step"))
    rows.append(("numerics: the plant's RK4 step (PlantCore.advance)", f"{adv:7.0f} us/step"))
    states = plant.states()
    rows.append(("the states as messages (PlantCore.states)", f"{best(plant.states):7.0f} us/step"))
    fb = FleetBatch(sc, sc.ship_ids)
    x = np.array([s.eta + s.nu for s in states])
    fb.answer(states, x)
    with_g = best(lambda: fb.answer(states, x))
    without = best(lambda: fb.answer(states, x, None, False))
    rows.append(("the law and its commands (FleetBatch.answer, no guidance)", f"{without:7.0f} us/step "
                 f"(the law's own {law:.0f})"))
    rows.append(("  and the guidance messages", f"{with_g - without:7.0f} us/step"))
    _, cmds, guid = fb.answer(states, x)
    enc = m._encoder.encode
    for name, msgs in (("states", states), ("commands", cmds), ("guidance", guid)):
        raw = best(lambda msgs=msgs: [enc(x) for x in msgs])
        one = best(lambda msgs=msgs: [m.encode(x) for x in msgs])
        many = best(lambda msgs=msgs: m.encode_many(msgs))
        rows.append((f"encoding the {name} (msgspec alone / encode each / encode_many)",
                     f"{raw:7.0f} / {one:4.0f} / {many:4.0f} us/step"))
    pm = PlantMachine(sc)
    for sid in sc.ship_ids:
        pm.token("vessel", str(sid), True)
    pm.token("recorder", "0", True)
    pm.publish()
    pm.take()

    def gate() -> None:
        pm.got = {}
        for c in cmds:
            pm.command(c.ship, c)

    rows.append(("the plant's gate on every command (PlantMachine.command)", f"{best(gate):7.0f} us/step"))
    return rows


def main() -> None:
    quick = "--quick" in sys.argv
    rounds = 2 if quick else 3
    report("recording at 100 ships, in-process (side by side per round)",
           inprocess_rows(rounds, 300 if quick else 1000))
    report("zstd on a worker thread, wall time (100 ships, side by side per round)",
           background_rows(rounds + 2, 300 if quick else 1000))
    report("where an engine step's time goes (100 ships, each stage alone, best of rounds)", step_rows(rounds + 2))
    report("where a recorded message's time goes (100 ships, medians)", breakdown_rows(rounds, 100 if quick else 300))
    report("chunk size and zstd level against file size (100 ships)", chunk_rows(100 if quick else 300))
    report("the recorder node's loop (3 ships)", recorder_rows(rounds, 1000 if quick else 3000))


if __name__ == "__main__":
    main()
