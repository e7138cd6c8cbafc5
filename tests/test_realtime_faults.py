"""Faults in realtime mode: they land at simulation time, the plant notices, the members
come back, and the run still ends with a valid MCAP. Real processes, signals, Zenoh links."""

from __future__ import annotations

import os
import random
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh
from fleetrun import (
    PAPER,
    ROOT,
    paper_scenario,
    realtime_run,
    run_dir,
    skip_unless_kept_up,
    skip_unless_plant_kept_up,
    summary,
    wait_until,
)
from mcap.reader import make_reader

from fleet import messages as m
from fleet.metrics import leader_track
from fleet.scenario_toml import load_scenario
from launch.zsession import free_port, open_hub
from logging_tools.mcap_io import read_run
from plant.core import PlantCore
from plant.integrator import rk4_step

DT = 0.01


def valid_mcap(path) -> dict[str, int]:
    """Messages per topic (relative to the run) from the file's summary: footer, index and statistics all there."""
    with open(path, "rb") as fh:
        summ = make_reader(fh).get_summary()
    assert summ is not None and summ.statistics is not None
    return {summ.channels[c].topic: n for c, n in summ.statistics.channel_message_counts.items()}


def log_times(path, topic: str) -> dict[int, float]:
    """Wall time (s) at which the recorder received each step's message on `topic` (state or cmd): the
    publish time (the log time is simulation time)."""
    out = {}
    with open(path, "rb") as fh:
        for _, _, msg in make_reader(fh).iter_messages(topics=[topic]):
            out[m.decode(topic.rsplit("/", 1)[1], msg.data).step] = msg.publish_time / 1e9
    return out


APPLY_S = 0.1  # wall s: the margin, around a fault's moment, of the answers told apart as before and after
# it (the launcher polls every 5 ms; how soon it applies a fault is measured in bench/bench_fault_timing.py,
# not bounded here: a loaded machine holds a process back for as long as it likes)


def landed_at(wall: dict[int, float], t_wall: float) -> int:
    """The last step the recorder had a state of when a fault was applied at wall time t_wall."""
    return max(k for k, w in wall.items() if w <= t_wall)


def one(events, kind: str, ship: int | None = None, /, **detail):
    got = [e for e in events if e.kind == kind and (ship is None or e.ship == ship)
           and all(isinstance(e.detail, dict) and e.detail.get(k) == v for k, v in detail.items())]
    assert len(got) == 1, (kind, ship, detail, got)
    return got[0]


def first_after_gap(steps: np.ndarray) -> tuple[int, int]:
    """(last step before the one gap in a ship's answers, first step after it)."""
    gaps = np.nonzero(np.diff(steps) > 1)[0]
    assert len(gaps) == 1, steps[gaps]
    return int(steps[gaps[0]]), int(steps[gaps[0] + 1])


def assert_rebuilt_on_rejoin(sc, s, step: int) -> None:
    """A vessel (re)starting at `step`: leader from the plant's clock, collaborator by projection
    (s~ = 0), disturbance estimate from zero."""
    g = s.guidance
    i = int(np.nonzero(g["step"] == step)[0][0])
    assert g["varpi_1"][i] == pytest.approx(leader_track(sc, step + 1)[step], abs=1e-9)
    assert list(g["b_hat"][i]) == [0.0, 0.0, 0.0]
    assert abs(g["s_tilde"][i]) < 1e-6


KILL_RESTART_LOSS = """
[[faults]]
kind = "kill"
ship = 3
t = 2.0

[[faults]]
kind = "restart"
ship = 3
t = 4.0

[[faults]]
kind = "command_loss"
ship = 1
t = 3.0
duration = 2.0
probability = 0.3
seed = 7
"""


