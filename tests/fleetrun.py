"""Test helper: run `fleet run` as a user would, in a subprocess, and find its run directory."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
import zenoh

from fleet import messages as m
from launch.zsession import BLOCK, free_port, make_config

ROOT = Path(__file__).resolve().parent.parent
PAPER = (ROOT / "scenarios" / "paper.toml").read_text()


def paper_scenario(tmp_path: Path, duration: float, faults: str = "", name: str = "faulty", base: str = PAPER,
                   mode: str | None = None, speed: float | None = None) -> str:
    """The paper's case study (or `base`), shortened, renamed, with these faults and this timing mode
    in the file; checked valid before any test runs it. Returns the file's path."""
    from fleet.scenario_toml import parse_scenario

    text = base.replace("duration = 200.0", f"duration = {duration}").replace('name = "paper"', f'name = "{name}"')
    if mode is not None:
        text = text.replace('mode = "lockstep"', f'mode = "{mode}"' + (f"\nspeed = {speed}" if speed else ""))
    text += "\n" + faults
    parse_scenario(text)
    f = tmp_path / f"{name}.toml"
    f.write_text(text)
    return str(f)


def fleet(*args: str, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run([sys.executable, "-m", "launch.cli", *args], capture_output=True, text=True, cwd=ROOT,
                       timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"fleet {' '.join(args)} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}")
    return p


def inprocess_bytes(sc, run: str, steps: int | None = None) -> dict[str, list[bytes]]:
    """Every message the in-process engine produces for a run, by key, in order."""
    from launch.inprocess import run_inprocess

    sent: dict[str, list[bytes]] = {}
    run_inprocess(sc, run, lambda k, b, ns: sent.setdefault(k, []).append(b), steps=steps, progress=False)
    return sent


def assert_same_bytes(mcap: Path, sent: dict[str, list[bytes]], run: str, ships, kinds=("state", "cmd", "guidance")):
    """The recorded messages of these ships and kinds equal the in-process engine's, byte for byte."""
    from logging_tools.mcap_io import raw_messages

    got = raw_messages(mcap)
    for sid in ships:
        for kind in kinds:
            key = f"fleet/{run}/ship/{sid}/{kind}"
            assert got.get(key) == sent[key], key
    return got


def run_dir(out: Path) -> Path:
    (d,) = [p for p in Path(out).iterdir() if p.is_dir()]
    return d


def summary(d: Path) -> dict:
    return json.loads((d / "summary.json").read_text())


def by_ship(rows: list[dict]) -> dict[int, dict]:
    """A report's list of per-ship objects by ship id."""
    return {r["ship"]: r for r in rows}


def node_counts(d: Path) -> dict[str, dict]:
    """The counts each node of run directory d put on the bus when it left (recorded with the run)."""
    from launch.runinfo import node_counts as counts

    return counts(d)


def run_with_side_session(args: list[str], out: Path, run: str, act: Callable[[zenoh.Session, Callable[[], int]], None],
                          timeout: float = 120.0) -> subprocess.CompletedProcess:
    """`fleet run ARGS` with its hub on a known port; `act(session, clock_step)` runs in a separate
    client session of this test while the fleet runs. Returns once the run has ended. The hub is an open
    one (`--no-auth`): these tests reach past the access control to the nodes' own checks (an
    authenticated member may still send malformed messages on its own keys);
    tests/test_hostile_network.py plays against the access control itself."""
    hub = f"tcp/127.0.0.1:{free_port()}"
    argv = [sys.executable, "-m", "launch.cli", "run", *args, "--out", str(out), "--quiet", "--listen", hub,
            "--run-name", run, "--no-auth"]
    p = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        session = None
        for _ in range(300):  # a client fails at once while the hub is not up yet
            try:
                session = zenoh.open(make_config("client", connect=[hub]))
                break
            except zenoh.ZError:
                time.sleep(0.1)
        assert session is not None, "the hub never came up"
        clock = {"step": -1}

        def on_clock(sample: zenoh.Sample) -> None:
            try:
                clock["step"] = max(clock["step"], m.decode("clock", sample.payload.to_bytes()).step)
            except m.BadMessage:  # a test may send hostile clocks itself
                pass

        with session as s:
            sub = s.declare_subscriber(m.Keys(run).clock, on_clock)
            act(s, lambda: clock["step"])
            sub.undeclare()
        stdout, stderr = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, f"{stdout}\n{stderr}"
    return subprocess.CompletedProcess(argv, p.returncode, stdout, stderr)


def documented_report_fields() -> list[re.Pattern]:
    """The report's JSON fields as docs/report-json.md lists them, as patterns (`<name>`: any key)."""
    paths = []
    for line in (ROOT / "docs" / "report-json.md").read_text().splitlines():
        if not line.startswith("| `"):
            continue
        first = line.split(" | ", 1)[0]
        names = re.findall(r"`([^`]+)`", first)
        for n in names:
            paths.append(names[0].rsplit(".", 1)[0] + n if n.startswith(".") else n)
    return [re.compile("[^.]+".join(re.escape(part) for part in re.split(r"<[^>]+>", p)) + "$") for p in paths]


def undocumented_report_fields(summary: dict) -> list[str]:
    """Every field path in a report (`a.b`, `a[].b`) that docs/report-json.md does not list."""
    seen: set[str] = set()

    def walk(o: object, path: str) -> None:
        if path:
            seen.add(path)
        if isinstance(o, dict):
            for k, v in o.items():
                walk(v, f"{path}.{k}" if path else k)
        elif isinstance(o, list) and o and all(isinstance(v, dict) for v in o):
            seen.add(path + "[]")
            for v in o:
                walk(v, path + "[]")

    walk(summary, "")
    seen = {p for p in seen if p + "[]" not in seen}  # a list of objects is documented as `name[]`
    pats = documented_report_fields()
    return sorted(p for p in seen if not any(r.match(p) or r.match(p + "[]") for r in pats))  # [] or empty


def decoded(got: dict[str, list[bytes]], key: str) -> list[dict]:
    """Every payload recorded on `key` (raw_messages), decoded to plain JSON values."""
    return [msgspec.json.decode(b) for b in got.get(key, [])]


def run_events(got: dict[str, list[bytes]], run: str, kind: str | None = None) -> list[dict]:
    """The run's events, the leader's and the vessels' own (each on its own key), in order of step."""
    ev = [e for key in got if key in (f"fleet/{run}/events", f"fleet/{run}/leader/events")
          or (key.startswith(f"fleet/{run}/ship/") and key.endswith("/events"))
          for e in decoded(got, key)]
    ev.sort(key=lambda e: (e["step"] if e["step"] is not None else -1))
    return [e for e in ev if kind is None or e["kind"] == kind]


def publish_once_under_way(sent: list[tuple[str, bytes]], before: int, after: int = 20
                           ) -> Callable[[zenoh.Session, Callable[[], int]], None]:
    """A side session's act (run_with_side_session): once the run's clock reaches step `after`, put
    every (key, payload) of `sent`, give the session a second to send them before it closes, and
    check that all of it went out while the run was going (before step `before`)."""
    def act(s: zenoh.Session, clock_step: Callable[[], int]) -> None:
        deadline = time.monotonic() + 60
        while clock_step() < after:
            assert time.monotonic() < deadline
            time.sleep(0.005)
        pubs: dict[str, object] = {}
        for k, data in sent:
            pub = pubs.get(k) or pubs.setdefault(k, s.declare_publisher(k, congestion_control=BLOCK))
            pub.put(data)
        time.sleep(1.0)  # a session closed at once drops what it still has queued
        assert clock_step() < before, clock_step()
    return act


def wait_for_progress(p: subprocess.Popen, t_min: float, timeout: float = 240.0) -> float:
    """Read `fleet run`'s progress lines (stderr, a plain line a second in a pipe: "t = 12.34 / ...")
    until one says the run is at simulated time `t_min` or later; returns that time. The timeout only
    stops a run that never gets there."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = p.stderr.readline()
        if not line:
            raise AssertionError(f"the run ended before t = {t_min} (exit {p.wait()})")
        found = re.match(r"\s*(?:\S+: )?t = \s*([0-9.]+)", line)
        if found and float(found.group(1)) >= t_min:
            return float(found.group(1))
    raise AssertionError(f"the run never got to t = {t_min}")


def gone(pid: int) -> bool:
    """No such process, or a zombie (dead; waiting for whoever adopted it to reap it)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] in ("Z", "X")


def children(pid: int) -> list[int]:
    """The processes whose parent is `pid` (from /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            out.append(int(d.name))
    return out
