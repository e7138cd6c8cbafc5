"""`fleet run` (distributed): hub, plant, recorder and one process per vessel; supervision, faults,
progress, clean shutdown, and the report at the end.

Every child runs in its own process group with a parent-death signal, so Ctrl-C, an error or even a
SIGKILL of the launcher never leaves a process behind. The launcher hosts the Zenoh router (Rust
threads), so nothing runs in the child between fork and exec (no `preexec_fn`): the child sets its
parent-death signal itself, from $FLEET_PARENT_PID and $FLEET_DEATH_SIGNAL (`launch.nodes.die_with_launcher`).
A plant that exits with code 3 met a non-finite number (the simulation diverged): the launcher exits 3
too, with the plant's message, as `fleet run --engine inprocess` does. Each child's output goes to
runs/<run>/logs/<name>.log; a child that dies unexpectedly is reported with its exit code and the
last lines of that log.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import msgspec
import zenoh

from fleet import messages as m
from fleet.scenario import PROCESS_FAULT_KINDS, Scenario
from launch.nodes import DEATH_SIGNAL_ENV, PARENT_PID_ENV
from launch.runinfo import new_run_dir, node_counts
from launch.zsession import free_port, open_hub, publisher

if TYPE_CHECKING:
    from logging_tools.live import LiveView

ROOT = Path(__file__).resolve().parent.parent
EXIT_DIVERGED = 3  # what `fleet run` (either engine) and a node exit with on a NonFiniteError
DIVERGED_PREFIX = "error: the simulation diverged"


@dataclass
class Child:
    name: str
    argv: list[str]
    log: Path
    proc: subprocess.Popen | None = None
    expected_exit: bool = False
    frozen: bool = False

    def start(self, cwd: Path) -> None:
        # The recorder gets SIGTERM when the launcher dies, so it finishes its file; the others get
        # SIGKILL, which also reaches a frozen (SIGSTOPped) process. The child asks for it itself. Start
        # children from the main thread only: the signal comes when the *thread* that forked the child ends.
        sig = signal.SIGTERM if self.name == "recorder" else signal.SIGKILL
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{PARENT_PID_ENV: str(os.getpid()), DEATH_SIGNAL_ENV: sig.name})
        with open(self.log, "ab") as f:
            # own process group: a Ctrl-C in the terminal reaches the launcher only, which stops the
            # fleet in order
            self.proc = subprocess.Popen(self.argv, stdout=f, stderr=subprocess.STDOUT, cwd=cwd, env=env,
                                         process_group=0)
        self.expected_exit = False

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            try:
                os.kill(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def tail(self, n: int = 12) -> str:
        try:
            lines = self.log.read_text(errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return "\n".join("    " + ln for ln in lines[-n:])


@dataclass
class Fleet:
    sc: Scenario
    run: str
    rdir: Path
    hub: str
    node_mode: str
    vessels_per_process: int
    children: dict[str, Child] = field(default_factory=dict)
    alive_keys: set[str] = field(default_factory=set)
    clock_step: int = -1
    ended: threading.Event = field(default_factory=threading.Event)
    end_detail: dict = field(default_factory=dict)  # the plant's run_ended event, as the launcher got it
    fault_queue: list = field(default_factory=list)
    applied: list[dict] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def node_argv(self, role: str, *extra: str) -> list[str]:
        return [sys.executable, "-m", "launch.cli", role, "--connect", self.hub, "--run", self.run,
                "--node-mode", self.node_mode, *extra]

    def vessel_groups(self) -> list[list[int]]:
        ids, k = self.sc.ship_ids, max(1, self.vessels_per_process)
        return [ids[i:i + k] for i in range(0, len(ids), k)]

    def build(self) -> None:
        logs = self.rdir / "logs"
        logs.mkdir(exist_ok=True)
        self.children["recorder"] = Child("recorder", self.node_argv("record", "--out", str(self.rdir / "run.mcap")),
                                          logs / "recorder.log")
        self.children["plant"] = Child("plant", self.node_argv("plant", "--quiet"), logs / "plant.log")
        if self.sc.path_following:
            self.children["leader"] = Child("leader", self.node_argv("leader"), logs / "leader.log")
        for g in self.vessel_groups():
            name = "vessel-" + "-".join(map(str, g))
            self.children[name] = Child(name, self.node_argv("vessel", "--ship", ",".join(map(str, g))),
                                        logs / f"{name}.log")

    def vessel_child(self, ship: int) -> Child:
        for name, c in self.children.items():
            if name.startswith("vessel-") and str(ship) in name.split("-")[1:]:
                return c
        raise KeyError(ship)

    # -- zenoh callbacks on the hub session ------------------------------------------------------
    def on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive_keys.add(key)
            else:
                self.alive_keys.discard(key)

    def poll_clock(self, sub: zenoh.Subscriber) -> None:
        sample = sub.try_recv()
        if sample is None:
            return
        try:
            self.clock_step = m.decode("clock", sample.payload.to_bytes()).step
        except (msgspec.DecodeError, msgspec.ValidationError):
            pass

    def on_event(self, sample: zenoh.Sample) -> None:
        try:
            ev = m.decode("events", sample.payload.to_bytes())
        except (msgspec.DecodeError, msgspec.ValidationError):
            return
        if ev.kind == "fault_due":
            with self.lock:
                self.fault_queue.append(ev)
        elif ev.kind == "run_ended":
            self.end_detail = ev.detail if isinstance(ev.detail, dict) else {}
            self.ended.set()

    def expected_alive(self) -> set[str]:
        keys = m.Keys(self.run)
        leader = {keys.alive("leader", 0)} if self.sc.path_following else set()
        return ({keys.alive("vessel", s) for s in self.sc.ship_ids} | {keys.alive("plant", 0)}
                | {keys.alive("recorder", 0)} | leader)


def launch(sc: Scenario, text: str, a: argparse.Namespace) -> int:
    from launch.runinfo import Progress

    if a.vessels_per_process > 1 and any(isinstance(f, PROCESS_FAULT_KINDS) and f.target == "ship"
                                         for f in sc.faults):
        print("error: kill, restart and freeze act on a vessel's whole process; run them with "
              "--vessels-per-process 1", file=sys.stderr)
        return 2
    hub = a.listen or f"tcp/127.0.0.1:{free_port()}"
    t_launch = time.perf_counter()
    try:
        session = open_hub(hub)
    except zenoh.ZError as exc:
        print(f"error: cannot open the hub on {hub}: {exc}", file=sys.stderr)
        return 2
    try:
        run, rdir = new_run_dir(a.out, sc.name, a.run_name)
    except ValueError as exc:
        session.close()
        print(f"error: {exc}", file=sys.stderr)
        return 2
    fleet = Fleet(sc, run, rdir, hub, a.node_mode, a.vessels_per_process)
    signal.signal(signal.SIGTERM, _terminate)  # SIGTERM stops the fleet like Ctrl-C does
    fleet.build()
    keys = m.Keys(run)
    rc = 0
    interrupted = False
    try:
        q_scenario = session.declare_queryable(keys.scenario, lambda q: q.reply(keys.scenario, text.encode()))
        subs = [session.liveliness().declare_subscriber(f"{keys.root}/alive/**", fleet.on_alive, history=True),
                # newest clock sample only, kept on the Rust side: no Python callback per step
                session.declare_subscriber(keys.clock, zenoh.handlers.RingChannel(1)),
                session.declare_subscriber(keys.events, fleet.on_event)]
        pub_events = publisher(session, keys.events)
        live = None
        if getattr(a, "rerun", False) or getattr(a, "rerun_save", None):
            from logging_tools.live import start_live_view

            live = start_live_view(sc, run, getattr(a, "rerun_save", None))
            if live is not None:
                subs.extend(live.subscribe(session, run))  # states, guidance, commands, events
        for c in fleet.children.values():
            c.start(ROOT)
        n_vessel = sum(n.startswith("vessel-") for n in fleet.children)
        others = ", leader" if "leader" in fleet.children else ""
        print(f"run {run}: hub {hub}, {len(fleet.children)} processes "
              f"(plant, recorder{others}, {n_vessel} vessel) -> {rdir}", file=sys.stderr)
        # Wait until every node is alive before step 0 (the plant waits for the same tokens).
        want = fleet.expected_alive()
        last = 0.0
        while True:
            with fleet.lock:
                up = len(want & fleet.alive_keys)
            fleet.poll_clock(subs[1])
            if up == len(want) or fleet.clock_step >= 0:
                break
            dead = [c for c in fleet.children.values() if not c.alive()]
            if dead:
                for c in dead:
                    rc = _report_death(c, rc)
                return _finish(fleet, session, rc, t_launch, None, False, live)
            if time.perf_counter() - last > 1.0 and not a.quiet:
                print(f"waiting for the fleet: {up}/{len(want)} alive", file=sys.stderr)
                last = time.perf_counter()
            time.sleep(0.01)
        t_alive = time.perf_counter() - t_launch
        prog = Progress(sc.steps, sc.timing.dt, not a.quiet, "")
        while not fleet.ended.is_set():
            _apply_due_faults(fleet, pub_events, ROOT)
            for c in list(fleet.children.values()):
                if not c.alive() and not c.expected_exit and c.proc is not None:
                    if c.name == "plant" and fleet.ended.wait(1.0):
                        break
                    rc = _report_death(c, rc)
                    c.expected_exit = True
                    if c.name in ("plant",):
                        raise _RunFailed()
            fleet.poll_clock(subs[1])
            if fleet.clock_step >= 0:
                prog.update(fleet.clock_step)
            time.sleep(0.005)
        _ = (q_scenario, subs)
    except _RunFailed:
        pass  # rc says how (1, or 3 if the plant's simulation diverged)
    except KeyboardInterrupt:
        interrupted = True
        rc = 130
        print("\ninterrupted: stopping the fleet", file=sys.stderr)
    return _finish(fleet, session, rc, t_launch, locals().get("t_alive"), interrupted, locals().get("live"))


class _RunFailed(Exception):
    pass


def _terminate(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


def _diverged_line(c: Child) -> str | None:
    """The node's own 'error: the simulation diverged (...)' line from its log, if there is one."""
    try:
        lines = c.log.read_text(errors="replace").splitlines()
    except OSError:
        return None
    return next((ln for ln in reversed(lines) if ln.startswith(DIVERGED_PREFIX)), None)