@pytest.mark.timeout(240)  # a 10 s realtime run (the launcher is given 120 s)
def test_realtime_kill_restart_and_command_loss_land_at_simulation_time(tmp_path):
    f = paper_scenario(tmp_path, 10.0, name="rtkill", faults=KILL_RESTART_LOSS)
    realtime_run(tmp_path / "runs", f, "--mode", "realtime", "--quiet", "--run-name", "rtk")
    d = run_dir(tmp_path / "runs")
    mcap = d / "run.mcap"
    counts = valid_mcap(mcap)
    data = read_run(mcap)
    sc = data.scenario
    assert sc.timing.mode == "realtime"
    s = summary(d)
    assert s["steps"] == 1000 and s["plant"]["steps"] == 1000 and s["lost_messages"] == {}
    assert counts["clock"] == 1001 and counts["stats"] == 1001
    assert [st.step for st in data.stats] == list(range(1001))
    ev = data.events

    # Every fault is announced at the step of its simulation time (not merely "soon after").
    kill = one(ev, "fault", 3, kind="kill")
    restart = one(ev, "fault", 3, kind="restart")
    loss = one(ev, "fault", 1, kind="command_loss")
    assert (kill.t, kill.step, restart.t, restart.step, loss.t, loss.step) == (2.0, 200, 4.0, 400, 3.0, 300)
    killed = one(ev, "fault_applied", 3, action="kill")
    restarted = one(ev, "fault_applied", 3, action="restart")
    assert (killed.step, restarted.step) == (200, 400)
    # What follows depends on the plant keeping real time (answers in time, leases on the wall clock)
    skip_unless_kept_up(s)

    # ... and carried out then (how soon after the plant got there, and whether the clock kept its
    # pace, is measured in bench/bench_fault_timing.py: the recorder's receive times lag on a loaded
    # machine, so they bound nothing here)
    wall = log_times(mcap, "ship/1/state")
    kill_step = landed_at(wall, killed.detail["wall"])

    # Ship 3 stops answering within a step or two of the kill, is reported lost after it (how soon:
    # bench/bench_fault_timing.py), and answers again only after the restart.
    s3 = data.ships[3]
    last, back = first_after_gap(s3.cmd_step)
    assert 199 <= last <= kill_step + 2
    lost = one(ev, "member_lost", 3)
    # lost after the kill and before the restart (how soon after the kill: bench/bench_fault_timing.py)
    assert kill.t <= lost.t < restart.t and lost.detail["step"] == lost.step == round(lost.t / DT)
    assert lost.detail["wall"] >= killed.detail["wall"]
    rejoined = one(ev, "member_rejoined", 3)
    assert 4.0 <= rejoined.t < sc.timing.duration and back >= 400  # after the restart, before the end
    # the plant's step statistics say the same, step by step
    assert [st.step for st in data.stats if 3 in st.lost] == list(range(lost.step, rejoined.step))
    assert not any(3 in st.ships for st in data.stats if lost.step < st.step < back)
    # answering again: every state from its first answer to the end of the run, nearly all in time
    # (two cores shared with a starting Python process: a few late steps, as for ships 1 and 2)
    assert list(s3.cmd_step[s3.cmd_step >= back]) == list(range(back, 1001))
    after = [3 in st.ships for st in data.stats[max(back, rejoined.step):]]
    assert sum(after) > 0.8 * len(after)
    assert_rebuilt_on_rejoin(sc, s3, back)
    assert [row["status"] for row in s["ships"]] == ["ok", "ok", "rejoined"]
    assert s["ships"][2]["status_detail"] == f"lost at {lost.t:.2f} s, rejoined at {rejoined.t:.2f} s"

    # Command loss: the seeded draws over ship 1's commands in [3 s, 5 s). In realtime one command
    # answers each step (within a few at the window's edges), so the count is the seed's count over
    # about 200 draws; no other ship lost any.
    assert list(s["link_faults"]["dropped"]) == ["1"] and s["link_faults"]["delayed"] == {}
    rng = random.Random(7)
    cumulative = np.cumsum([rng.random() < 0.3 for _ in range(220)])
    in_window = int(np.sum((data.ships[1].cmd_step >= 300) & (data.ships[1].cmd_step < 500)))
    assert 195 <= in_window <= 200
    assert s["link_faults"]["dropped"]["1"] in set(cumulative[in_window - 6:in_window + 4].tolist())
    # ships 1 and 2 answered every state
    for sid in (1, 2):
        assert list(data.ships[sid].cmd_step) == list(range(1001)), sid


