"""A vessel's side of the loop with no I/O: one or more controllers fed by sampled ship states.

Each controller only ever sees its own ship's state. A vessel process runs the law on plain floats
(VesselCore: a group of ships in one process is a list of independent controllers). The in-process
engine, where every ship answers every step, evaluates a large fleet's law once per step on arrays,
one row per ship (FleetBatch): each row is still its own controller, with its own state, fed its own
ship's sample alone, and its answers are bit for bit those of the float controller (see fleet.num).
"""

from __future__ import annotations

import msgspec
import numpy as np

from fleet import law_underactuated as ua
from fleet.law import (
    Controller,
    ControllerState,
    controller_step,
    hold_adaptation,
    initial_state,
    project_collaborator,
    split,
)
from fleet.leader import LeaderParams, LeaderState, leader_advance, leader_start
from fleet.links import Intake
from fleet.messages import SCHEMA_VERSION, Command, Feedback, Guidance, ImplausibleThrust, Leader, ShipState
from fleet.model import command_bound, within_command_bound
from fleet.plugins import Plugin
from fleet.scenario import Scenario


def answer_messages(ship: int, step: int, t: float, tau: tuple, now: ControllerState, s_tilde: float,
                    e_tilde: float, omega_tilde: float, z_psi: float, z_nu: tuple, chi_d: float, U_dm: float,
                    psi_d: float, V_g: float, bound: tuple[float, float, float], more: dict | None = None
                    ) -> tuple[Command, Guidance]:
    """The command and the guidance telemetry answering one state (`now` is the controller's state
    the law was evaluated at; `more`: the underactuated controller's own telemetry fields). A thrust
    beyond the hull's physical bound is never sent: the law has blown up (ImplausibleThrust), as a
    non-finite number would say."""
    if not within_command_bound(tau, bound):
        raise ImplausibleThrust(f"ship {ship} at step {step} asked for tau = {list(tau)}, beyond the hull's "
                                f"physical bound {[round(b) for b in bound]}")
    return (Command(SCHEMA_VERSION, ship, step, t, tau),
            Guidance(SCHEMA_VERSION, ship, step, t, now.varpi_1, now.varpi_c, s_tilde, e_tilde, omega_tilde,
                     z_psi, z_nu, now.b_hat, chi_d, U_dm, psi_d, V_g, tau, **(more or {})))


def underactuated_telemetry(ctl: ua.UnderactuatedController, out: ua.UnderactuatedOutput,
                            now: ua.UnderactuatedState) -> dict:
    """The Guidance fields only the underactuated controller has."""
    more = {"sideslip": out.sideslip, "psi_cmd": out.psi_cmd, "r_f": now.r_f, "w_hat": now.w_hat, "U_d": out.U_d}
    if ctl.ua.heading == "alos":
        more["beta_hat"] = now.beta_hat
    if out.thrust is not None:
        more["thrust"] = out.thrust
    return more


