"""A vessel's side of the loop with no I/O: one or more controllers fed by sampled ship states.

Each controller only ever sees its own ship's state. A vessel process runs the law on plain floats
(VesselCore: a group of ships in one process is a list of independent controllers). The in-process
engine, where every ship answers every step, evaluates a large fleet's law once per step on arrays,
one row per ship (FleetBatch): each row is still its own controller, with its own state, fed its own
ship's sample alone, and its answers are bit for bit those of the float controller (see fleet.num).
"""

from __future__ import annotations

import numpy as np

from fleet.law import Controller, ControllerState, controller_step, initial_state, split
from fleet.messages import SCHEMA_VERSION, Command, Guidance, ShipState
from fleet.scenario import Scenario


def answer_messages(ship: int, step: int, t: float, tau: tuple, now: ControllerState, s_tilde: float,
                    e_tilde: float, omega_tilde: float, z_psi: float, z_nu: tuple, chi_d: float, U_dm: float,
                    psi_d: float, V_g: float) -> tuple[Command, Guidance]:
    """The command and the guidance telemetry answering one state (`now` is the controller's state
    the law was evaluated at)."""
    return (Command(SCHEMA_VERSION, ship, step, t, tau),
            Guidance(SCHEMA_VERSION, ship, step, t, now.varpi_1, now.varpi_c, s_tilde, e_tilde, omega_tilde,
                     z_psi, z_nu, now.b_hat, chi_d, U_dm, psi_d, V_g, tau))


class VesselController:
    """One ship's controller: constants, explicit state, and the step it last answered."""

    def __init__(self, ctl: Controller, ship: int):
        self.ctl, self.ship = ctl, ship
        self.state: ControllerState | None = None
        self.last_step: int | None = None

    def answer(self, st: ShipState) -> tuple[Command, Guidance]:
        if self.state is None or self.last_step is None or st.step != self.last_step + 1:
            # First sample, or a gap (restart/rejoin): rebuild the leader from the clock, project the
            # collaborator, start the disturbance estimate from zero.
            self.state = initial_state(self.ctl, st.eta, st.step)
        now = self.state
        tau, out, self.state = controller_step(self.ctl, now, st.eta, st.nu)
        self.last_step = st.step
        return answer_messages(self.ship, st.step, st.t, tau, now, out.s_tilde, out.e_tilde, out.omega_tilde,
                               out.z_psi, out.z_nu, out.chi_d, out.U_dm, out.psi_d, out.V_g)


class VesselCore:
    """The controllers of a group of ships (one or more), each independent of the others."""

    def __init__(self, sc: Scenario, ship_ids: list[int]):
        self.ids = list(ship_ids)
        self.controllers = {sid: VesselController(sc.controller_of(sid), sid) for sid in self.ids}

    def answer(self, states: list[ShipState]) -> tuple[list[Command], list[Guidance]]:
        """Commands and telemetry for one sample of every ship of this group."""
        cmds, guid = [], []
        for st in states:
            c, g = self.controllers[st.ship].answer(st)
            cmds.append(c)
            guid.append(g)
        return cmds, guid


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
        self.alone = VesselCore(sc, self.ids) if len(self.ids) < BATCH_FLEET else None
        self.ctl = sc.controller(self.ids)
        self.state: ControllerState | None = None

    def answer(self, states: list[ShipState], x: np.ndarray) -> tuple[np.ndarray, list[Command], list[Guidance]]:
        """tau (n, 3), commands and telemetry answering one sample of every ship: its states (in
        ship order) and the same as rows of x (n, 6)."""
        if self.alone is not None:
            cmds, guid = self.alone.answer(states)
            return np.array([c.tau for c in cmds], dtype=float), cmds, guid
        step, t = states[0].step, states[0].t
        eta, nu = split(x[:, :3]), split(x[:, 3:])
        if self.state is None:
            self.state = initial_state(self.ctl, eta, step)
        now = self.state
        tau, out, self.state = controller_step(self.ctl, now, eta, nu)
        n = len(self.ids)
        taus = _columns(tau, n)
        rows = zip(self.ids, taus, _floats(now.varpi_1, n), _floats(now.varpi_c, n), _columns(now.b_hat, n),
                   *(_floats(v, n) for v in (out.s_tilde, out.e_tilde, out.omega_tilde, out.z_psi)),
                   _columns(out.z_nu, n), *(_floats(v, n) for v in (out.chi_d, out.U_dm, out.psi_d, out.V_g)),
                   strict=True)
        cmds, guid = [], []
        for sid, tau_i, w1, wc, bh, s_t, e_t, o_t, zp, zn, cd, ud, pd, vg in rows:
            c, g = answer_messages(sid, step, t, tau_i, ControllerState(bh, wc, w1), s_t, e_t, o_t, zp, zn, cd,
                                   ud, pd, vg)
            cmds.append(c)
            guid.append(g)
        return np.array(taus, dtype=float), cmds, guid