FREEZE = """
[[faults]]
kind = "freeze"
ship = 2
t = 2.0
duration = 4.0
"""


@pytest.mark.timeout(240)  # a 10 s realtime run (the launcher is given 120 s)
def test_realtime_freeze_at_double_speed_follows_simulation_time(tmp_path):
    """At --speed 2 a fault's simulation time is half as much wall time: the freeze and the thaw,
    4 s of simulation apart, come 2 s of wall time apart. The frozen member is marked stale every
    step until its 1 s (wall) lease runs out, then lost, and it rejoins at the thaw."""
    f = paper_scenario(tmp_path, 10.0, name="rtfreeze", faults=FREEZE)
    realtime_run(tmp_path / "runs", f, "--mode", "realtime", "--speed", "2", "--quiet", "--run-name", "rtf")
    d = run_dir(tmp_path / "runs")
    mcap = d / "run.mcap"
    counts = valid_mcap(mcap)
    data = read_run(mcap)
    sc = data.scenario
    assert (sc.timing.mode, sc.timing.speed) == ("realtime", 2.0)
    s = summary(d)
    assert s["steps"] == 1000 and counts["stats"] == 1001 and s["lost_messages"] == {}
    assert 4.5 < s["plant"]["wall_s"]  # 10 s of simulation at twice real time: never ahead of the clock
    ev = data.events
    freeze = one(ev, "fault", 2, kind="freeze")
    thaw = one(ev, "fault", 2, kind="thaw")
    assert (freeze.t, freeze.step, thaw.t, thaw.step) == (2.0, 200, 6.0, 600)
    froze = one(ev, "fault_applied", 2, action="freeze")
    thawed = one(ev, "fault_applied", 2, action="thaw")
    # the frozen member's stale commands are the fault's: counted apart, never against keeping real time
    assert s["timing"]["stale_while_frozen"] == sum(1 for e in ev if e.kind == "stale" and e.ship == 2
                                                    and freeze.step <= e.step < thaw.step) > 0
    skip_unless_kept_up(s)  # what follows depends on the plant keeping real time
    # (2 s of wall time apart when the plant keeps its schedule; a plant behind it catches up, so on a
    # loaded machine less: measured in bench/bench_fault_timing.py, 1.73 s beside a load of 35)
    wall = log_times(mcap, "ship/1/state")  # (how soon the SIGSTOP came: bench/bench_fault_timing.py)
    freeze_step = landed_at(wall, froze.detail["wall"])

    lost = one(ev, "member_lost", 2)
    # lost once its lease ran out (about a second of wall time; measured in bench/bench_fault_timing.py),
    # while it was still frozen; back after the thaw
    assert 0.3 < lost.detail["wall"] - froze.detail["wall"]
    assert freeze.t < lost.t < thaw.t
    rejoined = one(ev, "member_rejoined", 2)
    assert thaw.t <= rejoined.t < sc.timing.duration
    # stale at every step from the freeze to the loss, and never while lost
    stale2 = sorted(e.step for e in ev if e.kind == "stale" and e.ship == 2)
    assert set(range(freeze_step + 3, lost.step)) <= set(stale2)
    assert not [k for k in stale2 if lost.step <= k < rejoined.step]
    assert [st.step for st in data.stats if 2 in st.lost] == list(range(lost.step, rejoined.step))
    # no answers from the frozen process while it is stopped (the recorder's receive times)
    answered_at = log_times(mcap, "ship/2/cmd")
    froze_w, thawed_w = froze.detail["wall"], thawed.detail["wall"]
    assert not [k for k, w in answered_at.items() if froze_w + APPLY_S < w < thawed_w]
    before = sorted(k for k, w in answered_at.items() if w <= froze_w + APPLY_S)
    after = sorted(k for k, w in answered_at.items() if w >= thawed_w)
    assert before == list(range(len(before))) and 199 <= before[-1] <= freeze_step + 3
    # Once thawed it may first answer a few states it was sent before its link was dropped at the
    # loss (they were queued for it while it was stopped, the last of them the loss's step); then it
    # re-initialises on the gap at the first state of its new link and answers every step.
    back = next(k for k in after if k >= thaw.step)
    earlier_life = [k for k in after if k < back]
    assert all(before[-1] < k <= lost.step for k in earlier_life), earlier_life
    assert after[len(earlier_life):] == list(range(back, 1001))
    s2 = data.ships[2]
    assert_rebuilt_on_rejoin(sc, s2, back)
    # The plant applies none of the earlier life's answers, and every answer it dropped (those, and
    # any of the new life's that came before its token) is counted as a late answer, none as bad.
    accepted = {k for st in data.stats for sid, k in zip(st.ships, st.answered, strict=True) if sid == 2}
    assert not accepted & set(earlier_life)
    assert s["late_answers_dropped"] == len(set(answered_at) - accepted)
    assert s["bad_messages"] == dict.fromkeys(s["bad_messages"], 0)
    for sid in (1, 3):
        assert list(data.ships[sid].cmd_step) == list(range(1001)), sid