def _report_death(c: Child, rc: int) -> int:
    """Say how child `c` failed; returns the launcher's exit code from then on: 3 if any node's
    simulation diverged, else 1."""
    code = c.proc.returncode if c.proc else None
    rc = EXIT_DIVERGED if EXIT_DIVERGED in (rc, code) else 1
    if code == EXIT_DIVERGED:
        # the node met a non-finite number (`launch.cli.main` maps NonFiniteError to 3): say what
        # `fleet run --engine inprocess` says, and where to look
        line = _diverged_line(c) or f"{DIVERGED_PREFIX} (a non-finite number); no non-finite number is ever sent"
        print(f"{line}\n  ({c.name}, pid {c.pid}, exited with code {code}; its log: {c.log})", file=sys.stderr)
        return rc
    how = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
    print(f"error: {c.name} (pid {c.pid}) died unexpectedly with {how}; last lines of {c.log}:\n{c.tail()}",
          file=sys.stderr)
    return rc


def _apply_due_faults(fleet: Fleet, pub_events: zenoh.Publisher, root: Path) -> None:
    with fleet.lock:
        due, fleet.fault_queue = fleet.fault_queue, []
    for ev in due:
        d = ev.detail if isinstance(ev.detail, dict) else {}
        action, ship = d.get("action"), ev.ship
        t_wall = time.time()
        info = {"action": action, "index": d.get("index"), "t": ev.t, "wall": t_wall}
        try:
            if isinstance(action, str) and action.startswith("leader_"):
                _apply_leader_fault(fleet, action[len("leader_"):], info, root)
            elif action == "kill":
                c = fleet.vessel_child(ship)
                c.expected_exit = True
                c.signal(signal.SIGKILL)
                info["pid"] = c.pid
            elif action == "restart":
                c = fleet.vessel_child(ship)
                if c.alive():
                    c.signal(signal.SIGKILL)
                    c.proc.wait(5)
                if not fleet.children["recorder"].alive() and "--recorder-wait" not in c.argv:
                    c.argv = [*c.argv, "--recorder-wait", "0"]  # a recorder_kill came first: none to wait for
                c.start(root)
                info["pid"] = c.pid
            elif action == "freeze":
                c = fleet.vessel_child(ship)
                c.signal(signal.SIGSTOP)
                c.frozen = True
                info["pid"] = c.pid
            elif action == "thaw":
                c = fleet.vessel_child(ship)
                c.signal(signal.SIGCONT)
                c.frozen = False
            elif action == "recorder_kill":
                c = fleet.children["recorder"]
                c.expected_exit = True
                c.signal(signal.SIGKILL)
                if c.proc is not None:
                    c.proc.wait(5)  # gone before a restart in the same batch asks whether it is alive
        except KeyError:
            info["error"] = f"no process for ship {ship}"
        fleet.applied.append(info)
        pub_events.put(m.encode(m.Event(m.SCHEMA_VERSION, ev.t, "fault_applied", ship, info, ev.step)))