class VesselController:
    """One ship's controller: constants, explicit state, and the step it last answered.

    Under strategic path following (`lead` given) it also keeps its own copy of the virtual leader
    (varpi_1, U): taken from the leader's message of the step when there is one, dead-reckoned
    from the last one otherwise (U* held at the last target received, or U_1 once the leader is
    lost: the paper's open-loop leader, which every vessel then integrates alike)."""

    def __init__(self, ctl: Controller, ship: int, lead: LeaderParams | None = None, plugin: Plugin | None = None):
        self.ctl, self.ship, self.lead, self.plugin = ctl, ship, lead, plugin
        self.underactuated = isinstance(ctl, ua.UnderactuatedController)
        self.bound = command_bound(ctl.model)
        self.state: ControllerState | None = None
        self.last_step: int | None = None
        self.b_before: tuple | None = None  # b_hat the last step was evaluated with (anti-windup)
        self.copy: LeaderState | None = None  # this vessel's copy of the leader (path following)
        self.last_msg: LeaderState | None = None  # the newest leader message received
        self._reckoned: tuple[int, float] | None = None  # (base step, U*) the copy was carried forward with
        self.leader_lost = False  # the leader's token is gone: dead-reckon towards U_1
        self.dead_reckoned = 0  # steps answered without a leader message of that step

    def _leader_at(self, step: int, msg: Leader | None) -> LeaderState:
        """The leader at `step`: its message of that step, else carried forward from the newest
        message received (U* held at its target, or U_1 once the leader is lost). Every vessel
        that got the same last message computes the same copy, bit for bit."""
        p = self.lead
        if msg is not None and (self.last_msg is None or msg.step > self.last_msg.step):
            self.last_msg = LeaderState(msg.step, msg.varpi_1, msg.U, msg.U_dot, msg.U_target)
        base = self.last_msg
        if base is not None and base.step == step:
            self.leader_lost = False  # the leader's message of this very step: it is back
            return base
        self.dead_reckoned += 1
        if base is None or base.step > step:
            base = leader_start(p)  # nothing received yet: the paper's leader from the clock
        target = p.U_1 if (self.leader_lost or self.last_msg is None) else base.U_target
        c = self.copy
        if not (c is not None and self._reckoned == (base.step, target) and base.step <= c.step <= step):
            c = base
        while c.step < step:
            c = leader_advance(p, c, target)
        self._reckoned = (base.step, target)
        return c

    def answer(self, st: ShipState, leader: Leader | None = None) -> tuple[Command, Guidance]:
        fresh = self.state is None or self.last_step is None or st.step != self.last_step + 1
        U = U_dot = w_next = None
        if self.lead is not None:
            self.copy = c = self._leader_at(st.step, leader)
            U, U_dot = c.U, c.U_dot
            w_next = c.varpi_1  # replaced at the next step by the leader's message or the dead-reckoned copy
        if fresh:
            # First sample, or a gap (restart/rejoin): the leader rebuilt from the clock (or this
            # vessel's copy of the leader on the network), the collaborator projected, the disturbance
            # estimate from zero.
            if self.underactuated:
                w1 = None if (self.copy is None or self.lead is None) else self.copy.varpi_1
                self.state = ua.initial_state(self.ctl, st.eta, st.nu, st.step, w1)
            elif self.copy is None or self.lead is None:
                self.state = initial_state(self.ctl, st.eta, st.step)
            else:
                w1 = self.copy.varpi_1
                self.state = ControllerState((0.0, 0.0, 0.0), project_collaborator(self.ctl, st.eta[0], st.eta[1], w1),
                                             w1)
        else:
            if self.b_before is not None and self.ctl.anti_windup:
                self.state = hold_adaptation(self.ctl, self.state, self.b_before, st.saturated)
            if self.copy is not None:
                self.state = self.state._replace(varpi_1=self.copy.varpi_1)
        now = self.now = self.state
        self.b_before = now.b_hat
        step_law = ua.controller_step if self.underactuated else controller_step
        tau, out, self.state = step_law(self.ctl, now, st.eta, st.nu, U, U_dot, w_next)
        self.last_step, self.t, self.out, self.p = st.step, st.t, out, (st.eta[0], st.eta[1])
        more = underactuated_telemetry(self.ctl, out, now) if self.underactuated else None
        if self.plugin is not None:
            # a plug-in's answer is the command; the law above gave the guidance along its ship's track
            tau = self.plugin.answer(st.step, st.t, st.eta, st.nu)
            tel = self.plugin.telemetry(st.step)
            more = {**(more or {}), **({"telemetry": tel} if tel else {})}
        return answer_messages(self.ship, st.step, st.t, tau, now, out.s_tilde, out.e_tilde, out.omega_tilde,
                               out.z_psi, out.z_nu, out.chi_d, out.U_dm, out.psi_d, out.V_g, self.bound, more)

    def feedback(self) -> Feedback:
        """What this vessel tells the leader about the step it last answered."""
        assert self.copy is not None and self.last_step is not None
        c = self.copy
        return Feedback(SCHEMA_VERSION, self.ship, self.last_step, self.t, float(self.out.omega_tilde),
                        float(self.now.varpi_c), c.varpi_1, c.U, self.p)


