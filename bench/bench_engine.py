"""The in-process engine (the step machines on their in-memory bus) against the numerics driven
bare, the way the in-process engine ran before it drove the machines: per step, side by side in one
run, 3 ships and 100, every message encoded as both engines do. Target: at most 1.2x. Two sinks:
one that takes a step's quiet messages in one call (`extend`, as `StepSink` does: what `fleet run`
and recorded sweeps give the engine; the bare cores then hand over the same batches, encoded with
`encode_many`), and a plain function taking a message at a time (unrecorded sweeps).
With --distributed, also the distributed lockstep fleet (default: authenticated client nodes)
against the bare messaging floor of the same topology (bench/floor.py through the hub, client
nodes), alternating (target >= 0.7x), and the realtime state-to-command latency at 100 Hz.

    .venv/bin/python bench/bench_engine.py [--steps N] [--distributed] [--reps N]
"""

from __future__ import annotations

import argparse
import os
import time

from common import ROOT, best_of, report

from fleet import messages as m
from fleet.leader import LeaderCore
from fleet.links import Intake
from fleet.scenario_toml import load_scenario
from fleet.vessel import FleetBatch
from launch.inprocess import run_inprocess
from plant.core import PlantCore


class BatchSink:
    """A sink that keeps nothing and takes what `StepSink` takes: a step's quiet messages in one call,
    guidance recorded at every step (the default `guidance_every`)."""

    def __call__(self, key: str, data: bytes, ns: int) -> None:
        pass

    def extend(self, keys: list[str], datas: list[bytes], ns: int) -> None:
        pass

    def records_guidance(self, step: int) -> bool:
        return True


def batched(sink):
    """Per-message calls of a sink that has `extend`, given a batch at a time (for the reference check)."""
    sink.extend = lambda keys, datas, ns: [sink(k, d, ns) for k, d in zip(keys, datas, strict=True)]
    return sink


class _Collect:
    def __init__(self, into: dict[str, list[bytes]]) -> None:
        self.into = into

    def __call__(self, key: str, data: bytes, ns: int) -> None:
        self.into.setdefault(key, []).append(data)


def bare(sc, run: str, sink, steps: int) -> None:
    """The cores with no machine around them (no gate, no membership, no faults): the floor. A sink
    with `extend` gets each step's clock, states, and commands with guidance as one batch each,
    encoded at once, as the engine gives them."""
    keys = m.Keys(run)
    plant = PlantCore(sc)
    ids = sc.ship_ids
    vessels = FleetBatch(sc, ids)
    lead = LeaderCore.fresh(sc.leader_params()) if sc.path_following else None
    if lead is not None:
        lead.live = set(ids)
    fb_intake = Intake(sc, "feedback") if lead is not None else None
    sk, ck, gk = ({s: f(s) for s in ids} for f in (keys.state, keys.cmd, keys.guidance))
    extend = getattr(sink, "extend", None)
    state_keys = [sk[s] for s in ids]
    answer_keys = [k for s in ids for k in (ck[s], gk[s])]
    for step in range(steps + 1):
        ns = int(round(step * sc.timing.dt * 1e9))
        clock = m.Clock(m.SCHEMA_VERSION, step, plant.t, "lockstep")
        states = plant.states()
        if extend is not None:
            extend([keys.clock], m.encode_many([clock]), ns)
            extend(state_keys, m.encode_many(states), ns)
        else:
            sink(keys.clock, m.encode(clock), ns)
            for st in states:
                sink(sk[st.ship], m.encode(st), ns)
        lm = None
        if lead is not None:
            if step > 0:
                for sid in ids:
                    for fb in fb_intake.release(sid, step - 1):
                        lead.take_feedback(fb)
                lead.drop_silent()
                lead.tick()
            lm = lead.message()
            sink(keys.leader, m.encode(lm), ns)
        tau_k, cmds, guid = vessels.answer(states, plant.x, lm)
        if extend is not None:
            extend(answer_keys, m.encode_many([x for cg in zip(cmds, guid, strict=True) for x in cg]), ns)
        else:
            for c, g in zip(cmds, guid, strict=True):
                sink(ck[c.ship], m.encode(c), ns)
                sink(gk[g.ship], m.encode(g), ns)
        if lead is not None:
            for fb in vessels.alone.feedback():
                sink(keys.feedback(fb.ship), m.encode(fb), ns)
                fb_intake.offer(fb.ship, fb, fb.step, fb.p, fb.varpi_1)
        plant.apply_all(tau_k)
        if step < steps:
            plant.advance()