# -- the lost-command policy in realtime, with a vessel played by this test -------------------------

class HeldThrust(AssertionError):
    """The plant kept applying a lost member's last command instead of its lost-command policy."""


L_STEP = 100  # the step whose answer is the lost vessel's last word


class PlayedRun:
    """A realtime run at half speed (20 ms per step) of the plant node as a real process, no
    recorder; this test is the hub and the three vessels (each declares its token at start)."""

    def __init__(self, tmp_path, name: str, base: str = PAPER) -> None:
        self.f = paper_scenario(tmp_path, 3.0, name=name, faults="", mode="realtime", speed=0.5, base=base)
        self.sc, _ = load_scenario(self.f)
        assert self.sc.timing.mode == "realtime"
        self.run = f"{name}{os.getpid()}"
        self.keys = m.Keys(self.run)
        self.hub_ep = f"tcp/127.0.0.1:{free_port()}"
        self.hub = open_hub(self.hub_ep)
        self.states: dict[int, dict[int, m.ShipState]] = {1: {}, 2: {}, 3: {}}
        self.stats: list[m.StepStats] = []  # the plant's per-step record of which answers came when
        self.tokens = {i: self.hub.liveliness().declare_token(self.keys.alive("vessel", i)) for i in (1, 2, 3)}

    def state(self, sample: zenoh.Sample) -> m.ShipState:
        """Decode a state sample and keep it."""
        st = m.decode("state", sample.payload.to_bytes())
        self.states[st.ship][st.step] = st
        return st

    def answer(self, st: m.ShipState, tau, step: int | None = None) -> None:
        step = st.step if step is None else step
        self.hub.put(self.keys.cmd(st.ship), m.encode(m.Command(m.SCHEMA_VERSION, st.ship, step, st.t, tau)))

    def play(self, on_state, events: list[m.Event], on_event=None) -> None:
        """Run the plant to its end (`on_state` answers every state sample), collecting the run's
        events (each also handed to `on_event`, if given, as it comes)."""
        keys, hub = self.keys, self.hub
        plant = None

        def event(smp: zenoh.Sample) -> None:
            events.append(ev := m.decode("events", smp.payload.to_bytes()))
            if on_event is not None:
                on_event(ev)

        try:
            subs = [hub.declare_subscriber(f"{keys.root}/ship/*/state", on_state),
                    hub.declare_subscriber(keys.events, event),
                    hub.declare_subscriber(keys.stats, lambda smp: self.stats.append(
                        m.decode("stats", smp.payload.to_bytes())))]
            plant = subprocess.Popen([sys.executable, "-m", "launch.cli", "plant", "--connect", self.hub_ep,
                                      "--run", self.run, "--scenario", self.f, "--no-recorder", "--quiet"],
                                     cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            out, _ = plant.communicate(timeout=60)
            assert plant.returncode == 0, out
            # its last samples are in this process; the subscribers' callbacks may still be taking them
            wait_until(lambda: any(e.kind == "run_ended" for e in events), "the plant's run_ended event")
            _ = subs
        finally:
            if plant is not None and plant.poll() is None:
                plant.kill()
                plant.wait()

    def __enter__(self) -> PlayedRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.hub.close()  # a hub with callback subscribers left open would keep pytest from exiting


def ended_detail(events: list[m.Event]) -> dict:
    """The plant's run_ended event's detail (its counts), the one such event of the run."""
    (ended,) = [e for e in events if e.kind == "run_ended"]
    return ended.detail


def rk4_next(core: PlantCore, st: m.ShipState, tau) -> np.ndarray:
    """The plant's own RK4 step from a recorded state under a held tau."""
    x = np.array([[*st.eta, *st.nu]])
    return rk4_step(core.model, x, np.array([tau], dtype=float), core.b, core.dt)[0]


def as_x(st: m.ShipState) -> np.ndarray:
    return np.array([*st.eta, *st.nu])


@pytest.mark.timeout(120)  # a 3 s realtime plant (given 60 s)
@pytest.mark.parametrize("policy", ["zero", "hold"])
def test_realtime_lost_member_gets_its_policy_even_if_its_last_command_came_that_step(tmp_path, policy):
    """The plant node as a real process in realtime (half speed: 20 ms per step); this test is the
    hub and the three vessels. Vessel 3 answers state L_STEP with a strong surge command, then its
    liveliness token vanishes 2 ms later (a kill). From then on, with lost_command = 'zero', ship 3
    must drift with zero thrust: each recorded state follows from the one before by the plant's own
    RK4 with tau = 0; with 'hold' it keeps that last command, the surge."""
    base = PAPER.replace('lost_command = "zero"', f'lost_command = "{policy}"')
    with PlayedRun(tmp_path, "rtzero", base) as r:
        sc, states = r.sc, r.states
        assert sc.lost_command == policy
        events: list[m.Event] = []
        surge = (3.0, 0.0, 0.0)
        gone = threading.Event()

        def on_state(sample: zenoh.Sample) -> None:
            st = r.state(sample)
            if st.ship == 3 and gone.is_set():
                return  # a dead vessel says nothing more
            r.answer(st, surge if (st.ship == 3 and st.step == L_STEP) else (0.0, 0.0, 0.0))
            if st.ship == 3 and st.step == L_STEP:
                time.sleep(0.002)
                r.tokens[3].undeclare()
                gone.set()

        r.play(on_state, events)
    assert gone.is_set() and len(states[3]) == sc.steps + 1
    skip_unless_plant_kept_up(ended_detail(events), len(sc.ship_ids))  # which step it was lost in needs real time
    lost = [e for e in events if e.kind == "member_lost"]
    assert [(e.ship, e.step) for e in lost] == [(3, L_STEP)], lost  # lost in the step it last answered
    # the premise, from the plant's own timing record: the surge answering step L_STEP came within it
    came = [st.step for st in r.stats for ship, a in zip(st.ships, st.answered, strict=True)
            if ship == 3 and a == L_STEP]
    if came != [L_STEP]:
        pytest.skip(f"on this loaded machine the surge answering step {L_STEP} reached the plant "
                    f"{'in step ' + str(came[0]) if came else 'not at all'}, not within its step")
    core = PlantCore(sc)
    want, other = ((0.0, 0.0, 0.0), surge) if policy == "zero" else (surge, (0.0, 0.0, 0.0))
    for k in range(L_STEP + 1, sc.steps):
        got = as_x(states[3][k + 1])
        if np.array_equal(got, rk4_next(core, states[3][k], want)):
            continue
        if np.array_equal(got, rk4_next(core, states[3][k], other)):
            raise HeldThrust(f"step {k}: ship 3, lost at step {L_STEP}, gets tau = {other} "
                             f"(lost_command = {policy!r})")
        raise AssertionError(f"step {k}: ship 3's state follows neither zero thrust nor its last command")
    # ships 1 and 2, never lost, got zero thrust from their (played) vessels all along: a sanity check
    # that the recorded states are the plant's RK4 of what it was sent
    for k in range(0, sc.steps, 37):
        assert np.array_equal(as_x(states[1][k + 1]), rk4_next(core, states[1][k], (0.0, 0.0, 0.0)))


@pytest.mark.timeout(120)  # a 3 s realtime plant (given 60 s)
def test_realtime_rejoined_member_is_not_answered_for_by_its_earlier_life(tmp_path):
    """A frozen process, thawed, may still answer states it was sent before its link was dropped
    (seen on CI: answers to steps 398-400 after a freeze from step 200, lost at 400, back at 600).
    Played here: vessel 3 falls silent after step L_STEP (zero thrust), its token vanishes at
    L_STEP + 5, comes back at L_STEP + 50, and only once the plant has announced the rejoin does the
    'thawed' vessel send a strong surge answering step L_STEP + 3, which is newer than any command
    the ship holds. The plant must drop it as a late answer: ship 3 drifts with zero thrust from
    its last answer to the end, and the run's count of late answers is exactly that one."""
    with PlayedRun(tmp_path, "rtlife") as r:
        sc, states = r.sc, r.states
        assert sc.lost_command == "zero"
        rejoined, back = threading.Event(), threading.Event()
        zero, surge = (0.0, 0.0, 0.0), (3.0, 0.0, 0.0)
        lost_step, rejoin_step = L_STEP + 5, L_STEP + 50

        def earlier_life(st: m.ShipState) -> None:
            if rejoined.wait(5.0):
                r.answer(st, surge, step=L_STEP + 3)
            back.set()

        def on_state(sample: zenoh.Sample) -> None:
            st = r.state(sample)
            if st.ship != 3 or st.step <= L_STEP or back.is_set():
                r.answer(st, zero)
            elif st.step == lost_step:
                r.tokens[3].undeclare()
            elif st.step == rejoin_step:
                r.tokens[3] = r.hub.liveliness().declare_token(r.keys.alive("vessel", 3))
                threading.Thread(target=earlier_life, args=(st,)).start()

        def on_event(ev: m.Event) -> None:
            if ev.kind == "member_rejoined" and ev.ship == 3:
                rejoined.set()

        events: list[m.Event] = []
        r.play(on_state, events, on_event)
    assert rejoined.is_set() and back.is_set() and len(states[3]) == sc.steps + 1
    skip_unless_plant_kept_up(ended_detail(events), len(sc.ship_ids))  # an answer late by load is no earlier life
    assert [(e.kind, e.ship) for e in events if e.kind.startswith("member_")] == [
        ("member_lost", 3), ("member_rejoined", 3)]
    core = PlantCore(sc)
    for k in range(L_STEP, sc.steps):
        got = as_x(states[3][k + 1])
        if np.array_equal(got, rk4_next(core, states[3][k], surge)):
            raise HeldThrust(f"step {k}: ship 3 got the surge its earlier life sent for step {L_STEP + 3}")
        assert np.array_equal(got, rk4_next(core, states[3][k], zero)), k
    ended = ended_detail(events)
    assert ended["late_answers"] == 1
    assert ended["bad_messages"] == dict.fromkeys(ended["bad_messages"], 0)
