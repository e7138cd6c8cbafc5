"""How soon process faults land and are noticed in realtime, in wall time: the measurements the
realtime fault tests (tests/test_realtime_faults.py) used to bound and now leave here, as they
depend on the machine's load, not on the simulator's rules.

    .venv/bin/python bench/bench_fault_timing.py

Two 10 s realtime runs of the paper's case, one after the other: ship 3 killed at 2 s and restarted
at 4 s (speed 1), ship 2 frozen at 2 s for 4 s (speed 2). Printed: how long after the recorder got
state 200 the launcher's SIGKILL / SIGSTOP landed, whether the clock kept its pace (the kill 2 s
of wall time after step 0), how soon the plant marked the member lost (a kill: the socket closes;
a freeze: the lease runs out, about 1 s), the restart's rejoin, the freeze-to-thaw wall time (2 s
at speed 2) and the plant's whole wall time, beside what each would be on an idle machine. The
run's own verdict (`realtime_kept_up`) is printed too: a run that fell behind measures the load.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from common import ROOT, report

from fleet import messages as m

KILL = '[[faults]]\nkind = "kill"\nship = 3\nt = 2.0\n\n[[faults]]\nkind = "restart"\nship = 3\nt = 4.0\n'
FREEZE = '[[faults]]\nkind = "freeze"\nship = 2\nt = 2.0\nduration = 4.0\n'


def run(d: Path, name: str, faults: str, speed: float) -> tuple[dict, object]:
    from logging_tools.mcap_io import read_run

    text = (ROOT / "scenarios" / "paper.toml").read_text()
    text = text.replace("duration = 200.0", "duration = 10.0").replace('name = "paper"', f'name = "{name}"')
    f = d / f"{name}.toml"
    f.write_text(text + "\n" + faults)
    out = d / name
    p = subprocess.run([sys.executable, "-m", "launch.cli", "run", str(f), "--mode", "realtime", "--speed",
                        str(speed), "--out", str(out), "--quiet", "--run-name", name], cwd=ROOT, capture_output=True,
                       text=True, timeout=300, env={**os.environ, "PYTHONPATH": str(ROOT)})
    rdir = out / name
    if p.returncode != 0:  # the figures of a run that failed are still figures, and the line says so
        print(f"note: {name}: fleet run exited {p.returncode}: {p.stderr.strip().splitlines()[-2:]}", flush=True)
        if not (rdir / "summary.json").exists():
            sys.exit(p.stderr[-2000:])
    return json.loads((rdir / "summary.json").read_text()), read_run(rdir / "run.mcap")


def state_walls(data: object, ship: int = 1) -> dict[int, float]:
    """Wall time (s) at which the recorder got each step's state of `ship` (the publish time)."""
    from mcap.reader import make_reader

    out = {}
    with open(data.path, "rb") as fh:
        for _, _, msg in make_reader(fh).iter_messages(topics=[f"ship/{ship}/state"]):
            out[m.decode("state", msg.data).step] = msg.publish_time / 1e9
    return out


def one(events: list, kind: str, ship: int, action: str | None = None):
    got = [e for e in events if e.kind == kind and e.ship == ship
           and (action is None or (isinstance(e.detail, dict) and e.detail.get("action") == action))]
    return got[0] if got else None


def wall_of(e: object) -> float | None:
    return e.detail["wall"] if e is not None and isinstance(e.detail, dict) and "wall" in e.detail else None


def since(later: float | None, earlier: float | None, unit: str = "ms") -> str:
    """later - earlier, in ms or s; "did not happen" where either is missing (a loaded machine)."""
    if later is None or earlier is None:
        return "did not happen"
    d = later - earlier
    return f"{1000 * d:7.1f} ms" if unit == "ms" else f"{d:7.3f} s"


def main() -> None:
    rows = []
    with tempfile.TemporaryDirectory() as td:
        d = Path(td)
        s, data = run(d, "benchkill", KILL, 1.0)
        wall = state_walls(data)
        killed = wall_of(one(data.events, "fault_applied", 3, "kill"))
        restarted = wall_of(one(data.events, "fault_applied", 3, "restart"))
        lost = one(data.events, "member_lost", 3)
        back = one(data.events, "member_rejoined", 3)
        rows += [("kill run kept real time (realtime_kept_up)", f"{s.get('realtime_kept_up')}"),
                 ("SIGKILL after the recorder got state 200", since(killed, wall.get(200))),
                 ("restart after state 400", since(restarted, wall.get(400))),
                 ("kill after step 0 (idle: 2.000 s)", since(killed, wall.get(0), "s")),
                 ("kill noticed: member_lost after the SIGKILL", since(wall_of(lost), killed)),
                 ("restart to rejoin, simulation time", since(None if back is None else back.t, 4.0, "s"))]
        s, data = run(d, "benchfreeze", FREEZE, 2.0)
        wall = state_walls(data)
        froze = wall_of(one(data.events, "fault_applied", 2, "freeze"))
        thawed = wall_of(one(data.events, "fault_applied", 2, "thaw"))
        lost = one(data.events, "member_lost", 2)
        rows += [("freeze run kept real time (realtime_kept_up)", f"{s.get('realtime_kept_up')}"),
                 ("SIGSTOP after the recorder got state 200", since(froze, wall.get(200))),
                 ("freeze to thaw, wall (idle: 2.000 s at speed 2)", since(thawed, froze, "s")),
                 ("freeze noticed: member_lost after the SIGSTOP (the lease, ~1 s)", since(wall_of(lost), froze, "s")),
                 ("plant wall time, 10 s at speed 2 (idle: 5.0 s)", f"{s['plant']['wall_s']:7.2f} s")]
    load = os.getloadavg()
    report(f"process faults in realtime, wall time (load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f})", rows)


if __name__ == "__main__":
    main()
