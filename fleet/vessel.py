"""A vessel's side of the loop with no I/O: one or more controllers fed by sampled ship states.

Each controller only ever sees its own ship's state and runs the law on plain floats; a group
(several ships in one process) is a list of independent controllers.
"""

from __future__ import annotations

from fleet.law import Controller, ControllerState, controller_step, initial_state
from fleet.messages import SCHEMA_VERSION, Command, Guidance, ShipState
from fleet.scenario import Scenario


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
        return (Command(SCHEMA_VERSION, self.ship, st.step, st.t, tau),
                Guidance(SCHEMA_VERSION, self.ship, st.step, st.t, now.varpi_1, now.varpi_c, out.s_tilde,
                         out.e_tilde, out.omega_tilde, out.z_psi, out.z_nu, now.b_hat, out.chi_d, out.U_dm,
                         out.psi_d, out.V_g, tau))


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
