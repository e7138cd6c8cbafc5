"""A controller of your own for fleetsim: a PD law that holds each ship on its formation slot.

Plain Python, no fleetsim import. Name it in a scenario (the path is relative to the scenario file):

    [[ships]]
    id = 2
    slot = [0.0, 0.0]
    eta0 = [0.0, -4.0, 0.0]
    controller = "../examples/pd_controller.py:SlotPD"

fleetsim calls `SlotPD(ship_id, scenario)` once, in the ship's vessel process, with the scenario as a
dict (the TOML's tables and fields, defaults filled in), then `answer(step, t, eta, nu)` once per
step, and records `telemetry()` with the ship's guidance. docs/plugins.md is the whole contract.

The law: the slot is where the virtual leader, going at U along a straight path, puts this ship,
p_d(t) = p(varpi0 + U t) + R(chi_p) eps_f, with velocity U [cos chi_p, sin chi_p]. In the body frame,

    X = m_u (kp e_u + kd (u_d - u)),   Y = m_v (kp e_v + kd (v_d - v)),
    N = I_z (kp_psi wrap(chi_p - psi) - kd_psi r),

with (e_u, e_v) and (u_d, v_d) the position error and the slot's velocity turned into the body frame.
A hull without a sway actuator (the Otter) gets Y = 0 and steers towards the slot instead.
"""

from __future__ import annotations

import math

# The hulls' rigid-body mass and yaw inertia (what the gains are scaled by), kg and kg m^2
HULLS = {"cybership2": (23.8, 1.76), "otter": (80.0, 17.0)}
SWAY_ACTUATED = {"cybership2": True, "otter": False}


def wrap(a: float) -> float:
    """An angle in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class SlotPD:
    def __init__(self, ship_id: int, scenario: dict):
        path = scenario["path"]
        if path["kind"] != "line":
            raise ValueError(f"SlotPD follows straight lines only, not a {path['kind']!r} path")
        ship = next(s for s in scenario["ships"] if s["id"] == ship_id)
        self.model = ship.get("model", "cybership2")
        self.m, self.Iz = HULLS[self.model]
        self.sway = SWAY_ACTUATED[self.model]
        self.chi = math.radians(path["heading_deg"])
        self.origin = path["origin"]
        self.U, self.w0 = scenario["leader"]["speed"], scenario["leader"]["varpi0"]
        self.slot = ship["slot"]
        self.kp, self.kd, self.kp_psi, self.kd_psi = 0.5, 2.0, 2.0, 3.0
        self.e = (0.0, 0.0)

    def slot_at(self, t: float) -> tuple[float, float]:
        """Where the slot is at time t (north, east)."""
        c, s = math.cos(self.chi), math.sin(self.chi)
        w = self.w0 + self.U * t
        along, cross = self.slot
        return (self.origin[0] + c * w + c * along - s * cross, self.origin[1] + s * w + s * along + c * cross)

    def answer(self, step: int, t: float, eta: list[float], nu: list[float]) -> list[float]:
        x, y, psi = eta
        u, v, r = nu
        xd, yd = self.slot_at(t)
        cp, sp = math.cos(psi), math.sin(psi)
        dn, de = xd - x, yd - y
        e_u, e_v = cp * dn + sp * de, -sp * dn + cp * de  # the error in the body frame
        vn, ve = self.U * math.cos(self.chi), self.U * math.sin(self.chi)
        u_d, v_d = cp * vn + sp * ve, -sp * vn + cp * ve
        self.e = (e_u, e_v)
        X = self.m * (self.kp * e_u + self.kd * (u_d - u))
        if self.sway:
            Y = self.m * (self.kp * e_v + self.kd * (v_d - v))
            heading = self.chi
        else:  # no sway force: turn towards the slot, a little ahead of it
            Y = 0.0
            heading = math.atan2(de + 2.0 * ve, dn + 2.0 * vn)
        N = self.Iz * (self.kp_psi * wrap(heading - psi) - self.kd_psi * r)
        return [X, Y, N]

    def telemetry(self) -> dict[str, float]:
        return {"e_u": self.e[0], "e_v": self.e[1]}
