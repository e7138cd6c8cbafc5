"""What a member flooding its own keys costs the others: the case study (authenticated hub) run
clean and with a second process holding vessel 1's credentials that puts on all four of vessel 1's
keys (cmd, guidance, feedback, events) as fast as it can for the whole run, side by side in one
run, in lockstep and in realtime.

Lockstep: ships 2 and 3 recorded byte for byte as the in-process engine makes them (a clean run),
and the steps per second with and without the flood. Realtime: the late-step share of the two runs
(the issue's bound: within 1 point of the clean run), the largest thrust ships 2 and 3 asked for and
how far they ended from the clean realtime run. The hub's downsampling (launch/security.py
rate_limits) and the plant's one-command-per-step budget (plant/gate.py CommandBudget) are what is
measured.

    .venv/bin/python bench/bench_flood.py [--quick]
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import ROOT, report

FLOODER = r"""
import sys, time, zenoh
from fleet import messages as m
from launch.security import configure_node, load_credentials
from launch.zsession import make_config
hub, creds, run, seconds = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
c = make_config("client", connect=[hub])
configure_node(c, load_credentials(creds))
k = m.Keys(run)
ev = m.encode(m.Event(1, 1.0, "member_lost", 2, "flood", 10))
cmd = m.encode(m.Command(1, 2, 10, 0.1, (1.0, 0.0, 0.0)))  # of ship 2 on ship 1's key: refused
junk = b'{"flood": true}'
sent = 0
with zenoh.open(c) as s:
    pubs = [(s.declare_publisher(k.cmd(1)), cmd), (s.declare_publisher(k.guidance(1)), junk),
            (s.declare_publisher(k.feedback(1)), junk), (s.declare_publisher(k.ship_events(1)), ev)]
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for p, data in pubs:
            for _ in range(100):
                p.put(data)
            sent += 100
print(sent)
"""


def run(out: Path, scen: str, mode: str, flood: bool, seconds: float) -> tuple[dict, float, int]:
    """One `fleet run` (authenticated); with `flood`, the flooder starts once vessel 1's credentials
    exist. Returns (summary, wall s, messages the flooder put)."""
    from launch.zsession import free_port

    hub = f"tcp/127.0.0.1:{free_port()}"
    args = [sys.executable, "-m", "launch.cli", "run", scen, "--out", str(out), "--quiet", "--listen", hub,
            "--mode", mode]
    t0 = time.perf_counter()
    p = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    fl = None
    if flood:
        while not list(out.glob("*/.auth/vessel-1.json")) and p.poll() is None:
            time.sleep(0.02)
        time.sleep(0.3)
        creds = next(iter(out.glob("*/.auth/vessel-1.json")))
        run_name = creds.parent.parent.name
        fl = subprocess.Popen([sys.executable, "-c", FLOODER, hub, str(creds), run_name, str(seconds)], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, err = p.communicate(timeout=900)
    wall = time.perf_counter() - t0
    sent = 0
    if fl is not None:
        fo, fe = fl.communicate(timeout=seconds + 60)
        sent = int(fo.strip() or 0) if fo.strip().isdigit() else 0
    if p.returncode != 0:
        raise SystemExit(f"fleet run failed ({p.returncode}): {err[-2000:]}")
    (d,) = [x for x in out.iterdir() if x.is_dir()]
    return json.loads((d / "summary.json").read_text()), wall, sent


def main() -> None:
    sys.path.insert(0, str(ROOT / "tests"))
    from fleetrun import paper_scenario

    from fleet.scenario_toml import load_scenario
    from logging_tools.mcap_io import raw_messages, read_run

    quick = "--quick" in sys.argv
    dur = 5.0 if quick else 20.0
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rows = []
        for mode in ("lockstep", "realtime"):
            scen = paper_scenario(tmp, dur, name=f"flood-{mode}")
            res = {}
            for flood in (False, True):
                out = tmp / f"{mode}-{'flood' if flood else 'clean'}"
                res[flood] = (*run(out, scen, mode, flood, dur + 30.0), out)
            (sc, _), (s0, _w0, _, o0), (s1, w1, sent, o1) = load_scenario(scen), res[False], res[True]
            d0, d1 = [next(y for y in o.iterdir() if y.is_dir()) for o in (o0, o1)]
            if mode == "lockstep":
                a, b = raw_messages(d0 / "run.mcap"), raw_messages(d1 / "run.mcap")
                same = all(a[f"fleet/{d0.name}/ship/{i}/{k}"] == b[f"fleet/{d1.name}/ship/{i}/{k}"]
                           for i in (2, 3) for k in ("state", "cmd", "guidance"))
                rate0, rate1 = sc.steps / s0["plant"]["wall_s"], sc.steps / s1["plant"]["wall_s"]
                rows += [("lockstep: ships 2, 3 bytes equal the clean run", str(same)),
                         ("lockstep steps/s clean | flooded | ratio",
                          f"{rate0:.0f} | {rate1:.0f} | {rate1 / rate0:.2f}"),
                         ("lockstep flood messages put", f"{sent:,} ({sent / w1:,.0f}/s)"),
                         ("lockstep plant rate_limited", str(s1["plant"]["bad_messages"].get("rate_limited")))]
            else:
                l0, l1 = s0["timing"]["late_share"], s1["timing"]["late_share"]
                r0, r1 = read_run(d0 / "run.mcap", quiet=True), read_run(d1 / "run.mcap", quiet=True)
                import numpy as np

                dev = max(float(np.linalg.norm(r1.ships[i].eta[-1, :2] - r0.ships[i].eta[-1, :2])) for i in (2, 3))
                tau = max(float(np.abs(r1.ships[i].tau).max()) for i in (2, 3))
                tau0 = max(float(np.abs(r0.ships[i].tau).max()) for i in (2, 3))
                rows += [("realtime late-step share clean | flooded", f"{100 * l0:.1f} % | {100 * l1:.1f} % "
                          f"(difference {100 * (l1 - l0):+.1f} points; bound 1)"),
                         ("realtime ships 2, 3 largest |tau| clean | flooded", f"{tau0:.1f} N | {tau:.1f} N"),
                         ("realtime ships 2, 3 end off the clean run", f"{dev:.3f} m"),
                         ("realtime flood messages put", f"{sent:,} ({sent / w1:,.0f}/s)")]
        report(f"a member flooding its own keys, case study {dur:g} s, authenticated hub (2 cores, shared)", rows)


if __name__ == "__main__":
    main()
