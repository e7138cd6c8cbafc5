"""The plant's numerics with no I/O: every ship's state, tau held over a step, the disturbance b,
and, with a `[sea]` table, the sea (fleet.sea: the current, wind and waves; docs/sea.md).

Used as is by the in-process engine and wrapped by the plant node.
"""

from __future__ import annotations

import msgspec
import numpy as np

from fleet import num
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
from fleet.sea import (
    SCALAR_FLEET,
    Sea,
    equivalent_force,
    ground_from_relative,
    relative_from_ground,
    rk4_relative,
    rk4_relative_rows,
)
from fleet.sea_spec import sea_models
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
        # the sea: the state integrated is (eta, nu_r), the velocity relative to the water; self.x
        # stays (eta, nu), the ground velocity every state message carries
        self.sea: Sea | None = None
        if sc.sea is not None:
            self.sea = Sea(sea_models(sc.sea, [s.model for s in sc.ships]), sc.sea.seed, self.ids, self.dt)
            self._now: tuple | None = None  # (step, water, loads) at the step the sea was last read
            vc = self._sea_now()[0]
            self.xr = self.x.copy()
            self.xr[:, 3:] = np.stack(relative_from_ground(self.x[:, 2], tuple(self.x[:, 3:].T), vc), axis=-1)

    @property
    def t(self) -> float:
        return self.step * self.dt

    def states(self) -> list[ShipState]:
        t = self.t
        step = self.step
        if self.sea is not None:
            return self._sea_states()
        return [ShipState(SCHEMA_VERSION, sid, step, t, tuple(row[:3]), tuple(row[3:]), tuple(ta), tuple(sat))
                for sid, row, ta, sat in zip(self.ids, self.x.tolist(), self.tau_applied.tolist(),
                                             self.saturated.tolist(), strict=True)]

    # -- the sea -------------------------------------------------------------------------------------
    def _sea_now(self) -> tuple:
        """The water's velocity at the ships and the wind and wave loads on them at this step (held
        over the step, like tau): read once per step."""
        if self._now is None or self._now[0] != self.step:
            x = self.x
            self._now = (self.step, self.sea.water(x[:, 0], x[:, 1]), self.sea.loads(x[:, 2], x[:, 3], x[:, 4]))
        return self._now[1], self._now[2]

    def environment(self) -> tuple[np.ndarray, np.ndarray]:
        """(b_env (n, 3), current (n, 2)) at this step: the earth-fixed force the sea puts on each ship
        as the law's model sees it (fleet.sea.equivalent_force: what b_hat estimates) and the water's
        earth-fixed velocity at it."""
        vc, load = self._sea_now()
        x, xr = self.x, self.xr
        b = tuple(float(c) for c in self.b)
        if len(self.ids) <= SCALAR_FLEET:
            env_rows, vc_rows = self._environment_rows()
            return np.array(env_rows, dtype=float), np.array(vc_rows, dtype=float)
        cp, sp = num.cos(x[:, 2]), num.sin(x[:, 2])
        rate = self.sea.water_rate(cp * x[:, 3] - sp * x[:, 4], sp * x[:, 3] + cp * x[:, 4])
        env = np.empty((len(self.ids), 3))
        for model, rows in self.groups:
            env[rows] = np.stack(equivalent_force(
                model, x[rows, 2], tuple(x[rows, 3:].T), tuple(xr[rows, 3:].T), tuple(c[rows] for c in load), b,
                (rate[0][rows], rate[1][rows])), axis=-1)
        return env, np.stack(vc, axis=-1)

    def _environment_rows(self) -> tuple[list, list]:
        """`environment` ship by ship on floats, as lists of tuples (the same bits, less overhead)."""
        vc, load = self._sea_now()
        b = tuple(float(c) for c in self.b)
        env_rows = []
        sheared = self.sea.m.current is not None and self.sea.m.current.shear != 0.0
        rate = (0.0, 0.0)
        for p, xi, xri, l0, l1, l2 in zip(self.models, self.x.tolist(), self.xr.tolist(), *(c.tolist() for c in load),
                                           strict=True):
            if sheared:
                cp, sp = num.cos(xi[2]), num.sin(xi[2])
                rate = self.sea.water_rate(cp * xi[3] - sp * xi[4], sp * xi[3] + cp * xi[4])
            env_rows.append(equivalent_force(p, xi[2], (xi[3], xi[4], xi[5]), (xri[3], xri[4], xri[5]),
                                             (l0, l1, l2), b, rate))
        return env_rows, list(zip(vc[0].tolist(), vc[1].tolist(), strict=True))

    def _sea_states(self) -> list[ShipState]:
        t, step = self.t, self.step
        if len(self.ids) <= SCALAR_FLEET:
            env_rows, vc_rows = self._environment_rows()
            return [ShipState(SCHEMA_VERSION, sid, step, t, (row[0], row[1], row[2]), (row[3], row[4], row[5]),
                              tuple(ta), tuple(sat), e, c)
                    for sid, row, ta, sat, e, c in zip(self.ids, self.x.tolist(), self.tau_applied.tolist(),
                                                       self.saturated.tolist(), env_rows, vc_rows, strict=True)]
        env, vc = self.environment()
        return [ShipState(SCHEMA_VERSION, sid, step, t, tuple(row[:3]), tuple(row[3:]), tuple(ta), tuple(sat),
                          tuple(e), tuple(c))
                for sid, row, ta, sat, e, c in zip(self.ids, self.x.tolist(), self.tau_applied.tolist(),
                                                   self.saturated.tolist(), env.tolist(), vc.tolist(), strict=True)]

    def _advance_sea(self, tau: np.ndarray) -> None:
        """Every ship through the water from step k to k+1: the relative-velocity equations with the
        current, and tau plus the wind and wave loads, held over the step; then the sea moves on and
        the ground velocity is taken in the water at the new step and place."""
        vc, load = self._sea_now()
        b = tuple(float(c) for c in self.b)
        if len(self.ids) <= SCALAR_FLEET:  # `rk4_relative_rows` ship by ship, each with its own hull
            self._advance_sea_rows(tau, vc, load, b)
            return
        total = tau + np.stack(load, axis=-1)
        xr = np.empty_like(self.xr)
        for model, rows in self.groups:
            xr[rows] = rk4_relative_rows(model, self.xr[rows], tuple(total[rows].T), b, (vc[0][rows], vc[1][rows]),
                                         self.dt)
        self.xr = xr
        self.sea.advance()
        self.step += 1
        x = xr.copy()
        vc = self.sea.water(x[:, 0], x[:, 1])
        x[:, 3:] = np.stack(ground_from_relative(xr[:, 2], tuple(xr[:, 3:].T), vc), axis=-1)
        self.x = x
        self._now = (self.step, vc, self.sea.loads(x[:, 2], x[:, 3], x[:, 4]))

    def _advance_sea_rows(self, tau: np.ndarray, vc: tuple, load: tuple, b: tuple) -> None:
        """`_advance_sea` ship by ship on floats (the same operations: the same bits)."""
        l0, l1, l2 = (c.tolist() for c in load)
        v0, v1 = (c.tolist() for c in vc)
        rows = [rk4_relative(p, tuple(xi), (ti[0] + l0[i], ti[1] + l1[i], ti[2] + l2[i]), b, (v0[i], v1[i]), self.dt)
                for i, (p, xi, ti) in enumerate(zip(self.models, self.xr.tolist(), tau.tolist(), strict=True))]
        self.xr = np.array(rows, dtype=float)
        self.sea.advance()
        self.step += 1
        vc = self.sea.water([r[0] for r in rows], [r[1] for r in rows])
        ground = [(r[0], r[1], r[2], *ground_from_relative(r[2], (r[3], r[4], r[5]), (w0, w1)))
                  for r, w0, w1 in zip(rows, vc[0].tolist(), vc[1].tolist(), strict=True)]
        self.x = np.array(ground, dtype=float)
        self._now = (self.step, vc, self.sea.loads([g[2] for g in ground], [g[3] for g in ground],
                                                   [g[4] for g in ground]))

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
        if self.sea is not None:
            self._advance_sea(self.tau_applied)
            return
        if len(self.groups) == 1:
            self.x = rk4_step(self.model, self.x, tau, self.b, self.dt)
        else:
            x = np.empty_like(self.x)
            b = np.broadcast_to(np.asarray(self.b, dtype=float), tau.shape)
            for model, rows in self.groups:
                x[rows] = rk4_step(model, self.x[rows], tau[rows], b[rows], self.dt)
            self.x = x
        self.step += 1