def _apply_leader_fault(fleet: Fleet, action: str, info: dict, root: Path) -> None:
    """kill / restart / freeze / thaw of the formation leader's process (path following). A restarted
    leader finds the fleet under way and rebuilds from the members' feedback."""
    c = fleet.children["leader"]
    if action == "kill":
        c.expected_exit = True
        c.signal(signal.SIGKILL)
    elif action == "restart":
        if c.alive():
            c.signal(signal.SIGKILL)
            c.proc.wait(5)
        if not fleet.children["recorder"].alive() and "--no-recorder" not in c.argv:
            c.argv = [*c.argv, "--no-recorder"]
        c.start(root)
    elif action == "freeze":
        c.signal(signal.SIGSTOP)
        c.frozen = True
    elif action == "thaw":
        c.signal(signal.SIGCONT)
        c.frozen = False
    info["pid"] = c.pid


def _stop_children(fleet: Fleet, grace_s: float = 5.0) -> None:
    """Plant first (no more states), then vessels, then the recorder (finishes its file)."""
    order = (["plant"] + [n for n in fleet.children if n.startswith("vessel-")]
             + [n for n in fleet.children if n == "leader"] + ["recorder"])
    for name in order:
        c = fleet.children[name]
        if c.frozen:
            c.signal(signal.SIGCONT)
        c.signal(signal.SIGTERM)
        if name == "plant" and c.proc is not None:
            try:
                c.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                pass
    deadline = time.monotonic() + grace_s
    for c in fleet.children.values():
        if c.proc is None:
            continue
        try:
            c.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.signal(signal.SIGKILL)
            c.proc.wait(5)