def plugin_of(sc: Scenario, ship: int) -> Plugin | None:
    """A ship's plug-in controller, made by its factory (None: a built-in law)."""
    spec = sc.plugin_of(ship)
    if spec is None:
        return None
    model = sc.controller_of(ship).model
    return Plugin(ship, spec, msgspec.to_builtins(sc), model.sway_actuated, command_bound(model))


class VesselCore:
    """The controllers of a group of ships (one or more), each independent of the others."""

    def __init__(self, sc: Scenario, ship_ids: list[int]):
        self.ids = list(ship_ids)
        lead = sc.leader_params() if sc.path_following else None
        self.controllers = {sid: VesselController(sc.controller_of(sid), sid, lead, plugin_of(sc, sid))
                            for sid in self.ids}
        self.sc = sc
        self.intake = Intake(sc, "leader") if lead is not None else None

    def answer(self, states: list[ShipState], leader: dict[int, Leader | None] | Leader | None = None
               ) -> tuple[list[Command], list[Guidance]]:
        """Commands and telemetry for one sample of every ship of this group; `leader`: the leader's
        message of the step (path following), one for all or per ship (None: missing)."""
        cmds, guid = [], []
        for st in states:
            lm = leader.get(st.ship) if isinstance(leader, dict) else leader
            if self.intake is not None:
                lm = self._through_link(st, lm)
            c, g = self.controllers[st.ship].answer(st, lm)
            cmds.append(c)
            guid.append(g)
        return cmds, guid

    def receive(self, lm: Leader) -> None:
        """A broadcast as it arrives (realtime: the vessel answers whatever step its states are at, so
        each broadcast is judged on every ship's link here, once, in the message's simulation time,
        the ship where it last was; `answer` then takes what its link let through)."""
        for sid in self.ids:
            c = self.controllers[sid]
            p = c.p if c.last_step is not None else tuple(self.sc.ship(sid).eta0[:2])
            self._offer(sid, lm, p)

    def _offer(self, ship: int, lm: Leader, p: tuple[float, float]) -> None:
        """Broadcast lm onto ship `ship`'s link. Each message is offered once: realtime, when it
        arrives (`receive`); otherwise when its step is answered, which happens once."""
        self.intake.offer(ship, lm, lm.step, p, lm.varpi_1)

    def _through_link(self, st: ShipState, lm: Leader | None) -> Leader | None:
        """The leader's message as ship st.ship gets it at step st.step: lost, delayed or out of range
        on its link (seeded faults, [comms] range), or as sent; a delayed one arrives steps later.
        `lm` (lockstep, the in-process engine: the broadcast of step st.step) is judged here, with
        the ship at that step's position; never one of a later step (it waits for its step)."""
        if lm is not None and lm.step <= st.step:
            self._offer(st.ship, lm, (st.eta[0], st.eta[1]))
        got = self.intake.release(st.ship, st.step)
        return max(got, key=lambda x: x.step) if got else None

    def link_counts(self) -> dict:
        return self.intake.faults.counts() if self.intake is not None else {}

    def feedback(self, ships: list[int] | None = None) -> list[Feedback]:
        """Each controller's feedback to the leader about the step it last answered."""
        return [self.controllers[s].feedback() for s in (self.ids if ships is None else ships)]


def _floats(v: object, n: int) -> list[float]:
    """One float per ship (a component the law left a scalar, say on a straight line, broadcast)."""
    if v.__class__ is np.ndarray and v.shape == (n,):
        return v.tolist()
    return np.broadcast_to(np.asarray(v, dtype=float), (n,)).tolist()


