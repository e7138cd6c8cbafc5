"""A vessel's side of the loop with no I/O: one or more controllers fed by sampled ship states.

Each controller only ever sees its own ship's state; a group (several ships in one process) is just
a batch of independent controllers evaluated together, one row each.
"""

from __future__ import annotations

import numpy as np

from fleet.law import ControllerState, controller_step, initial_state
from fleet.messages import SCHEMA_VERSION, Command, Guidance, ShipState
from fleet.scenario import Scenario


class VesselCore:
    def __init__(self, sc: Scenario, ship_ids: list[int]):
        self.ids = list(ship_ids)
        self.ctl = sc.controller(self.ids)
        self.state: ControllerState | None = None
        self.last_step: int | None = None

    def answer(self, states: list[ShipState]) -> tuple[list[Command], list[Guidance]]:
        """Commands and telemetry for one sample of every ship of this group (in `ids` order)."""
        eta = np.array([s.eta for s in states], dtype=float)
        nu = np.array([s.nu for s in states], dtype=float)
        step, t = states[0].step, states[0].t
        if self.state is None or self.last_step is None or step != self.last_step + 1:
            # First sample, or a gap (restart/rejoin): rebuild the leader from the clock, project the
            # collaborator, start the disturbance estimate from zero.
            self.state = initial_state(self.ctl, eta, step)
        st = self.state
        tau, out, self.state = controller_step(self.ctl, st, eta, nu)
        self.last_step = step
        cmds, guid = [], []
        for i, sid in enumerate(self.ids):
            tau_i = tuple(tau[i].tolist())
            cmds.append(Command(SCHEMA_VERSION, sid, step, t, tau_i))
            guid.append(Guidance(
                SCHEMA_VERSION, sid, step, t, float(st.varpi_1[i]), float(st.varpi_c[i]),
                float(out.s_tilde[i]), float(out.e_tilde[i]), float(out.omega_tilde[i]), float(out.z_psi[i]),
                tuple(out.z_nu[i].tolist()), tuple(st.b_hat[i].tolist()), float(out.chi_d[i]),
                float(out.U_dm[i]), float(out.psi_d[i]), float(out.V_g[i]), tau_i))
        return cmds, guid