def _finish(fleet: Fleet, session: zenoh.Session, rc: int, t_launch: float, t_alive: float | None, interrupted: bool,
            live: LiveView | None = None) -> int:
    from logging_tools.figure import figure_line
    from logging_tools.mcap_io import RunReadError, read_run
    from logging_tools.report import format_report, summarize, unrecorded

    # Stopping and reporting must not be cut short by a second Ctrl-C.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if live is not None:
        live.close()  # what the view got so far, whatever ended the run
    if fleet.ended.is_set():
        # normal end: every node leaves by itself; give them a moment, then stop stragglers
        deadline = time.monotonic() + 10.0
        for c in fleet.children.values():
            if c.proc is not None and c.alive():
                try:
                    c.proc.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
    _stop_children(fleet)
    session.close()
    wall = time.perf_counter() - t_launch
    for c in fleet.children.values():
        code = c.proc.returncode if c.proc else None
        if code not in (0, None) and not c.expected_exit and not interrupted and rc == 0:
            rc = _report_death(c, rc)
    mcap = fleet.rdir / "run.mcap"
    try:
        data = read_run(mcap)
        summary = summarize(data)
    except (RunReadError, OSError) as exc:
        print(f"error: no readable run recorded: {exc}", file=sys.stderr)
        return rc or 1
    summary.update({"run": fleet.run, "engine": "distributed", "wall_time_s": wall,
                    "time_to_step0_s": t_alive, "interrupted": interrupted, "faults_applied": fleet.applied,
                    "pids": {n: c.pid for n, c in fleet.children.items()},
                    "exit_codes": {n: (c.proc.returncode if c.proc else None) for n, c in fleet.children.items()}})
    # The end as the launcher saw it (the log may stop early: a recorder_kill fault)
    if fleet.ended.is_set():
        summary["plant"] = fleet.end_detail
        summary["completed"] = True
        sim_wall = fleet.end_detail.get("wall_s")
        if sim_wall:
            summary["realtime_factor"] = fleet.sc.timing.duration / sim_wall
    elif not interrupted and rc == 0:
        print("error: the run did not reach its end", file=sys.stderr)
        rc = 1
    if summary.get("completed") and not summary.get("log_cut_by_recorder_kill"):
        # what the vessels say they published against what the file holds
        published: dict[str, int] = {}
        for node, c in node_counts(fleet.rdir / "logs").items():
            if node.startswith("vessel-"):
                for k, v in c.get("published", {}).items():
                    published[k] = published.get(k, 0) + v
        summary["lost_from_vessels"] = unrecorded(published, data.counts)
    (fleet.rdir / "summary.json").write_text(json.dumps(summary, indent=2))
    print(format_report(summary))
    extra = f", {summary['realtime_factor']:.1f}x real time" if summary.get("realtime_factor") else ""
    print(f"wall time {wall:.2f} s (step 0 after {t_alive or float('nan'):.2f} s{extra}); run in {fleet.rdir}")
    print(figure_line(data, fleet.rdir / "run.svg"))
    print(f"replay it: fleet replay {mcap}")
    return rc