def _columns(v: tuple, n: int) -> list[tuple]:
    """Three components -> one (a, b, c) tuple of floats per ship."""
    return list(zip(*(_floats(c, n) for c in v), strict=True))


BATCH_FLEET = 20  # from this many ships, one array evaluation beats a float controller per ship
# (a float controller costs the same per ship at any size; an array evaluation has a fixed per-call cost
# that only a large fleet amortizes; bench/bench_core.py measures where the two cross)


class FleetBatch:
    """Every ship's controller, sampled every step from step 0 (no gaps: the in-process engine's
    fleet, not a member that restarts). From BATCH_FLEET ships on, the law is evaluated once per
    step on arrays, one row per ship; below, each vessel's own float controller answers. The two
    give the same bytes, so the choice is speed alone."""

    def __init__(self, sc: Scenario, ship_ids: list[int]):
        self.ids = list(ship_ids)
        # path following: each vessel keeps its own copy of the leader, on floats
        # per-ship hulls, controllers or gains: each its own float controller
        alone = len(self.ids) < BATCH_FLEET or sc.path_following or not sc.homogeneous
        self.alone = VesselCore(sc, self.ids) if alone else None
        self.ctl = sc.controller(self.ids)
        self.bound = command_bound(self.ctl.model)
        self.state: ControllerState | None = None
        self.b_before: tuple | None = None

    def answer(self, states: list[ShipState], x: np.ndarray, leader: Leader | None = None, telemetry: bool = True
               ) -> tuple[np.ndarray, list[Command], list[Guidance] | None]:
        """tau (n, 3), commands and telemetry answering one sample of every ship: its states (in
        ship order) and the same as rows of x (n, 6); `leader`: the leader's message (path following).
        `telemetry` False: no Guidance is made (None instead of the list; a step whose telemetry
        nobody keeps), the commands and the controllers' states are the same."""
        if self.alone is not None:
            cmds, guid = self.alone.answer(states, leader)
            return np.array([c.tau for c in cmds], dtype=float), cmds, guid
        step, t = states[0].step, states[0].t
        eta, nu = split(x[:, :3]), split(x[:, 3:])
        if self.state is None:
            self.state = initial_state(self.ctl, eta, step)
        elif self.b_before is not None and self.ctl.anti_windup:
            self.state = hold_adaptation(self.ctl, self.state, self.b_before, [st.saturated for st in states])
        now = self.state
        self.b_before = now.b_hat
        tau, out, self.state = controller_step(self.ctl, now, eta, nu)
        n = len(self.ids)
        taus = _columns(tau, n)
        tau_rows = np.array(taus, dtype=float)
        ids = self.ids
        within = within_command_bound(tau_rows.T, self.bound)
        if not within.all():  # the first ship beyond its bound raises, as answer_messages says it
            i = int(np.flatnonzero(~within)[0])
            answer_messages(ids[i], step, t, taus[i], now, 0.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0), 0.0, 0.0, 0.0, 0.0,
                            self.bound)
        cmds = [Command(SCHEMA_VERSION, sid, step, t, tau_i) for sid, tau_i in zip(ids, taus, strict=True)]
        if not telemetry:
            return tau_rows, cmds, None
        rows = zip(ids, taus, _floats(now.varpi_1, n), _floats(now.varpi_c, n), _columns(now.b_hat, n),
                   *(_floats(v, n) for v in (out.s_tilde, out.e_tilde, out.omega_tilde, out.z_psi)),
                   _columns(out.z_nu, n), *(_floats(v, n) for v in (out.chi_d, out.U_dm, out.psi_d, out.V_g)),
                   strict=True)
        # answer_messages' Guidance, field for field
        guid = [Guidance(SCHEMA_VERSION, sid, step, t, w1, wc, s_t, e_t, o_t, zp, zn, bh, cd, ud, pd, vg, tau_i)
                for sid, tau_i, w1, wc, bh, s_t, e_t, o_t, zp, zn, cd, ud, pd, vg in rows]
        return tau_rows, cmds, guid
