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
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

from fleet import messages as m
from fleet.faults import PROCESS_FAULT_KINDS, process_faults
from fleet.scenario import Scenario
from launch import exitcodes
from launch.nodes import DEATH_SIGNAL_ENV, PARENT_PID_ENV
from launch.runinfo import new_run_dir
from launch.security import CREDENTIALS_ENV, RunAuth, remaining, remove_stale, run_auth, vessel_user
from launch.security import remove as remove_auth
from launch.stopping import StopRequest
from launch.zsession import free_port, open_hub, publisher

if TYPE_CHECKING:
    from logging_tools.live import LiveView

ROOT = Path(__file__).resolve().parent.parent
EXIT_DIVERGED = exitcodes.DIVERGED  # what `fleet run` (either engine) and a node exit with on a NonFiniteError
HUB_ENV, RUN_ENV, SHIP_ENV = "FLEET_HUB", "FLEET_RUN", "FLEET_SHIP"  # an external controller's hub, run, ship
MAX_VESSEL_PROCESSES = 128  # beyond this a host spends its time switching processes: group vessels
DIVERGED_PREFIX = "error: the simulation diverged"
PLUGIN_PREFIX = "error: ship "  # a vessel's line when its plug-in controller failed (fleet.plugins.PluginError)


@dataclass
class Child:
    name: str
    argv: list[str]
    log: Path
    proc: subprocess.Popen | None = None
    expected_exit: bool = False
    frozen: bool = False
    credentials: Path | None = None  # its credentials file, named to it by $FLEET_CREDENTIALS
    cwd: Path | None = None  # where it runs (None: the source tree)
    env: dict[str, str] = field(default_factory=dict)  # more environment (an external controller's $FLEET_*)

    def start(self, cwd: Path) -> None:
        # The recorder gets SIGTERM when the launcher dies, so it finishes its file; the others get
        # SIGKILL, which also reaches a frozen (SIGSTOPped) process. The child asks for it itself. Start
        # children from the main thread only: the signal comes when the *thread* that forked the child ends.
        sig = signal.SIGTERM if self.name == "recorder" else signal.SIGKILL
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{PARENT_PID_ENV: str(os.getpid()), DEATH_SIGNAL_ENV: sig.name},
                   **self.env)
        env.pop(CREDENTIALS_ENV, None)
        if self.credentials is not None:
            env[CREDENTIALS_ENV] = str(self.credentials)
        with open(self.log, "ab") as f:
            # own process group: a Ctrl-C in the terminal reaches the launcher only, which stops the
            # fleet in order
            self.proc = subprocess.Popen(self.argv, stdout=f, stderr=subprocess.STDOUT, cwd=self.cwd or cwd, env=env,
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
    auth: RunAuth | None = None
    scenario_dir: Path | None = None  # where an external controller's command runs
    children: dict[str, Child] = field(default_factory=dict)
    alive_keys: set[str] = field(default_factory=set)
    clock_step: int = -1
    ended: threading.Event = field(default_factory=threading.Event)
    end_detail: dict = field(default_factory=dict)  # the plant's run_ended event, as the launcher got it
    fault_queue: list = field(default_factory=list)
    applied: list[dict] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    # (action, index) -> (t, ship) of every process fault the scenario orders and not yet carried out:
    # the launcher obeys only these, each once
    orders: dict[tuple[str, int], tuple[float, int | None]] = field(default_factory=dict)
    refused: dict[str, int] = field(default_factory=dict)  # events not obeyed, by why
    plant_completed: bool = False  # the plant left with 0: it ran its last step
    stalls: list[float] = field(default_factory=list)  # wall s the launcher (and its hub) did not run, each time
    leader_step: int = -1  # the newest leader broadcast the hub passed on (path following)
    leader_sub: zenoh.Subscriber | None = None  # its newest sample only, kept on the Rust side

    def __post_init__(self) -> None:
        self.orders = {(action, index): (t, ship) for t, action, ship, index in process_faults(self.sc)}

    def refuse(self, why: str) -> None:
        with self.lock:
            self.refused[why] = self.refused.get(why, 0) + 1

    def node_argv(self, role: str, *extra: str) -> list[str]:
        return [sys.executable, "-m", "launch.cli", role, "--connect", self.hub, "--run", self.run,
                "--node-mode", self.node_mode, *extra]

    def vessel_groups(self) -> list[list[int]]:
        """The ships of each vessel process: K at a time; a plug-in's or an external controller's ship
        alone (its failure, or its own program, is its own)."""
        alone = {s for s in self.sc.ship_ids if self.sc.plugin_of(s) is not None or self.sc.external(s)}
        ids, k = [s for s in self.sc.ship_ids if s not in alone], max(1, self.vessels_per_process)
        return sorted([[s] for s in alone] + [ids[i:i + k] for i in range(0, len(ids), k)])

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
            if self.sc.external(g[0]):
                command = self.sc.ship(g[0]).command
                if command is not None:  # the user's own program, told where and who it is
                    self.children[name] = Child(name, list(command), logs / f"{name}.log", cwd=self.scenario_dir,
                                                env={HUB_ENV: self.hub, RUN_ENV: self.run, SHIP_ENV: str(g[0])})
                continue  # else the user starts it (`external_lines` says how)
            self.children[name] = Child(name, self.node_argv("vessel", "--ship", ",".join(map(str, g))),
                                        logs / f"{name}.log")
        if self.auth is not None:  # each child's name is its user's (launch/security.py run_roles)
            for name, c in self.children.items():
                c.credentials = self.auth.credentials[name]

    def external_lines(self) -> list[str]:
        """How to start each external controller the launcher does not start itself."""
        out = []
        for g in self.vessel_groups():
            if self.sc.external(g[0]) and self.sc.ship(g[0]).command is None:
                name = vessel_user(g)
                creds = f" {CREDENTIALS_ENV}={self.auth.credentials[name]}" if self.auth is not None else ""
                token = m.Keys(self.run).alive("vessel", g[0])
                out.append(f"ship {g[0]} is external: start its controller with {HUB_ENV}={self.hub} "
                           f"{RUN_ENV}={self.run} {SHIP_ENV}={g[0]}{creds} (the run waits for its token {token})")
        return out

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
        except m.BadMessage as exc:
            self.refuse(f"clock/{exc.reason}")

    def poll_leader(self) -> int:
        """The newest step of the leader's broadcasts the hub has passed on."""
        sample = self.leader_sub.try_recv() if self.leader_sub is not None else None
        if sample is not None:
            try:
                self.leader_step = max(self.leader_step, m.decode("leader", sample.payload.to_bytes()).step)
            except m.BadMessage as exc:
                self.refuse(f"leader/{exc.reason}")
        return self.leader_step

    def on_event(self, sample: zenoh.Sample) -> None:
        try:
            ev = m.decode("events", sample.payload.to_bytes())
        except m.BadMessage as exc:
            self.refuse(f"events/{exc.reason}")
            return
        if ev.kind == "fault_due":
            order = self.ordered(ev)
            if order is None:
                self.refuse("fault_due/not_ordered")
                return
            with self.lock:
                self.fault_queue.append((ev, order))
        elif ev.kind == "run_ended":
            if ev.step is None or ev.step < self.sc.steps:  # the plant ends a run after its last step
                self.refuse("run_ended/early")
                return
            self.end_detail = ev.detail if isinstance(ev.detail, dict) else {}
            self.ended.set()

    def ordered(self, ev: m.Event) -> str | None:
        """The action of a fault_due event if it is one of the scenario's process faults, for its
        ship, due by the event's time and not yet carried out (it is then taken off the list)."""
        d = ev.detail if isinstance(ev.detail, dict) else {}
        action, index = d.get("action"), d.get("index")
        if not isinstance(action, str) or not isinstance(index, int):
            return None
        with self.lock:
            due = self.orders.get((action, index))
            if due is None or due[1] != ev.ship or ev.t < due[0] - 0.5 * self.sc.timing.dt:
                return None
            del self.orders[(action, index)]
        return action

    def expected_alive(self) -> set[str]:
        keys = m.Keys(self.run)
        leader = {keys.alive("leader", 0)} if self.sc.path_following else set()
        return ({keys.alive("vessel", s) for s in self.sc.ship_ids} | {keys.alive("plant", 0)}
                | {keys.alive("recorder", 0)} | leader)


STALL_S = 1.0  # a launcher that did not run this long was stopped (SIGSTOP) or starved: its members lost the hub


class _Watchdog(threading.Thread):
    """Notes every stretch the launcher's process did not run (SIGSTOP, or starved) longer than
    STALL_S: the hub lives in this process, so the members lost it for that long (their leases are
    1 s) and the run's end can no longer be taken at its word."""

    def __init__(self, fleet: Fleet):
        super().__init__(daemon=True, name="stall-watchdog")
        self.fleet, self.halt = fleet, threading.Event()

    def run(self) -> None:
        last = time.monotonic()
        while not self.halt.wait(0.1):
            now = time.monotonic()
            if now - last > STALL_S:
                self.fleet.stalls.append(now - last - 0.1)
            last = now


def launch(sc: Scenario, text: str, a: argparse.Namespace) -> int:
    """`fleet run` (distributed); whatever ends it, the run's credentials do not outlive it."""
    made: list[RunAuth] = []
    try:
        return _launch(sc, text, a, made)
    finally:
        for auth in made:
            remove_auth(auth)


def _launch(sc: Scenario, text: str, a: argparse.Namespace, made: list[RunAuth]) -> int:
    from launch.progress import Progress

    stop = StopRequest()
    stop.install()
    if a.vessels_per_process > 1 and any(isinstance(f, PROCESS_FAULT_KINDS) and f.target == "ship"
                                         for f in sc.faults):
        print("error: kill, restart and freeze act on a vessel's whole process; run them with "
              "--vessels-per-process 1", file=sys.stderr)
        return exitcodes.USAGE
    n_proc = -(-len(sc.ship_ids) // max(1, a.vessels_per_process))
    if n_proc > MAX_VESSEL_PROCESSES:
        print(f"error: {len(sc.ship_ids)} ships at {a.vessels_per_process} per process would be {n_proc} vessel "
              f"processes (at most {MAX_VESSEL_PROCESSES}); give --vessels-per-process "
              f"{-(-len(sc.ship_ids) // MAX_VESSEL_PROCESSES)} or more", file=sys.stderr)
        return exitcodes.USAGE
    hub = a.listen or f"tcp/127.0.0.1:{free_port()}"
    t_launch = time.perf_counter()
    out_existed = Path(a.out).exists()
    for d in remove_stale(Path(a.out)) if out_existed else ():
        print(f"note: deleted the credentials a killed launcher left in {d}", file=sys.stderr)
    try:
        run, rdir = new_run_dir(a.out, sc.name, a.run_name)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exitcodes.USAGE
    except OSError as exc:
        print(f"error: cannot make a run directory in {a.out}: {exc.strerror or exc}", file=sys.stderr)
        return exitcodes.OUTPUT_FAILED
    fleet = Fleet(sc, run, rdir, hub, a.node_mode, a.vessels_per_process,
                  scenario_dir=Path(a.scenario).resolve().parent if getattr(a, "scenario", None) else None)
    auth = None if getattr(a, "no_auth", False) else run_auth(rdir, run, fleet.vessel_groups(), sc.path_following)
    if auth is not None:
        made.append(auth)
    fleet.auth = auth
    try:
        session = open_hub(hub, auth=auth)
    except zenoh.ZError as exc:
        remove_auth(auth)
        _remove_unused_run_dir(rdir, None if out_existed else Path(a.out))
        print(f"error: cannot open the hub on {hub}: {exc}", file=sys.stderr)
        return exitcodes.NETWORK
    fleet.build()
    watchdog = _Watchdog(fleet)
    watchdog.start()
    keys = m.Keys(run)
    rc = 0
    interrupted = False
    prog: Progress | None = None
    try:
        q_scenario = session.declare_queryable(keys.scenario, lambda q: q.reply(keys.scenario, text.encode()))
        subs = [session.liveliness().declare_subscriber(f"{keys.root}/alive/**", fleet.on_alive, history=True),
                # newest clock sample only, kept on the Rust side: no Python callback per step
                session.declare_subscriber(keys.clock, zenoh.handlers.RingChannel(1)),
                session.declare_subscriber(keys.events, fleet.on_event)]
        if sc.path_following:
            fleet.leader_sub = session.declare_subscriber(keys.leader, zenoh.handlers.RingChannel(1))
        pub_events = publisher(session, keys.events)
        live = None
        if getattr(a, "rerun", False) or getattr(a, "rerun_save", None):
            from launch.commands import shown
            from logging_tools.live import start_live_view
            from logging_tools.viewer import VIEWER_WAIT_S

            live = start_live_view(sc, run, getattr(a, "rerun_save", None),
                                   replay_hint=f"`{shown('fleet')} replay {rdir} --spawn`",
                                   wait_s=getattr(a, "viewer_wait", VIEWER_WAIT_S),
                                   headless=getattr(a, "viewer_headless", False), cancel=stop.event)
            if live is not None:
                subs.extend(subscribe_live(session, live, run))  # states, guidance, events
        for c in fleet.children.values():
            c.start(ROOT)
        n_vessel = sum(n.startswith("vessel-") for n in fleet.children)
        others = ", leader" if "leader" in fleet.children else ""
        print(f"run {run}: hub {hub}, {len(fleet.children)} processes "
              f"(plant, recorder{others}, {n_vessel} vessel) -> {rdir}", file=sys.stderr)
        for line in fleet.external_lines():
            print(line, file=sys.stderr)
        # Wait until every node is alive before step 0 (the plant waits for the same tokens).
        want = fleet.expected_alive()
        last = 0.0
        prog = Progress(sc.steps, sc.timing.dt, not a.quiet)
        while True:
            with fleet.lock:
                up = len(want & fleet.alive_keys)
            fleet.poll_clock(subs[1])
            if up == len(want) or fleet.clock_step >= 0 or stop.event.is_set():
                break
            dead = [c for c in fleet.children.values() if not c.alive()]
            if dead:
                prog.close()
                for c in dead:
                    rc = _report_death(c, rc)
                return _finish(fleet, session, rc, t_launch, None, False, live)
            if time.perf_counter() - last > 1.0:
                prog.show(f"waiting for the fleet: {up}/{len(want)} alive")
                last = time.perf_counter()
            time.sleep(0.01)
        t_alive = time.perf_counter() - t_launch
        prog.start = prog.last = time.perf_counter()  # steps per second from step 0 on
        while not (fleet.ended.is_set() or fleet.plant_completed or stop.event.is_set()):
            _apply_due_faults(fleet, pub_events, ROOT)
            # the plant first: once it has finished, the others leaving is the run's normal end
            for c in sorted(fleet.children.values(), key=lambda c: c.name != "plant"):
                if not c.alive() and not c.expected_exit and c.proc is not None:
                    # a plant leaves with 0 only after its last step: the run is complete even if
                    # its run_ended never reached this launcher (stopped, say, while the run ended)
                    if c.name == "plant" and (c.proc.returncode == 0 or fleet.ended.wait(1.0)):
                        c.expected_exit = True
                        fleet.plant_completed = c.proc.returncode == 0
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
    if prog is not None:
        prog.close()
    if stop.event.is_set() and not fleet.ended.is_set():
        interrupted = True
        rc = stop.exit_code
        how = "terminated" if rc == exitcodes.TERMINATED else "interrupted"
        print(f"{how} ({stop.name}): stopping the fleet", file=sys.stderr)
    return _finish(fleet, session, rc, t_launch, locals().get("t_alive"), interrupted, locals().get("live"))


def _remove_unused_run_dir(rdir: Path, out: Path | None) -> None:
    """Undo new_run_dir for a run that never started (its directory is empty; `out` if it made it)."""
    for d in (rdir, out):
        if d is not None:
            try:
                d.rmdir()
            except OSError:
                pass


def subscribe_live(session: zenoh.Session, live: LiveView, run: str) -> list:
    """Subscribers feeding the live view every kind it draws (keep them alive while the run goes)."""
    from logging_tools.live import LIVE_KINDS

    keys = m.Keys(run)
    return [session.declare_subscriber(key, lambda smp: live.on_sample(str(smp.key_expr), smp.payload.to_bytes()))
            for key in [f"{keys.root}/ship/*/{k}" for k in LIVE_KINDS if k != "events"]
            + [keys.events, keys.leader_events]]


class _RunFailed(Exception):
    pass


def _own_line(c: Child, prefix: str) -> str | None:
    """The node's own last line starting with `prefix` in its log, if there is one ('error: the
    simulation diverged (...)', a vessel's 'error: ship i's controller plug-in ...')."""
    try:
        lines = c.log.read_text(errors="replace").splitlines()
    except OSError:
        return None
    return next((ln for ln in reversed(lines) if ln.startswith(prefix)), None)


def _report_death(c: Child, rc: int) -> int:
    """Say how child `c` failed; returns the launcher's exit code from then on: 3 if any node's
    simulation diverged, else 8 if a plug-in controller failed (its vessel stopped, the run goes on
    without it), else 1."""
    code = c.proc.returncode if c.proc else None
    if code == exitcodes.PLUGIN_FAILED and rc in (0, exitcodes.PLUGIN_FAILED):
        line = _own_line(c, PLUGIN_PREFIX) or f"error: {c.name}'s controller plug-in failed"
        print(f"{line} ({c.name}, pid {c.pid}, exit code {code}; its log: {c.log}); the run goes on without it",
              file=sys.stderr)
        return exitcodes.PLUGIN_FAILED
    rc = EXIT_DIVERGED if EXIT_DIVERGED in (rc, code) else 1
    if code == EXIT_DIVERGED:
        # the node met a non-finite number (`launch.cli.main` maps NonFiniteError to 3): say what
        # `fleet run --engine inprocess` says, and where to look
        line = (_own_line(c, DIVERGED_PREFIX)
                or f"{DIVERGED_PREFIX} (a non-finite number); no non-finite number is ever sent")
        print(f"{line}\n  ({c.name}, pid {c.pid}, exited with code {code}; its log: {c.log})", file=sys.stderr)
        return rc
    how = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
    print(f"error: {c.name} (pid {c.pid}) died unexpectedly with {how}; last lines of {c.log}:\n{c.tail()}",
          file=sys.stderr)
    return rc


def _apply_due_faults(fleet: Fleet, pub_events: zenoh.Publisher, root: Path) -> None:
    with fleet.lock:
        due, fleet.fault_queue = fleet.fault_queue, []
    for ev, action in due:
        d = ev.detail if isinstance(ev.detail, dict) else {}
        ship = ev.ship
        t_wall = time.time()
        info = {"action": action, "index": d.get("index"), "t": ev.t, "wall": t_wall}
        try:
            if isinstance(action, str) and action.startswith("leader_"):
                _apply_leader_fault(fleet, action[len("leader_"):], info, root, ev.step)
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
                if (not fleet.children["recorder"].alive() and "--recorder-wait" not in c.argv
                        and "launch.cli" in c.argv):  # (not an external controller's own command)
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


LEADER_OUT_WAIT_S = 10.0  # wall s beyond the leader's deadline a lockstep leader kill or freeze waits for
# the leader's broadcast of its step


def _apply_leader_fault(fleet: Fleet, action: str, info: dict, root: Path, step: int | None = None) -> None:
    """kill / restart / freeze / thaw of the formation leader's process (path following). A restarted
    leader finds the fleet under way and rebuilds from the members' feedback. In lockstep a kill or a
    freeze at step k lands once the leader's broadcast of step k is out (the hub passed it on), as
    the in-process engine lands it: the leader's turn to k comes before the faults of k."""
    c = fleet.children["leader"]
    if action in ("kill", "freeze") and step is not None and fleet.sc.timing.mode == "lockstep":
        until = time.monotonic() + fleet.sc.timing.deadline_ms / 1000.0 + LEADER_OUT_WAIT_S
        while c.alive() and not c.frozen and fleet.poll_leader() < step and time.monotonic() < until:
            time.sleep(0.001)
    if action == "kill":
        c.expected_exit = True
        c.signal(signal.SIGKILL)
    elif action == "restart":
        if c.alive():
            c.signal(signal.SIGKILL)
            c.proc.wait(5)
        if not fleet.children["recorder"].alive() and "--no-recorder" not in c.argv:
            c.argv = [*c.argv, "--no-recorder"]
        if "--restarted" not in c.argv:
            c.argv = [*c.argv, "--restarted"]  # it finds the fleet under way: it rebuilds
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
    from launch.commands import end_of_run
    from launch.inprocess import fault_free_eta
    from logging_tools.mcap_io import RunReadError, read_run
    from logging_tools.report import summarize, vessel_counts

    # Stopping and reporting are never cut short: a further signal only sets the StopRequest again.
    if live is not None:
        live.close()  # what the view got so far, whatever ended the run
    if fleet.ended.is_set() or fleet.plant_completed:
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
    remove_auth(fleet.auth)  # the passwords opened this run's hub only, which is gone now
    if remaining(fleet.auth):
        print(f"error: cannot delete the run's credentials in {fleet.auth.directory}; delete them by hand",
              file=sys.stderr)
        rc = rc or exitcodes.OUTPUT_FAILED
    stalls = list(fleet.stalls)
    if stalls:
        print(f"warning: the launcher did not run for {max(stalls):.1f} s (stopped with SIGSTOP, or starved), nor its "
              f"hub: the members lost the hub for that long", file=sys.stderr)
    wall = time.perf_counter() - t_launch
    for c in fleet.children.values():
        code = c.proc.returncode if c.proc else None
        # every divergence is said (the law may blow up in several vessels), other deaths only if none came first
        if code not in (0, None) and not c.expected_exit and not interrupted and (rc == 0 or code == EXIT_DIVERGED):
            rc = _report_death(c, rc)
    mcap = fleet.rdir / "run.mcap"
    try:
        data = read_run(mcap)
        summary = summarize(data, fault_free_eta)
    except (RunReadError, OSError) as exc:
        print(f"error: no readable run recorded: {exc}", file=sys.stderr)
        return rc or 1
    summary.update({"run": fleet.run, "engine": "distributed", "wall_time_s": wall,
                    "time_to_step0_s": t_alive, "interrupted": interrupted, "faults_applied": fleet.applied,
                    "pids": {n: c.pid for n, c in fleet.children.items()},
                    "exit_codes": {n: (c.proc.returncode if c.proc else None) for n, c in fleet.children.items()}})
    # The end as the launcher saw it (the log may stop early: a recorder_kill fault), else as recorded
    if not fleet.ended.is_set() and fleet.plant_completed:
        ends = [e for e in data.events if e.kind == "run_ended" and e.step is not None and e.step >= fleet.sc.steps]
        fleet.end_detail = ends[-1].detail if ends and isinstance(ends[-1].detail, dict) else {}
    summary["refused_events"] = dict(fleet.refused)
    summary["launcher_stalls_s"] = [round(x, 3) for x in stalls]
    # complete: the plant ran its last step and the file holds every step (a recorder_kill fault the
    # scenario ordered cuts the file on purpose; the report says where)
    cut_by_fault = any(x.get("action") == "recorder_kill" for x in fleet.applied)
    reached_end = fleet.ended.is_set() or fleet.plant_completed
    if reached_end and (summary["file_holds_every_step"] or cut_by_fault):
        summary["plant"] = fleet.end_detail
        summary["completed"] = True
        sim_wall = fleet.end_detail.get("wall_s")
        if sim_wall:
            summary["realtime_factor"] = fleet.sc.timing.duration / sim_wall
    elif reached_end:
        print(f"error: the plant reached the run's end but {mcap.name} holds {data.clock_steps} of its "
              f"{fleet.sc.steps + 1} steps; the run is not complete", file=sys.stderr)
        rc = rc or exitcodes.RUN_FAILED
        summary["plant"] = fleet.end_detail
        summary["completed"] = False
    elif not interrupted and rc == 0:
        print("error: the run did not reach its end", file=sys.stderr)
        rc = 1
    # what the vessels say they published against what the file holds (the end as the launcher saw it)
    summary.update(vessel_counts(data, bool(summary.get("completed")) and not summary.get("log_cut_by_recorder_kill")))
    extra = f", {summary['realtime_factor']:.1f}x real time" if summary.get("realtime_factor") else ""
    wall_line = f"wall time {wall:.2f} s (step 0 after {t_alive or float('nan'):.2f} s{extra}); run in {fleet.rdir}"
    written = end_of_run(summary, data, fleet.rdir, mcap, wall_line)
    return rc or written
