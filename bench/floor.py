"""The floor: a bare Zenoh lockstep harness with the simulator's process layout and message sizes
and no numerics. Roles: plant (publishes clock + states, waits for every command), vessel (answers
each state with guidance + command bytes), record (writes every sample to MCAP).

    python bench/floor.py plant|vessel|record HUB SHIPS STEPS [SHIP]
"""

from __future__ import annotations

import json
import sys
import threading
import time

from common import ROOT  # noqa: F401  (puts the repo on sys.path)

from launch.zsession import install_signal_handlers, node_session, publisher

# Sizes of the real messages of the case study (bytes): state, command, guidance, clock.
STATE, CMD, GUIDANCE, CLOCK = 150, 110, 470, 50


def plant(hub: str, ships: int, steps: int, mode: str) -> None:
    with node_session(hub, mode) as s:
        pubs = [publisher(s, f"floor/ship/{i}/state") for i in range(1, ships + 1)]
        clock = publisher(s, "floor/clock")
        cond = threading.Condition()
        got = [0]

        def on_cmd(_sample) -> None:
            with cond:
                got[0] += 1
                cond.notify()

        sub = s.declare_subscriber("floor/ship/*/cmd", on_cmd)
        alive = set()
        lv = s.liveliness().declare_subscriber("floor/alive/**", lambda smp: alive.add(str(smp.key_expr)), history=True)
        while len(alive) < ships + 1:
            time.sleep(0.01)
        state = bytes(STATE)
        t0 = time.perf_counter()
        for k in range(steps):
            clock.put(bytes(CLOCK))
            for p in pubs:
                p.put(state)
            with cond:
                while got[0] < ships * (k + 1):
                    cond.wait(1.0)
        wall = time.perf_counter() - t0
        publisher(s, "floor/end").put(b"end")
        print(json.dumps({"steps_per_s": steps / wall, "wall_s": wall}), flush=True)
        _ = (sub, lv)


def vessel(hub: str, ship: int, mode: str) -> None:
    with node_session(hub, mode) as s:
        cmd = publisher(s, f"floor/ship/{ship}/cmd")
        guid = publisher(s, f"floor/ship/{ship}/guidance")
        c, g = bytes(CMD), bytes(GUIDANCE)

        def on_state(_sample) -> None:
            guid.put(g)
            cmd.put(c)

        sub = s.declare_subscriber(f"floor/ship/{ship}/state", on_state)
        end = threading.Event()
        sub2 = s.declare_subscriber("floor/end", lambda _s: end.set())
        tok = s.liveliness().declare_token(f"floor/alive/vessel/{ship}")
        while not end.wait(0.5):
            pass
        _ = (sub, sub2, tok)


def record(hub: str, out: str, mode: str) -> None:
    from mcap.writer import CompressionType, Writer

    with node_session(hub, mode) as s, open(out, "wb") as f:
        w = Writer(f, chunk_size=262144, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema("raw", "jsonschema", b"{}")
        chans: dict[str, int] = {}
        lock = threading.Lock()
        end = threading.Event()

        def on(sample) -> None:
            key = str(sample.key_expr)
            if key == "floor/end":
                end.set()
                return
            with lock:
                ch = chans.get(key)
                if ch is None:
                    ch = chans[key] = w.register_channel(key, "json", sid)
                w.add_message(ch, log_time=time.time_ns(), data=sample.payload.to_bytes(), publish_time=0)

        sub = s.declare_subscriber("floor/**", on)
        tok = s.liveliness().declare_token("floor/alive/recorder/0")
        while not end.wait(0.5):
            pass
        time.sleep(0.2)
        with lock:
            w.finish()
        _ = (sub, tok)


if __name__ == "__main__":
    install_signal_handlers()
    role, hub, ships, steps = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    mode = sys.argv[6] if len(sys.argv) > 6 else "client"
    if role == "plant":
        plant(hub, ships, steps, mode)
    elif role == "vessel":
        vessel(hub, int(sys.argv[5]), mode)
    else:
        record(hub, sys.argv[5], mode)
