"""3-DOF ship model, eqs. (1)-(3) (docs/guided-law.md section 2): kinematics, kinetics, the Cybership II
parameters.

Pure numerics, shared by the plant (which integrates it) and the law (which cancels it). The matrix
products work on components (floats or arrays, one row per ship) and are written out term by term
(no BLAS), so a ship's numbers do not depend on how many ships are evaluated together: a batch of
one and a batch of a hundred give the same bits.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from fleet import num

Array = np.ndarray


@dataclass(frozen=True)
class ShipParameters:
    """Rigid-body, added-mass and damping coefficients of a 3-DOF surface ship."""

    name: str
    source: str
    m: float
    Iz: float
    xg: float
    X_udot: float
    Y_vdot: float
    Y_rdot: float
    N_vdot: float
    N_rdot: float
    X_u: float
    X_uu: float  # X_|u|u
    X_uuu: float
    Y_v: float
    Y_vv: float  # Y_|v|v
    Y_rv: float  # Y_|r|v
    Y_r: float
    Y_vr: float  # Y_|v|r
    Y_rr: float  # Y_|r|r
    N_v: float
    N_vv: float
    N_rv: float
    N_r: float
    N_vr: float
    N_rr: float
    length: float  # length overall, m

    @cached_property
    def M(self) -> Array:
        """M = M_RB + M_A (symmetric positive definite)."""
        m, xg = self.m, self.xg
        return np.array(
            [
                [m - self.X_udot, 0.0, 0.0],
                [0.0, m - self.Y_vdot, m * xg - self.Y_rdot],
                [0.0, m * xg - self.N_vdot, self.Iz - self.N_rdot],
            ]
        )

    @cached_property
    def M_inv(self) -> Array:
        return np.linalg.inv(self.M)

    @cached_property
    def M_rows(self) -> tuple:
        """M as nested tuples of Python floats (for the component-wise products)."""
        return tuple(tuple(row) for row in self.M.tolist())

    @cached_property
    def M_inv_rows(self) -> tuple:
        return tuple(tuple(row) for row in self.M_inv.tolist())


CYBERSHIP_II = ShipParameters(
    name="cybership2-skjetne2004",
    source="Skjetne, Smogeli & Fossen (2004), A nonlinear ship manoeuvering model: identification and "
    "adaptive control with experiments for a model ship, MIC 25(1):3-27 (Cybership II, 1:70)",
    m=23.8,
    Iz=1.76,
    xg=0.046,
    X_udot=-2.0,
    Y_vdot=-10.0,
    Y_rdot=0.0,
    N_vdot=0.0,
    N_rdot=-1.0,
    X_u=-0.72253,
    X_uu=-1.32742,
    X_uuu=-5.86643,
    Y_v=-0.88965,
    Y_vv=-36.47287,
    Y_rv=-0.805,
    Y_r=-7.250,
    Y_vr=-0.845,
    Y_rr=-3.45,
    N_v=0.03130,
    N_vv=3.95645,
    N_rv=0.130,
    N_r=-1.900,
    N_vr=0.080,
    N_rr=-0.750,
    length=1.255,
)

SHIP_MODELS: dict[str, ShipParameters] = {"cybership2": CYBERSHIP_II}


def mat3_vec(A: tuple, x0: num.Num, x1: num.Num, x2: num.Num) -> tuple:
    """A x for a constant 3x3 A (nested tuples of floats) on components (floats or arrays).

    Written out so a ship's bits never depend on how many ships are evaluated together."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = A
    return (a00 * x0 + a01 * x1 + a02 * x2, a10 * x0 + a11 * x1 + a12 * x2, a20 * x0 + a21 * x1 + a22 * x2)


def mass_times(p: ShipParameters, x0: num.Num, x1: num.Num, x2: num.Num) -> tuple:
    """M x."""
    return mat3_vec(p.M_rows, x0, x1, x2)


def coriolis_times(p: ShipParameters, u: num.Num, v: num.Num, r: num.Num,
                   x0: num.Num, x1: num.Num, x2: num.Num) -> tuple:
    """C(nu) x, with C = C_RB + C_A skew-symmetric: c13 = -(M22 v + (M23+M32)/2 r), c23 = M11 u."""
    (m11, _, _), (_, m22, m23), (_, m32, _) = p.M_rows
    c13 = -(m22 * v + 0.5 * (m23 + m32) * r)
    c23 = m11 * u
    return (c13 * x2, c23 * x2, -c13 * x0 - c23 * x1)