def _discard(key: str, data: bytes, ns: int) -> None:
    pass


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--distributed", action="store_true")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--best", type=int, default=5, help="in-process: the fastest of this many runs of each")
    a = ap.parse_args()
    rows = []
    sinks = {"batched (fleet run, recorded sweeps)": BatchSink, "per message (unrecorded sweeps)": lambda: _discard}
    for name, steps in (("paper.toml", a.steps), ("tradeoff_path_following.toml", a.steps),
                        ("hundred_ships.toml", max(100, a.steps // 5))):
        sc, _ = load_scenario(ROOT / "scenarios" / name)
        for how, make in ((False, lambda: _Collect({})), (True, lambda: batched(_Collect({})))):
            ref, same = make(), make()
            bare(sc, "b", ref, 20)
            run_inprocess(sc, "b", same, steps=20, progress=False)
            assert all(same.into[k] == v for k, v in ref.into.items()), f"machines and bare cores differ ({how})"
        cpu = time.process_time
        for label, make_sink in sinks.items():
            sink = make_sink()
            t_bare, t_mach = [], []
            for _ in range(a.best):  # alternating, so that both see the same machine
                t_bare.append(best_of(lambda: bare(sc, "b", sink, steps), 1, cpu) / steps)  # noqa: B023
                t_mach.append(best_of(lambda: run_inprocess(sc, "b", sink, steps=steps, progress=False), 1,  # noqa: B023
                                      cpu) / steps)
            t_bare, t_mach = min(t_bare), min(t_mach)
            rows.append((f"{name} ({len(sc.ship_ids)} ships, {steps} steps), {label}",
                         f"bare {1e6 * t_bare:8.1f} us/step   machines {1e6 * t_mach:8.1f} us/step   "
                         f"ratio {t_mach / t_bare:.2f}x (target <= 1.2x)"))
    load = os.getloadavg()
    rows.append(("machine load (1, 5, 15 min)", " ".join(f"{x:.1f}" for x in load)
                 + f" on {os.cpu_count()} cores; CPU time of this process (one thread: what a step costs, "
                 f"steadier than the wall clock on a loaded machine), alternating, best of {a.best}"))
    report("in-process engine: step machines on the bus vs the bare cores", rows)
    if a.distributed:
        distributed(a.reps)


def distributed(reps: int) -> None:
    from bench_distributed import fleet_run, floor_run
    from common import median_of

    floor, sim = [], []
    for _ in range(reps):  # alternating, so that both see the same machine
        floor.append(floor_run(3, 3000, "client"))
        sim.append(fleet_run("paper.toml", 40.0)["steps_per_s"])
    f, s_ = median_of(floor), median_of(sim)
    rows = [("3 ships, lockstep: floor (client nodes, hub) / fleet (authenticated client nodes)",
             f"{f:7.0f} / {s_:7.0f} steps/s  ratio {s_ / f:.2f}x (target >= 0.7x); runs "
             + ", ".join(f"{b / a:.2f}" for a, b in zip(floor, sim, strict=True))),
            ("machine load (1, 5, 15 min)", " ".join(f"{x:.1f}" for x in os.getloadavg()))]
    report("distributed fleet, lockstep", rows)
    rows = []
    for scen, n, goal in (("paper.toml", 3, 2.5), ("ten_ships.toml", 10, 4.0)):
        ts = [fleet_run(scen, 10.0, "--mode", "realtime")["timing"] for _ in range(reps)]
        kept = (f"late steps {median_of([t['late_share'] for t in ts]):.0%}, "
                f"stale commands {median_of([t['stale_share'] for t in ts]):.0%}")
        lat = [t["latency_ms"] for t in ts if "latency_ms" in t]
        if not lat:  # no answer was timed (a machine too loaded to keep 100 Hz)
            rows.append((f"{n} ships, realtime 100 Hz, 10 s", f"no latency measured; {kept}"))
            continue
        p50, p99 = (median_of([la[q] for la in lat]) for q in ("p50", "p99"))
        rows.append((f"{n} ships, realtime 100 Hz, 10 s", f"state->command latency p50 {p50:.3f} ms, "
                     f"p99 {p99:.3f} ms (target < {goal} ms); {kept}"))
    rows.append(("machine load (1, 5, 15 min)", " ".join(f"{x:.1f}" for x in os.getloadavg())
                 + f" on {os.cpu_count()} cores; medians of {reps}"))
    report("distributed fleet, realtime", rows)


if __name__ == "__main__":
    main()
