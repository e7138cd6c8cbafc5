"""3-DOF ship model (1)-(3): kinematics, kinetics, Cybership II parameters, RK4.

Everything here is pure numerics on arrays whose leading axis is the ship: eta, nu, tau have shape
(n, 3). Matrix products are written out component by component (no BLAS), so a ship's numbers do
not depend on how many ships are stepped together: a batch of one and a batch of a hundred give the
same bits.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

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
)

SHIP_MODELS: dict[str, ShipParameters] = {"cybership2": CYBERSHIP_II}


def mat3_vec(A: Array, x: Array) -> Array:
    """A x for a constant 3x3 A and x of shape (..., 3), written out so batches do not change bits."""
    x0, x1, x2 = x[..., 0], x[..., 1], x[..., 2]
    return np.stack(
        [
            A[0, 0] * x0 + A[0, 1] * x1 + A[0, 2] * x2,
            A[1, 0] * x0 + A[1, 1] * x1 + A[1, 2] * x2,
            A[2, 0] * x0 + A[2, 1] * x1 + A[2, 2] * x2,
        ],
        axis=-1,
    )


def mass_times(p: ShipParameters, x: Array) -> Array:
    """M x."""
    return mat3_vec(p.M, x)


def coriolis_times(p: ShipParameters, nu: Array, x: Array) -> Array:
    """C(nu) x, with C = C_RB + C_A skew-symmetric: c13 = -(M22 v + (M23+M32)/2 r), c23 = M11 u."""
    M = p.M
    u, v, r = nu[..., 0], nu[..., 1], nu[..., 2]
    c13 = -(M[1, 1] * v + 0.5 * (M[1, 2] + M[2, 1]) * r)
    c23 = M[0, 0] * u
    return np.stack([c13 * x[..., 2], c23 * x[..., 2], -c13 * x[..., 0] - c23 * x[..., 1]], axis=-1)


def damping_times(p: ShipParameters, nu: Array, x: Array) -> Array:
    """D(nu) x with the nonlinear Cybership II damping terms."""
    u, v, r = nu[..., 0], nu[..., 1], nu[..., 2]
    au, av, ar = np.abs(u), np.abs(v), np.abs(r)
    d11 = -p.X_u - p.X_uu * au - p.X_uuu * u * u
    d22 = -p.Y_v - p.Y_vv * av - p.Y_rv * ar
    d23 = -p.Y_r - p.Y_vr * av - p.Y_rr * ar
    d32 = -p.N_v - p.N_vv * av - p.N_rv * ar
    d33 = -p.N_r - p.N_vr * av - p.N_rr * ar
    return np.stack(
        [d11 * x[..., 0], d22 * x[..., 1] + d23 * x[..., 2], d32 * x[..., 1] + d33 * x[..., 2]], axis=-1
    )


def body_from_earth(psi: Array, b: Array) -> Array:
    """R(psi)^T b for b of shape (..., 3)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.stack([c * b[..., 0] + s * b[..., 1], -s * b[..., 0] + c * b[..., 1], b[..., 2]], axis=-1)


def earth_from_body(psi: Array, x: Array) -> Array:
    """R(psi) x for x of shape (..., 3)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.stack([c * x[..., 0] - s * x[..., 1], s * x[..., 0] + c * x[..., 1], x[..., 2]], axis=-1)


def ship_derivative(p: ShipParameters, x: Array, tau: Array, b: Array) -> Array:
    """d/dt [eta, nu] of (1)-(2): eta_dot = R nu, M nu_dot = tau + R^T b - C(nu) nu - D(nu) nu."""
    eta, nu = x[..., :3], x[..., 3:]
    psi = eta[..., 2]
    b = np.broadcast_to(b, nu.shape)
    rhs = tau + body_from_earth(psi, b) - coriolis_times(p, nu, nu) - damping_times(p, nu, nu)
    return np.concatenate([earth_from_body(psi, nu), mat3_vec(p.M_inv, rhs)], axis=-1)


def saturate(tau: Array, limit: Array | None) -> Array:
    """Clip each thrust axis to [-limit, limit]; limit is (3,) or (n, 3) with inf meaning none."""
    if limit is None:
        return tau
    return np.clip(tau, -limit, limit)


def rk4_step(p: ShipParameters, x: Array, tau: Array, b: Array, dt: float) -> Array:
    """One classical RK4 step of every ship with tau and b held over the step."""
    k1 = ship_derivative(p, x, tau, b)
    k2 = ship_derivative(p, x + (0.5 * dt) * k1, tau, b)
    k3 = ship_derivative(p, x + (0.5 * dt) * k2, tau, b)
    k4 = ship_derivative(p, x + dt * k3, tau, b)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def disturbance_from(magnitude: float, from_deg: float) -> Array:
    """Earth-fixed force b of `magnitude` coming *from* compass direction `from_deg` (0 = north).

    "From the north" is meteorological: the force points south, b = [-magnitude, 0, 0].
    """
    a = np.deg2rad(from_deg)
    c, s = np.cos(a), np.sin(a)
    c = 0.0 if abs(c) < 1e-15 else c
    s = 0.0 if abs(s) < 1e-15 else s
    return np.array([-magnitude * c, -magnitude * s, 0.0]) + 0.0
