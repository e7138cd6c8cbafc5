"""The floor: a bare Zenoh lockstep harness with the simulator's process layout and message sizes
and no numerics. Roles: plant (publishes clock + states, waits for every command), vessel (answers
each state with command + guidance bytes), record (writes every sample to MCAP), and, for
strategic path following, leader (one more hop per step, wired like launch/leader_node.py in
lockstep: leader(k) goes out from the callback that brings the last feedback(k - 1), leader(0) once
every vessel and the recorder are up; a vessel answers state(k) once it also holds leader(k), with
command, feedback and guidance in that order).

    python bench/floor.py plant|vessel|record|leader HUB SHIPS STEPS [SHIP|OUT] [MODE] [leader]

The trailing `leader` runs the layout with the leader (every role must be given it). Message sizes
(bytes) come from $FLOOR_SIZES, a JSON object such as {"state": 300, "leader": 200} (the bench
measures them from a real recording); kinds it leaves out keep the defaults below.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

from common import ROOT  # noqa: F401  (puts the repo on sys.path)

from launch.zsession import install_signal_handlers, node_session, publisher

# Defaults when $FLOOR_SIZES does not say (bytes): the case study's messages.
SIZES = {"state": 290, "cmd": 110, "guidance": 550, "clock": 50, "feedback": 200, "leader": 190}
SIZES.update({k: int(v) for k, v in json.loads(os.environ.get("FLOOR_SIZES", "{}")).items()})
STATE, CMD, GUIDANCE, CLOCK, FEEDBACK, LEADER = (SIZES[k] for k in
                                                 ("state", "cmd", "guidance", "clock", "feedback", "leader"))


def plant(hub: str, ships: int, steps: int, mode: str, with_leader: bool) -> None:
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
        while len(alive) < ships + 1 + int(with_leader):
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


def vessel(hub: str, ship: int, mode: str, with_leader: bool) -> None:
    with node_session(hub, mode) as s:
        cmd = publisher(s, f"floor/ship/{ship}/cmd")
        guid = publisher(s, f"floor/ship/{ship}/guidance")
        fb = publisher(s, f"floor/ship/{ship}/feedback")
        c, g, f = bytes(CMD), bytes(GUIDANCE), bytes(FEEDBACK)
        lock = threading.Lock()
        n = {"state": 0, "leader": 0, "answered": 0}  # samples in so far; the n-th of each is step n - 1

        def on_state(_sample) -> None:
            if not with_leader:
                cmd.put(c)
                guid.put(g)
                return
            on_any("state")

        def on_any(kind: str) -> None:
            with lock:
                n[kind] += 1
                while n["answered"] < min(n["state"], n["leader"]):  # state(k) and leader(k) both in
                    n["answered"] += 1
                    cmd.put(c)
                    fb.put(f)
                    guid.put(g)

        subs = [s.declare_subscriber(f"floor/ship/{ship}/state", on_state)]
        if with_leader:
            subs.append(s.declare_subscriber("floor/leader", lambda _s: on_any("leader")))
        end = threading.Event()
        subs.append(s.declare_subscriber("floor/end", lambda _s: end.set()))
        tok = s.liveliness().declare_token(f"floor/alive/vessel/{ship}")
        while not end.wait(0.5):
            pass
        _ = (subs, tok)


def leader(hub: str, ships: int, steps: int, mode: str) -> None:
    with node_session(hub, mode) as s:
        pub = publisher(s, "floor/leader")
        data = bytes(LEADER)
        lock = threading.Lock()
        n = {"feedback": 0, "sent": 0}

        def on_feedback(_sample) -> None:
            with lock:
                n["feedback"] += 1
                # leader(k) once feedback(k - 1) of every vessel is in
                while 0 < n["sent"] < steps and ships * n["sent"] <= n["feedback"]:
                    n["sent"] += 1
                    pub.put(data)

        sub = s.declare_subscriber("floor/ship/*/feedback", on_feedback)
        up: set[str] = set()
        lv = s.liveliness().declare_subscriber("floor/alive/**", lambda smp: up.add(str(smp.key_expr)), history=True)
        end = threading.Event()
        sub2 = s.declare_subscriber("floor/end", lambda _s: end.set())
        tok = s.liveliness().declare_token("floor/alive/leader/0")
        while len([k for k in up if "/vessel/" in k or "/recorder/" in k]) < ships + 1:
            time.sleep(0.01)
        with lock:  # leader(0): every vessel and the recorder are up
            n["sent"] = 1
            pub.put(data)
        while not end.wait(0.5):
            pass
        _ = (sub, lv, sub2, tok)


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
    lead = len(sys.argv) > 7 and sys.argv[7] == "leader"
    if role == "plant":
        plant(hub, ships, steps, mode, lead)
    elif role == "vessel":
        vessel(hub, int(sys.argv[5]), mode, lead)
    elif role == "leader":
        leader(hub, ships, steps, mode)
    else:
        record(hub, sys.argv[5], mode)
