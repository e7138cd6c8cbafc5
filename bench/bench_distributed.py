"""The distributed fleet, measured side by side in one run. Open hubs (`--no-auth`);
bench/bench_auth.py measures what authentication costs.

    .venv/bin/python bench/bench_distributed.py [--quick]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import ROOT, median_of, report

from fleet.scenario_toml import parse_scenario
from launch.zsession import free_port, open_hub

PY = sys.executable


def floor_run(ships: int, steps: int, mode: str = "client", with_leader: bool = False,
              sizes: dict[str, int] | None = None) -> float:
    """Steps per second of the bare messaging harness (hub in this process, like the launcher);
    `with_leader`: with the leader's hop (strategic path following); `sizes`: message sizes (bytes)."""
    hub = f"tcp/127.0.0.1:{free_port()}"
    session = open_hub(hub)
    procs = []
    env = {**os.environ, "FLOOR_SIZES": json.dumps(sizes or {})}
    tail = ["leader"] if with_leader else []
    with tempfile.TemporaryDirectory() as d:
        try:
            f = str(ROOT / "bench" / "floor.py")

            def start(*args: str) -> None:
                procs.append(subprocess.Popen([PY, f, *args, mode, *tail], env=env))

            start("record", hub, str(ships), str(steps), f"{d}/floor.mcap")
            if with_leader:
                start("leader", hub, str(ships), str(steps), "0")
            for i in range(1, ships + 1):
                start("vessel", hub, str(ships), str(steps), str(i))
            plant = subprocess.run([PY, f, "plant", hub, str(ships), str(steps), "0", mode, *tail], env=env,
                                   capture_output=True, text=True, timeout=600)
            for p in procs:
                p.wait(timeout=30)
            return json.loads(plant.stdout.strip().splitlines()[-1])["steps_per_s"]
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
            session.close()


def fleet_run(scenario: str, duration: float, *extra: str, sizes: bool = False) -> dict:
    """The run's summary.json, with its steps/s; `sizes`: also the median size (bytes) of each kind
    of message in its recording (state, cmd, guidance, clock, feedback, leader), as "sizes"."""
    with tempfile.TemporaryDirectory() as d:
        p = subprocess.run([PY, "-m", "launch.cli", "run", str(ROOT / "scenarios" / scenario), "--duration",
                            str(duration), "--out", d, "--quiet", *extra], capture_output=True, text=True, cwd=ROOT,
                           timeout=1200)
        if p.returncode != 0:
            raise RuntimeError(p.stderr)
        (run,) = list(Path(d).iterdir())
        s = json.loads((run / "summary.json").read_text())
        if sizes:
            s["sizes"] = message_sizes(run / "run.mcap")
    s["steps_per_s"] = s["steps"] / s["plant"]["wall_s"]
    return s


