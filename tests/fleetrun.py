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
import pytest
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


def wait_until(cond: Callable[[], object], what: str, timeout: float = 60.0, every: float = 0.02) -> object:
    """Poll `cond` until it returns something truthy, and return that; the timeout only stops a
    broken run."""
    deadline = time.monotonic() + timeout
    while not (v := cond()):
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(every)
    return v


def run_dir(out: Path) -> Path:
    (d,) = [p for p in Path(out).iterdir() if p.is_dir()]
    return d


def summary(d: Path) -> dict:
    return json.loads((d / "summary.json").read_text())


def skip_behind(late_share: float, stale_share: float) -> None:
    """Skip the rest of a test whose realtime run could not keep real time: its timing shows the
    machine's load, not the law, so what follows would be no test of the law."""
    pytest.skip(f"the machine could not keep real time ({100 * late_share:.1f} % of steps late, "
                f"{100 * stale_share:.1f} % of commands stale): the run shows the load, not the law")


def skip_unless_kept_up(s: dict) -> None:
    """`skip_behind` for a realtime run whose summary.json says it did not keep real time
    (`realtime_kept_up`, the report's own verdict); one that kept it goes on to every check."""
    assert s["mode"] == "realtime" and isinstance(s["realtime_kept_up"], bool), s.get("mode")
    if not s["realtime_kept_up"]:
        skip_behind(s["timing"]["late_share"], s["timing"]["stale_share"])
    assert s["realtime_warning"] is None  # kept up: the report says nothing against it


def realtime_run(out: Path, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """`fleet run ARGS --out OUT` of a realtime run that must succeed, unless it fell behind real
    time: a run behind by a loaded machine may end in any way (the law fed stale states diverges, a
    restarted node is still starting at the end), and then the test is skipped, saying so."""
    p = fleet("run", *args, "--out", str(out), timeout=timeout, check=False)
    if p.returncode != 0:
        skip_if_fell_behind(out)
        raise AssertionError(f"fleet run {' '.join(args)} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}")
    return p


def skip_if_fell_behind(out: Path) -> None:
    """For a run in `out` that failed: skip (`skip_unless_kept_up`) if it was a realtime run that fell
    behind real time; anything else returns, for the caller to fail on."""
    dirs = [d for d in Path(out).iterdir() if (d / "summary.json").exists()] if Path(out).exists() else []
    if len(dirs) == 1 and summary(dirs[0]).get("mode") == "realtime":
        skip_unless_kept_up(summary(dirs[0]))


def skip_unless_plant_kept_up(ended: dict, ships: int) -> None:
    """The same verdict from the plant's run_ended event, for a run with no recorder and vessels
    played by the test: its late steps over its steps, by the report's rule (`kept_real_time`).
    Its stale commands are the test's own doing (a played vessel falls silent on purpose), so they
    are said, not judged."""
    from logging_tools.report import kept_real_time

    steps = ended["steps"] + 1
    if not kept_real_time(ended["late_steps"] / steps, 0.0):
        skip_behind(ended["late_steps"] / steps, ended["stale_commands"] / (ships * steps))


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
    if p.returncode != 0:
        skip_if_fell_behind(out)  # a realtime run behind by the machine's load may end in any way
    assert p.returncode == 0, f"{stdout}\n{stderr}"
    return subprocess.CompletedProcess(argv, p.returncode, stdout, stderr)


def bad_message_reasons(s: zenoh.Session, run: str) -> tuple[set[str], zenoh.Subscriber]:
    """The reasons of the plant's bad_message events (it says each reason once) from now on, a set
    filled as they come: what a test that sends bad messages waits for before its session closes
    (a session closed at once drops what it still has queued). Keep the subscriber while waiting."""
    seen: set[str] = set()

    def on_event(sample: zenoh.Sample) -> None:
        try:
            e = m.decode("events", sample.payload.to_bytes())
        except m.BadMessage:
            return
        if e.kind == "bad_message" and isinstance(e.detail, dict):
            seen.add(str(e.detail.get("reason")))

    return seen, s.declare_subscriber(m.Keys(run).events, on_event)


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
