"""3-DOF ship model, eqs. (1)-(3) (docs/guided-law.md section 2): kinematics, kinetics, the hulls' parameter
sets (Cybership II, fully actuated; the Otter USV, two fixed stern propellers; docs/models.md) and the
plant's thrust allocation.

Pure numerics, shared by the plant (which integrates it) and the law (which cancels it). The matrix
products work on components (floats or arrays, one row per ship) and are written out term by term
(no BLAS), so a ship's numbers do not depend on how many ships are evaluated together: a batch of
one and a batch of a hundred give the same bits.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from fleet import num

Array = np.ndarray


@dataclass(frozen=True)
class Propellers:
    """Two fixed stern propellers, port and starboard at `arm` metres off the centre line: they make
    tau = [T_p + T_s, 0, arm (T_p - T_s)] (no sway force), each thrust in [thrust_min, thrust_max]."""

    arm: float  # m
    thrust_min: float  # N (astern, negative)
    thrust_max: float  # N


@dataclass(frozen=True)
class ShipParameters:
    """Rigid-body, added-mass and damping coefficients of a 3-DOF surface ship, its actuators and its
    outline. Damping: D(nu) of docs/guided-law.md section 1 plus, where `crossflow_k` is not zero,
    the strip-theory cross-flow drag k sum_i |v + x_i r| (v + x_i r) [0, 1, x_i] at the strips x_i."""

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
    beam: float = 0.29  # m
    crossflow_k: float = 0.0  # N s^2/m^2 per strip: 0.5 rho T C_d dx
    crossflow_x: tuple[float, ...] = ()  # strip positions x_i along the hull, m
    propellers: Propellers | None = None  # None: fully actuated, every tau as asked
    # outline in body axes (x forward, y starboard), m, first point repeated last: the hull drawn to scale
    outline: tuple[tuple[float, float], ...] = ()

    @property
    def sway_actuated(self) -> bool:
        return self.propellers is None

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
    beam=0.29,
    outline=((0.63, 0.0), (0.35, 0.145), (-0.63, 0.145), (-0.63, -0.145), (0.35, -0.145), (0.63, 0.0)),
)


def _strips(length: float, n: int) -> tuple[float, ...]:
    """x_i of the cross-flow strips, accumulated from the stern in steps of length/n as the source does."""
    out, x, dx = [], -0.5 * length, length / n
    for _ in range(n + 1):
        out.append(x)
        x += dx
    return tuple(out)


# Maritime Robotics Otter USV, 3-DOF reduction of Fossen's PythonVehicleSimulator vehicles/otter.py
# (docs/models.md gives the revision and every formula): M = [[85.5,0,0],[0,162.5,12.25],[0,12.25,42.65145]].
OTTER = ShipParameters(
    name="otter-pvs-61a8f41",
    source="T. I. Fossen, PythonVehicleSimulator, src/python_vehicle_simulator/vehicles/otter.py and lib/gnc.py, "
    "commit 61a8f411a53b5d666a8b8a4b906df3742e5771c8 (2024-03-11): Maritime Robotics Otter USV, 25 kg payload, "
    "reduced to surge, sway and yaw (roll, pitch, propeller lag and current dropped)",
    m=80.0,  # 55 kg hull + 25 kg payload
    Iz=16.977880859375,  # (H^T M_RB,CG H)_66: the yaw inertia about CO, radius of gyration 0.25 L
    xg=0.153125,  # CG with payload: (55 * 0.2 + 25 * 0.05) / 80
    X_udot=-5.5,  # -0.1 m_hull
    Y_vdot=-82.5,  # -1.5 m_hull
    Y_rdot=0.0,
    N_vdot=0.0,
    N_rdot=-25.6735693359375,  # -1.7 (I_g)_zz
    X_u=-77.55443234836703,  # -24.4 g / U_max, U_max = 6 kn
    X_uu=0.0,
    X_uuu=0.0,
    Y_v=-162.5,  # -M22 / T_sway, T_sway = 1 s
    Y_vv=0.0,
    Y_rv=0.0,
    Y_r=0.0,
    Y_vr=0.0,
    Y_rr=0.0,
    N_v=0.0,
    N_vv=0.0,
    N_rv=0.0,
    N_r=-42.65145019531249,  # -M33 / T_yaw, T_yaw = 1 s
    N_vr=0.0,
    N_rr=-426.5145019531249,  # 10 N_r: the source's yaw quadratic -10 D33 |r| r
    length=2.0,
    beam=1.08,
    crossflow_k=10.0516416315658,  # 0.5 * 1026 * T * C_d * L/20, T = 0.195122 m, C_d = Hoerner(0.25, T) = 1.004184
    crossflow_x=_strips(2.0, 20),
    propellers=Propellers(arm=0.395, thrust_min=-66.708, thrust_max=119.682),
    # two 0.25 m pontoons 1.08 m apart outside, joined by the deck
    outline=((1.0, -0.415), (0.8, -0.54), (-1.0, -0.54), (-1.0, -0.29), (-0.6, -0.29), (-0.6, 0.29), (-1.0, 0.29),
             (-1.0, 0.54), (0.8, 0.54), (1.0, 0.415), (0.8, 0.29), (0.3, 0.29), (0.3, -0.29), (0.8, -0.29),
             (1.0, -0.415)),
)

SHIP_MODELS: dict[str, ShipParameters] = {"cybership2": CYBERSHIP_II, "otter": OTTER}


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
    """D(nu) x with the nonlinear damping terms (Cybership II's full set; the Otter's linear, yaw
    quadratic and cross-flow terms)."""
    au, av, ar = abs(u), abs(v), abs(r)
    d11 = -p.X_u - p.X_uu * au - p.X_uuu * u * u
    d22 = -p.Y_v - p.Y_vv * av - p.Y_rv * ar
    d23 = -p.Y_r - p.Y_vr * av - p.Y_rr * ar
    d32 = -p.N_v - p.N_vv * av - p.N_rv * ar
    d33 = -p.N_r - p.N_vr * av - p.N_rr * ar
    if p.crossflow_k:
        c0, c1, c2 = crossflow_matrix(p, v, r)
        d22, d23, d32, d33 = d22 + c0, d23 + c1, d32 + c1, d33 + c2
    return (d11 * x0, d22 * x1 + d23 * x2, d32 * x1 + d33 * x2)


def crossflow_matrix(p: ShipParameters, v: num.Num, r: num.Num) -> tuple:
    """The cross-flow drag as a damping matrix: k sum_i |v + x_i r| [[1, x_i], [x_i, x_i^2]] in (sway, yaw),
    returned as its entries (k s_0, k s_1, k s_2), s_j = sum_i |v + x_i r| x_i^j. Times (v, r) it is the
    strip sum -[Y_cf, N_cf] = k sum_i |v + x_i r| (v + x_i r) [1, x_i]."""
    s0 = s1 = s2 = 0.0
    for x in p.crossflow_x:
        a = abs(v + x * r)
        s0, s1, s2 = s0 + a, s1 + a * x, s2 + a * (x * x)
    k = p.crossflow_k
    return k * s0, k * s1, k * s2


def body_from_earth(c: num.Num, s: num.Num, b0: num.Num, b1: num.Num, b2: num.Num) -> tuple:
    """R(psi)^T b, given c, s = cos psi, sin psi."""
    return (c * b0 + s * b1, -s * b0 + c * b1, b2)


def earth_from_body(c: num.Num, s: num.Num, x0: num.Num, x1: num.Num, x2: num.Num) -> tuple:
    """R(psi) x, given c, s = cos psi, sin psi."""
    return (c * x0 - s * x1, s * x0 + c * x1, x2)


def rk4(rates: Callable[[tuple], tuple], s: tuple, dt: float) -> tuple:
    """One classical RK4 step of s_dot = rates(s) on components (floats for one ship, arrays for
    many), whatever rates holds fixed over the step (tau, b, the current): the plant's one scheme
    (plant.integrator, fleet.sea.rk4_relative)."""
    h2 = 0.5 * dt
    k1 = rates(s)
    k2 = rates(tuple(a + h2 * k for a, k in zip(s, k1, strict=True)))
    k3 = rates(tuple(a + h2 * k for a, k in zip(s, k2, strict=True)))
    k4 = rates(tuple(a + dt * k for a, k in zip(s, k3, strict=True)))
    d6 = dt / 6.0
    return tuple(a + d6 * (q1 + 2.0 * q2 + 2.0 * q3 + q4) for a, q1, q2, q3, q4 in zip(s, k1, k2, k3, k4, strict=True))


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


def allocate(p: ShipParameters, tau: tuple) -> tuple[tuple, tuple]:
    """What the hull makes of a command tau = (X, Y, N) (floats), and which axes it could not give
    as asked: a fully actuated hull takes tau as it is; two propellers take T_p = (X + N/arm)/2,
    T_s = (X - N/arm)/2, each clipped to its bounds, and make [T_p + T_s, 0, arm (T_p - T_s)]
    (a sway force asked of them is not made and flagged, a clipped propeller flags X and N)."""
    pr = p.propellers
    if pr is None:
        return tuple(tau), (False, False, False)
    X, Y, N = tau
    tp, ts = propeller_thrusts(pr, X, N)
    cp, cs = min(max(tp, pr.thrust_min), pr.thrust_max), min(max(ts, pr.thrust_min), pr.thrust_max)
    clipped = cp != tp or cs != ts
    return (cp + cs, 0.0, pr.arm * (cp - cs)), (clipped, Y != 0.0, clipped)


def propeller_thrusts(pr: Propellers, X: num.Num, N: num.Num) -> tuple:
    """(T_p, T_s) that make surge force X and yaw moment N: the inverse of [[1, 1], [arm, -arm]]."""
    n = N / pr.arm
    return 0.5 * (X + n), 0.5 * (X - n)


def disturbance_from(magnitude: float, from_deg: float) -> Array:
    """Earth-fixed force b of `magnitude` coming *from* compass direction `from_deg` (0 = north).

    "From the north" is meteorological: the force points south, b = [-magnitude, 0, 0].
    """
    a = np.deg2rad(from_deg)
    c, s = np.cos(a), np.sin(a)
    c = 0.0 if abs(c) < 1e-15 else c
    s = 0.0 if abs(s) < 1e-15 else s
    return np.array([-magnitude * c, -magnitude * s, 0.0]) + 0.0
