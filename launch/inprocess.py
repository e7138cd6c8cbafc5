"""The in-process engine: plant and every vessel controller in one loop, sampled exactly as the
distributed fleet is (tau held by the plant over a step, each vessel integrating its own states
from the samples it gets), producing in memory the same encoded messages that travel over Zenoh."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fleet import messages as m
from fleet.faults import (
    DisturbanceFault,
    FeedbackDelayFault,
    FeedbackLossFault,
    LeaderDelayFault,
    LeaderLossFault,
    ThrustLimitFault,
)
from fleet.leader import LeaderCore
from fleet.links import Intake
from fleet.scenario import Scenario
from fleet.vessel import FleetBatch
from launch.progress import Progress
from logging_tools.mcap_io import RunData, ShipSeries
from plant.core import PlantCore

Sink = Callable[[str, bytes, int], None]  # key, payload, simulation time in ns


def t_ns(step: int, dt: float) -> int:
    return int(round(step * dt * 1e9))


@dataclass
class InprocessResult:
    steps: np.ndarray  # (N+1,)
    t: np.ndarray
    eta: np.ndarray  # (N+1, n, 3)
    nu: np.ndarray
    tau: np.ndarray  # (N+1, n, 3): the command answering each state
    wall_s: float
    events: list[m.Event]
    leader: list[m.Leader] = field(default_factory=list)  # the formation leader's broadcasts (path following)

    def run_data(self, sc: Scenario, path: Path, scenario_text: str, counts: dict[str, int]) -> RunData:
        """The run as `read_run` would give it back from its file (states, commands, events; not
        the guidance telemetry), straight from the engine's arrays: for the report at the end of a
        run without reading the file back."""
        ships = {sid: ShipSeries(sid, self.steps, self.t, self.eta[:, i], self.nu[:, i], self.steps, self.t,
                                 self.tau[:, i]) for i, sid in enumerate(sc.ship_ids)}
        return RunData(path, scenario_text, {}, ships, sorted(self.events, key=lambda e: e.t), [],
                       len(self.steps), counts, {}, leader=self.leader)


def unsupported_faults(sc: Scenario) -> list[str]:
    """Faults that need real processes and links (the distributed engine): all but the plant's own
    thrust limits and disturbance changes."""
    plant_side = ThrustLimitFault | DisturbanceFault | LeaderLossFault | LeaderDelayFault | FeedbackLossFault \
        | FeedbackDelayFault  # the coordination links' faults are pure bookkeeping, the same in both engines
    return sorted({f.__struct_config__.tag for f in sc.faults if not isinstance(f, plant_side)})


def run_inprocess(sc: Scenario, run: str, sink: Sink, steps: int | None = None, progress: bool = True,
                  stop: Callable[[], None] | None = None) -> InprocessResult:
    """Run the scenario for `steps` plant steps (default: its duration). States 0..N and the
    commands answering each are emitted, like the distributed fleet does. `stop` is called between
    steps and may raise to end the run there (a StopRequest's `check`)."""
    keys = m.Keys(run)
    n_steps = sc.steps if steps is None else steps
    plant = PlantCore(sc)
    ids = sc.ship_ids
    vessels = FleetBatch(sc, ids)  # every ship's controller, each on its own state, evaluated together
    n = len(ids)
    eta = np.empty((n_steps + 1, n, 3))
    nu = np.empty((n_steps + 1, n, 3))
    tau = np.empty((n_steps + 1, n, 3))
    prog = Progress(n_steps, sc.timing.dt, progress)
    mode = sc.timing.mode
    events: list[m.Event] = []
    lead = LeaderCore.fresh(sc.leader_params()) if sc.path_following else None
    if lead is not None:
        lead.live = set(ids)
    feedback_keys = {sid: keys.feedback(sid) for sid in ids}
    leader_msgs: list[m.Leader] = []
    fb_intake = Intake(sc, "feedback") if lead is not None else None
    state_keys = {sid: keys.state(sid) for sid in ids}
    cmd_keys = {sid: keys.cmd(sid) for sid in ids}
    guidance_keys = {sid: keys.guidance(sid) for sid in ids}

    def event(ev: m.Event, ns: int) -> None:
        events.append(ev)
        sink(keys.events, m.encode(ev), ns)

    event(m.Event(m.SCHEMA_VERSION, 0.0, "run_started", None, {"engine": "inprocess"}, 0), 0)
    for step in range(n_steps + 1):
        if stop is not None:
            stop()
        ns = t_ns(step, sc.timing.dt)
        for kind, ship, detail in plant.apply_due_faults():
            event(m.Event(m.SCHEMA_VERSION, plant.t, kind, ship, detail, step), ns)
        sink(keys.clock, m.encode(m.Clock(m.SCHEMA_VERSION, step, plant.t, mode)), ns)
        eta[step] = plant.x[:, :3]
        nu[step] = plant.x[:, 3:]
        states = plant.states()
        for st in states:
            sink(state_keys[st.ship], m.encode(st), ns)
        lm = None
        if lead is not None:
            # the leader of step k from every member's feedback of step k - 1, before the vessels answer
            if step > 0:
                for sid in ids:  # feedback(k - 1) as it reaches the leader: lost, delayed or in time
                    for fb in fb_intake.release(sid, step - 1):
                        for kind, ship in lead.take_feedback(fb):
                            event(m.Event(m.SCHEMA_VERSION, plant.t, kind, ship, {"step": step}, step), ns)
                for kind, ship in lead.drop_silent():
                    event(m.Event(m.SCHEMA_VERSION, plant.t, kind, ship, {"step": step, "why": "silent"}, step), ns)
                lead.tick()
            lm = lead.message()
            leader_msgs.append(lm)
            sink(keys.leader, m.encode(lm), ns)
        tau_k, cmds, guid = vessels.answer(states, plant.x, lm)
        for c, gd in zip(cmds, guid, strict=True):
            sink(cmd_keys[c.ship], m.encode(c), ns)
            sink(guidance_keys[gd.ship], m.encode(gd), ns)
        if lead is not None:
            assert vessels.alone is not None
            for fb in vessels.alone.feedback():
                sink(feedback_keys[fb.ship], m.encode(fb), ns)
                fb_intake.offer(fb.ship, fb, fb.step, fb.p, fb.varpi_1)
        # what the plant gets off the wire: JSON floats read back exactly (msgspec writes the
        # shortest repr that round-trips), as the distributed-equals-in-process tests show
        plant.apply_all(tau_k)
        tau[step] = plant.tau
        if step < n_steps:
            plant.advance()
        prog.update(step)
    prog.close()
    end = t_ns(n_steps, sc.timing.dt)
    event(m.Event(m.SCHEMA_VERSION, plant.t, "run_ended", None, {"steps": n_steps}, n_steps), end)
    s = np.arange(n_steps + 1)
    return InprocessResult(s, s * sc.timing.dt, eta, nu, tau, prog.elapsed(), events, leader_msgs)


def fault_free_eta(sc: Scenario, steps: int) -> np.ndarray:
    """Every ship's eta at steps 0..`steps` of the scenario, unrecorded: what the report compares a
    faulty run's other members with (logging_tools.report.FaultFreeRun)."""
    return run_inprocess(sc, "fault-free", lambda *_: None, steps=steps,
                         progress=steps * len(sc.ship_ids) >= 500_000).eta
