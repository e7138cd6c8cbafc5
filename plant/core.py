"""The plant's numerics with no I/O: every ship's state, tau held over a step, the disturbance b.

Used as is by the in-process engine and wrapped by the plant node.
"""

from __future__ import annotations

import msgspec
import numpy as np

from fleet.faults import (
    CommandDelayFault,
    CommandLossFault,
    DisturbanceFault,
    MeasurementDropoutFault,
    ThrustLimitFault,
    fault_step,
)
from fleet.messages import SCHEMA_VERSION, Command, ShipState
from fleet.model import SHIP_MODELS, allocate, command_bound, disturbance_from, within_command_bound
from fleet.scenario import Scenario
from plant.integrator import rk4_step, saturate


class PlantCore:
    def __init__(self, sc: Scenario):
        self.ids = sc.ship_ids
        self.index = {sid: i for i, sid in enumerate(self.ids)}
        self.models = [SHIP_MODELS[s.model] for s in sc.ships]  # each ship's hull
        self.model = self.models[0]
        # rows of the ships of each hull, in ship order: one integration per hull
        groups: dict[str, list[int]] = {}
        for i, s in enumerate(sc.ships):
            groups.setdefault(s.model, []).append(i)
        self.groups = [(SHIP_MODELS[k], np.array(v)) for k, v in groups.items()]
        # ships whose actuators cannot make every tau: the plant allocates and clips their thrust
        self.allocated = [i for i, mp in enumerate(self.models) if not mp.sway_actuated]
        self.dt = sc.timing.dt
        self.x = np.array([list(s.eta0) + list(s.nu0) for s in sc.ships], dtype=float)
        self.b = sc.b()
        lim = [s.thrust_limit if s.thrust_limit is not None else (np.inf,) * 3 for s in sc.ships]
        self.limit = np.array(lim, dtype=float)
        self.limited = bool(np.isfinite(self.limit).any())  # no limit anywhere: no clipping to do
        self.tau = np.zeros((len(self.ids), 3))  # the command held for each ship
        self.command_bound = command_bound(self.model)
        self.command_bounds = {sid: command_bound(mp) for sid, mp in zip(self.ids, self.models, strict=True)}
        # what the plant held over the step that led to the current state, and which axes it clipped
        self.tau_applied = np.zeros((len(self.ids), 3))
        self.saturated = np.zeros((len(self.ids), 3), dtype=bool)
        self.step = 0
        # (a measurement dropout acts in the vessel, fleet.vessel_machine; the plant only announces it)
        plant_side = (ThrustLimitFault | DisturbanceFault | CommandLossFault | CommandDelayFault
                      | MeasurementDropoutFault)
        self.plant_faults = [f for f in sc.faults if isinstance(f, plant_side)]

    @property
    def t(self) -> float:
        return self.step * self.dt

    def states(self) -> list[ShipState]:
        t = self.t
        step = self.step
        return [ShipState(SCHEMA_VERSION, sid, step, t, tuple(row[:3]), tuple(row[3:]), tuple(ta), tuple(sat))
                for sid, row, ta, sat in zip(self.ids, self.x.tolist(), self.tau_applied.tolist(),
                                             self.saturated.tolist(), strict=True)]

    def plausible(self, tau: tuple[float, float, float], ship: int | None = None) -> bool:
        """False for a thrust beyond the hull's physical bound (`command_bound`, of this ship's hull;
        of the first ship's without one): never applied."""
        bound = self.command_bound if ship is None else self.command_bounds[ship]
        return bool(within_command_bound(tau, bound))

    def apply(self, cmd: Command) -> None:
        """Hold this command's thrust on its ship from now on."""
        self.tau[self.index[cmd.ship]] = cmd.tau

    def apply_many(self, cmds: list[Command]) -> None:
        """Hold each of these commands' thrust on its ship from now on."""
        if len(cmds) > 3:
            self.tau[[self.index[c.ship] for c in cmds]] = [c.tau for c in cmds]
        else:
            for c in cmds:
                self.tau[self.index[c.ship]] = c.tau

    def apply_all(self, tau: np.ndarray) -> None:
        """Hold one thrust per ship (rows in ship order): every vessel answered at once."""
        self.tau[:] = tau

    def zero(self, ship: int) -> None:
        """No thrust on this ship from now on (a lost member under the "zero" policy)."""
        self.tau[self.index[ship]] = 0.0

    def set_thrust_limit(self, ship: int, limit: tuple[float, float, float]) -> None:
        self.limit[self.index[ship]] = limit
        self.limited = True

    def set_disturbance(self, magnitude: float, from_deg: float) -> None:
        self.b = disturbance_from(magnitude, from_deg)

    def apply_due_faults(self) -> list[tuple[str, int | None, dict]]:
        """Plant-side faults due at this step: a thrust limit or a disturbance change is applied here;
        every one is returned as (kind, ship, detail) for the caller to publish as an event."""
        out = []
        for f in self.plant_faults:
            if fault_step(f.t, self.dt) != self.step:
                continue
            if isinstance(f, ThrustLimitFault):
                self.set_thrust_limit(f.ship, f.limit)
                out.append(("fault", f.ship, {"kind": "thrust_limit", "limit": list(f.limit)}))
            elif isinstance(f, DisturbanceFault):
                self.set_disturbance(f.magnitude, f.from_deg)
                out.append(("fault", None, {"kind": "disturbance", "magnitude": f.magnitude,
                                            "from_deg": f.from_deg, "b": self.b.tolist()}))
            else:  # link faults act in the plant node, a dropout in the vessel; announced here when their window opens
                out.append(("fault", f.ship, msgspec.to_builtins(f)))
        return out

    def advance(self) -> None:
        """Integrate every ship from step k to k+1 with its held (saturated, allocated) tau."""
        tau = saturate(self.tau, self.limit) if self.limited else self.tau
        self.saturated = tau != self.tau if self.limited else np.zeros_like(self.saturated)
        if self.allocated:
            tau = np.array(tau, dtype=float)
            for i in self.allocated:  # what its propellers make of what it asked (and the thrust limit left)
                made, clipped = allocate(self.models[i], tuple(tau[i].tolist()))
                tau[i] = made
                self.saturated[i] |= np.array(clipped)
        self.tau_applied = np.array(tau, dtype=float)
        if len(self.groups) == 1:
            self.x = rk4_step(self.model, self.x, tau, self.b, self.dt)
        else:
            x = np.empty_like(self.x)
            b = np.broadcast_to(np.asarray(self.b, dtype=float), tau.shape)
            for model, rows in self.groups:
                x[rows] = rk4_step(model, self.x[rows], tau[rows], b[rows], self.dt)
            self.x = x
        self.step += 1
