"""What a member flooding its own keys costs the others: the case study (authenticated hub) run
clean, with a second process holding vessel 1's credentials that puts on all four of vessel 1's
keys (cmd, guidance, feedback, events) as fast as it can for the whole run, and with the same
flooder under `nice 19` (what an operator can do at the OS level), side by side in one run, in
lockstep and in realtime; and beside the same process connected with the same credentials but
burning its core without a put ("busy"): on a 2-core host a process that takes a core costs the
fleet time whatever it sends, so what the flood itself costs is the flooded run against the busy
one. The host's load average is printed with the figures.

Lockstep: whether ships 2 and 3 are recorded byte for byte as in the clean run, and the steps per
second. Realtime: the late-step share (the issue's bound: within 1 point of the clean run), the
largest thrust ships 2 and 3 asked for and how far they ended from the clean realtime run. What is
measured is the hub's access control and size limit (launch/security.py) and the plant's and the
recorder's one-message-per-key-per-step budgets (fleet.topics.KeyBudget), on a shared host.

    .venv/bin/python bench/bench_flood.py [--quick] [--mode lockstep|realtime]
"""

from __future__ import annotations

import json
import os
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
spin = sys.argv[5:] == ["spin"]  # the same process, connected, burning its core without a put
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
                if not spin:
                    p.put(data)
            sent += 0 if spin else 100
print(sent)
"""


def run(out: Path, scen: str, mode: str, flood: str, seconds: float) -> tuple[dict, float, int]:
    """One `fleet run` (authenticated); with `flood` ("flood", or "nice": the flooder at nice 19), the
    flooder starts once vessel 1's credentials exist. Returns (summary, wall s, messages the flooder put)."""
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
        fl = subprocess.Popen([sys.executable, "-c", FLOODER, hub, str(creds), run_name, str(seconds),
                               *(["spin"] if flood == "busy" else [])], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              preexec_fn=(lambda: os.nice(19)) if flood == "nice" else None)
    _, err = p.communicate(timeout=900)
    wall = time.perf_counter() - t0
    sent = 0
    if fl is not None:
        fo, fe = fl.communicate(timeout=seconds + 60)
        sent = int(fo.strip() or 0) if fo.strip().isdigit() else 0
    (d,) = [x for x in out.iterdir() if x.is_dir()]
    if p.returncode != 0 and not (flood and (d / "summary.json").exists()):
        raise SystemExit(f"fleet run failed ({p.returncode}): {err[-2000:]}")
    s = json.loads((d / "summary.json").read_text())
    s["exit"] = p.returncode  # a flooded run may end incomplete: measured, and said
    s["error"] = err.strip().splitlines()[-1] if p.returncode else ""
    return s, wall, sent


# clean; beside a process holding vessel 1's credentials that burns a core without a put (what any
# busy process costs the fleet on this host: the baseline of a flood's own cost); flooded; flooded by
# a process at nice 19
VARIANTS = ("", "busy", "flood", "nice")