def message_sizes(mcap_file: Path) -> dict[str, int]:
    """Median payload size (bytes) of each kind of message in a recording: the last part of its key."""
    from mcap.reader import make_reader

    kinds: dict[str, list[int]] = {}
    with open(mcap_file, "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages():
            kind = ch.topic.rsplit("/", 1)[-1]
            if kind in ("state", "cmd", "guidance", "clock", "feedback", "leader"):
                kinds.setdefault(kind, []).append(len(msg.data))
    return {k: int(median_of(v)) for k, v in kinds.items()}


def recorder_throughput(messages: int = 100_000) -> tuple[float, float, int]:
    """(recorder msgs/s with no loss, bare mcap writer msgs/s, messages recorded) for state-sized
    messages blasted through the hub into the real `fleet record` node."""
    sc_text = (ROOT / "scenarios" / "paper.toml").read_text()
    hub = f"tcp/127.0.0.1:{free_port()}"
    session = open_hub(hub)
    run = "recbench"
    key = f"fleet/{run}/scenario"
    q = session.declare_queryable(key, lambda qq: qq.reply(key, sc_text.encode()))
    payload = (b'{"version":1,"ship":1,"step":123,"t":1.23,"eta":[-2.0012345678,-4.001234567,0.7853981633974483],'
               b'"nu":[0.1234567890123,0.0012345678901,-0.00123456789012]}')
    with tempfile.TemporaryDirectory() as d:
        rec = subprocess.Popen([PY, "-m", "launch.cli", "record", "--connect", hub, "--run", run, "--out",
                                f"{d}/rec.mcap"], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        try:
            return _measure_recorder(rec, hub, run, payload, messages, d, parse_scenario(sc_text).steps)
        finally:
            if rec.poll() is None:
                rec.kill()
            q.undeclare()
            session.close()


def _measure_recorder(rec, hub: str, run: str, payload: bytes, messages: int, d: str,
                      last_step: int) -> tuple[float, float, int]:
    import mcap.writer

    blaster = f"""
import sys, time, zenoh
sys.path.insert(0, {str(ROOT)!r})
from launch.zsession import node_session, publisher
from fleet import messages as m
with node_session({hub!r}) as s:
    alive = []
    sub = s.liveliness().declare_subscriber("fleet/{run}/alive/recorder/*", lambda x: alive.append(1), history=True)
    while not alive: time.sleep(0.01)
    time.sleep(0.3)
    pub = publisher(s, "fleet/{run}/ship/1/state")
    base = {payload!r}
    datas = [base.replace(b'"step":123', b'"step":%d' % k) for k in range({messages})]
    t0 = time.perf_counter()
    for data in datas: pub.put(data)
    print(time.perf_counter() - t0)
    # the run's end as the plant says it, after its last step (an earlier step's would be refused)
    publisher(s, "fleet/{run}/events").put(m.encode(m.Event(1, 0.0, "run_ended", None, "", {last_step})))
    time.sleep(1.0)  # a put still queued when the session closes is lost
"""
    subprocess.run([PY, "-c", blaster], check=True, capture_output=True, timeout=300)
    rec.communicate(timeout=120)
    from mcap.reader import make_reader

    with open(f"{d}/rec.mcap", "rb") as f:  # publish time: the wall time each sample was received
        times = sorted(m.publish_time for _, _, m in make_reader(f).iter_messages(topics=["ship/1/state"]))
    got = len(times)
    rec_rate = (len(times) - 1) / ((times[-1] - times[0]) / 1e9)
    # bare writer, same messages, same chunking and compression
    with open(f"{d}/bare.mcap", "wb") as f:
        w = mcap.writer.Writer(f, chunk_size=262144, compression=mcap.writer.CompressionType.ZSTD)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        cid = w.register_channel("x", "json", sid)
        t0 = time.perf_counter()
        for i in range(messages):
            w.add_message(cid, log_time=i, data=payload, publish_time=i)
        w.finish()
        bare_rate = messages / (time.perf_counter() - t0)
    return rec_rate, bare_rate, got


def main() -> None:
    quick = "--quick" in sys.argv
    reps = 1 if quick else 3
    steps_floor = 3000
    # 1. Floor against the simulator, alternating, client and peer nodes.
    rows = []
    res: dict[str, list[float]] = {}
    for _ in range(reps):
        for mode in ("client", "peer"):
            res.setdefault(f"floor {mode}", []).append(floor_run(3, steps_floor, mode))
            sim = fleet_run("paper.toml", 40.0, "--node-mode", mode, "--no-auth")
            res.setdefault(f"sim {mode}", []).append(sim["steps_per_s"])
    for mode in ("client", "peer"):
        f, s = median_of(res[f"floor {mode}"]), median_of(res[f"sim {mode}"])
        rows.append((f"3 ships, {mode} nodes: floor / simulator", f"{f:7.0f} / {s:7.0f} steps/s  ratio {s / f:.2f} "
                     f"(goal >= 0.7); case study {s * 0.01:.1f}x real time (goal >= 10x)"))
    report(f"lockstep: bare Zenoh floor against the simulator (medians of {reps})", rows)
    # 2. Realtime at 100 Hz.
    rows = []
    for scen, n in (("paper.toml", 3), ("ten_ships.toml", 10)):
        ts = [fleet_run(scen, 10.0, "--mode", "realtime", "--node-mode", "peer", "--no-auth")["timing"]
              for _ in range(reps)]
        p50, p99 = (median_of([t["latency_ms"][q] for t in ts]) for q in ("p50", "p99"))
        late, stale = (median_of([100 * t[k] for t in ts]) for k in ("late_share", "stale_share"))
        worst = max(100 * max(t["late_share"], t["stale_share"]) for t in ts)
        goal = {3: 2.5, 10: 4.0}[n]
        rows.append((f"{n} ships, 100 Hz, 10 s", f"latency p50 {p50:.3f} ms p99 {p99:.3f} ms (goal p99 < {goal:g} ms); "
                     f"late {late:.3f} %, stale {stale:.3f} % (goal < 0.1 %; worst run {worst:.3f} %)"))
    report(f"realtime mode (medians of {reps}; every answer timed, late ones too)", rows)
    # 3. Lockstep at scale, and time to step 0.
    rows = []
    for scen, n, dur, extra in (("paper.toml", 3, 20.0, ()), ("ten_ships.toml", 10, 10.0, ()),
                                ("thirty_ships.toml", 30, 5.0, ()),
                                ("hundred_ships.toml", 100, 3.0, ("--vessels-per-process", "25"))):
        s = fleet_run(scen, dur, "--node-mode", "peer", "--no-auth", *extra)
        procs = len([k for k in s["pids"] if k.startswith("vessel-")])
        rows.append((f"{n} ships, {procs} vessel processes", f"{s['steps_per_s']:7.0f} steps/s "
                     f"({s['steps_per_s'] * 0.01:.2f}x real time); step 0 after {s['time_to_step0_s']:.2f} s"))
    report("lockstep at scale (peer nodes)", rows)
    # 4. Recorder throughput.
    runs = [recorder_throughput() for _ in range(reps)]
    rec, bare, got = median_of([r[0] for r in runs]), median_of([r[1] for r in runs]), min(r[2] for r in runs)
    report(f"recorder (medians of {reps})", [
        ("recorder, 100k state messages through the hub", f"{rec:9.0f} msgs/s, at least {got} of 100000 recorded"),
        ("bare mcap library writer, same messages", f"{bare:9.0f} msgs/s"),
        ("ratio", f"{rec / bare:.2f} (goal >= 0.5); each run: "
                  + ", ".join(f"{r[0] / r[1]:.2f}" for r in runs))])


if __name__ == "__main__":
    main()