def damping_times(p: ShipParameters, u: num.Num, v: num.Num, r: num.Num,
                  x0: num.Num, x1: num.Num, x2: num.Num) -> tuple:
    """D(nu) x with the nonlinear Cybership II damping terms."""
    au, av, ar = abs(u), abs(v), abs(r)
    d11 = -p.X_u - p.X_uu * au - p.X_uuu * u * u
    d22 = -p.Y_v - p.Y_vv * av - p.Y_rv * ar
    d23 = -p.Y_r - p.Y_vr * av - p.Y_rr * ar
    d32 = -p.N_v - p.N_vv * av - p.N_rv * ar
    d33 = -p.N_r - p.N_vr * av - p.N_rr * ar
    return (d11 * x0, d22 * x1 + d23 * x2, d32 * x1 + d33 * x2)


def body_from_earth(c: num.Num, s: num.Num, b0: num.Num, b1: num.Num, b2: num.Num) -> tuple:
    """R(psi)^T b, given c, s = cos psi, sin psi."""
    return (c * b0 + s * b1, -s * b0 + c * b1, b2)


def earth_from_body(c: num.Num, s: num.Num, x0: num.Num, x1: num.Num, x2: num.Num) -> tuple:
    """R(psi) x, given c, s = cos psi, sin psi."""
    return (c * x0 - s * x1, s * x0 + c * x1, x2)


def ship_rates(p: ShipParameters, s: tuple, tau: tuple, b: tuple) -> tuple:
    """d/dt (x, y, psi, u, v, r) of eq. (1)-(2) on components (floats for one ship, arrays for many):
    eta_dot = R nu, M nu_dot = tau + R^T b - C(nu) nu - D(nu) nu."""
    _, _, psi, u, v, r = s
    cp, sp = num.cos(psi), num.sin(psi)
    bb = body_from_earth(cp, sp, *b)
    cc = coriolis_times(p, u, v, r, u, v, r)
    dd = damping_times(p, u, v, r, u, v, r)
    nd = mat3_vec(p.M_inv_rows, tau[0] + bb[0] - cc[0] - dd[0], tau[1] + bb[1] - cc[1] - dd[1],
                  tau[2] + bb[2] - cc[2] - dd[2])
    return (*earth_from_body(cp, sp, u, v, r), *nd)


G = 9.81  # m/s^2
IMPLAUSIBLE_ACCELERATION_G = 100.0


def command_bound(p: ShipParameters) -> tuple[float, float, float]:
    """|X|, |Y|, |N| beyond which a command is not a thrust any actuator of this hull could give:
    it would accelerate the ship at rest by more than 100 g along the axis (N: 100 g at the bow).
    The guided law asks for far less even from starts tens of metres off its slot (gains of the
    paper); a scenario's own actuator limits are `thrust_limit`, which saturates instead."""
    a = IMPLAUSIBLE_ACCELERATION_G * G
    M = p.M
    return (float(a * M[0, 0]), float(a * M[1, 1]), float(a * M[2, 2] / (0.5 * p.length)))


def within_command_bound(tau: Sequence[num.Num], bound: tuple[float, float, float]) -> bool | Array:
    """The one test of a command against the hull's physical bound (`command_bound`): true where
    |X| <= bound[0], |Y| <= bound[1] and |N| <= bound[2]; a NaN component is never within.

    `tau` is three components: floats for one command (a bool back), or arrays of many commands,
    e.g. the columns `tau.T` of an (n, 3) array (a bool array back, one per command)."""
    return (abs(tau[0]) <= bound[0]) & (abs(tau[1]) <= bound[1]) & (abs(tau[2]) <= bound[2])


def disturbance_from(magnitude: float, from_deg: float) -> Array:
    """Earth-fixed force b of `magnitude` coming *from* compass direction `from_deg` (0 = north).

    "From the north" is meteorological: the force points south, b = [-magnitude, 0, 0].
    """
    a = np.deg2rad(from_deg)
    c, s = np.cos(a), np.sin(a)
    c = 0.0 if abs(c) < 1e-15 else c
    s = 0.0 if abs(s) < 1e-15 else s
    return np.array([-magnitude * c, -magnitude * s, 0.0]) + 0.0