def main() -> None:
    sys.path.insert(0, str(ROOT / "tests"))
    import numpy as np
    from fleetrun import paper_scenario

    from fleet.scenario_toml import load_scenario
    from logging_tools.mcap_io import raw_messages, read_run

    quick = "--quick" in sys.argv
    modes = [sys.argv[sys.argv.index("--mode") + 1]] if "--mode" in sys.argv else ["lockstep", "realtime"]
    dur = 5.0 if quick else 20.0
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rows = []
        for mode in modes:
            scen = paper_scenario(tmp, dur, name=f"flood-{mode}")
            sc, _ = load_scenario(scen)
            res = {}
            for v in VARIANTS:
                out = tmp / f"{mode}-{v or 'clean'}"
                res[v] = (*run(out, scen, mode, v, dur + 30.0), next(y for y in out.iterdir() if y.is_dir()))
                print(f"  {mode} {v or 'clean'}: {res[v][1]:.1f} s wall, load {os.getloadavg()[0]:.1f}",
                      file=sys.stderr, flush=True)
            s0, _w0, _, d0 = res[""]
            if mode == "lockstep":
                a = raw_messages(d0 / "run.mcap")
                rate0 = sc.steps / s0["plant"]["wall_s"]
                for v in VARIANTS[1:]:
                    s1, w1, sent, d1 = res[v]
                    b = raw_messages(d1 / "run.mcap")
                    diff = [f"{i}/{k}" for i in (2, 3) for k in ("state", "cmd", "guidance")
                            if a[f"fleet/{d0.name}/ship/{i}/{k}"] != b[f"fleet/{d1.name}/ship/{i}/{k}"]]
                    r1 = read_run(d1 / "run.mcap", quiet=True)
                    stale = sum(1 for e in r1.events if e.kind == "stale" and e.ship in (2, 3))
                    rate1 = sc.steps / s1["plant"]["wall_s"]
                    steps_in_file = r1.clock_steps
                    rows += [(f"lockstep {v}: exit | steps in the file", f"{s1['exit']} | {steps_in_file} of "
                              f"{sc.steps + 1}" + (f" ({s1['error']})" if s1["error"] else "")),
                             (f"lockstep {v}: ships 2, 3 bytes equal the clean run", "yes" if not diff else
                              f"no ({', '.join(diff)}; {stale} stale-deadline events of ships 2, 3)"),
                             (f"lockstep {v}: steps/s clean | flooded | ratio",
                              f"{rate0:.0f} | {rate1:.0f} | {rate1 / rate0:.2f}"),
                             (f"lockstep {v}: flood messages put", f"{sent:,} ({sent / w1:,.0f}/s)"),
                             (f"lockstep {v}: plant rate_limited",
                              str(s1["plant"]["bad_messages"].get("rate_limited")))]
            else:
                r0 = read_run(d0 / "run.mcap", quiet=True)
                l0 = s0["timing"]["late_share"]
                tau0 = max(float(np.abs(r0.ships[i].tau).max()) for i in (2, 3))
                for v in VARIANTS[1:]:
                    s1, w1, sent, d1 = res[v]
                    r1 = read_run(d1 / "run.mcap", quiet=True)
                    l1 = s1["timing"]["late_share"]
                    dev = max(float(np.linalg.norm(r1.ships[i].eta[-1, :2] - r0.ships[i].eta[-1, :2])) for i in (2, 3))
                    tau = max(float(np.abs(r1.ships[i].tau).max()) for i in (2, 3))
                    lb = res["busy"][0]["timing"]["late_share"]
                    rows += [(f"realtime {v}: exit | steps in the file", f"{s1['exit']} | {r1.clock_steps} of "
                              f"{sc.steps + 1}" + (f" ({s1['error']})" if s1["error"] else "")),
                             (f"realtime {v}: late-step share clean | {v}", f"{100 * l0:.1f} % | {100 * l1:.1f} % "
                              f"(difference {100 * (l1 - l0):+.1f} points; bound 1)"),
                             (f"realtime {v}: late-step share beside the busy process | {v}",
                              f"{100 * lb:.1f} % | {100 * l1:.1f} % (difference {100 * (l1 - lb):+.1f} points)"),
                             (f"realtime {v}: ships 2, 3 largest |tau| clean | flooded", f"{tau0:.1f} N | {tau:.1f} N"),
                             (f"realtime {v}: ships 2, 3 end off the clean run", f"{dev:.3f} m"),
                             (f"realtime {v}: flood messages put", f"{sent:,} ({sent / w1:,.0f}/s)")]
        rows.append(("load average (1 min) before | after", f"{load0:.1f} | {os.getloadavg()[0]:.1f} "
                     f"on {os.cpu_count()} cores"))
        report(f"a member flooding its own keys, case study {dur:g} s, authenticated hub (shared host)", rows)


if __name__ == "__main__":
    main()
