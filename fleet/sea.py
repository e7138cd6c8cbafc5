"""The sea and the sensors (docs/sea.md): the water's velocity, wind, first-order waves, and what a
vessel measures of its ship. Pure numerics with no I/O: every random draw comes from a numpy
Generator the caller passes in (`stream` gives each process its own), and every function works on
arrays with one entry per ship.

Models and sources, in short (the formulas with their derivations are in docs/sea.md):

* Gauss-Markov processes x_dot = -mu x + w, sampled with their exact discrete form, so that their
  mean, variance and correlation time do not depend on the step (Fossen 2011, Section 8.3, and 2021,
  Section 10.3; Fossen's MSS `oceanCurrents` samples the same way).
* Current: a water velocity V_c(t, p) (speed and direction each a Gauss-Markov deviation from a
  mean, optionally a uniform cross-stream shear), entering the ship through the relative velocity
  nu_r = nu - nu_c: M nu_r_dot + C(nu_r) nu_r + D(nu_r) nu_r = tau, eta_dot = R(psi) nu_r + [V_c; 0]
  (Fossen 2011, Section 8.3; 2021, Section 10.3).
* Wind: the simple coefficient model C_X = -c_x cos(gamma), C_Y = c_y sin(gamma),
  C_N = c_n sin(2 gamma) scaled by q = rho_a V_rw^2 / 2 and the frontal and lateral areas
  (Fossen 2011, Section 8.1; 2021, Section 10.1), the wind speed a mean plus a Gauss-Markov gust.
* Waves: a second-order linear filter h(s) = K_w s / (s^2 + 2 lambda omega_0 s + omega_0^2) on white
  noise (Fossen 2011, Section 8.2; 2021, Section 10.2) tuned to a JONSWAP spectrum (DNV-RP-C205, Section 3.5.5), its
  elevation turned into first-order forces by the Froude-Krylov pressure on the ship's equivalent box.
* Sensors: Gaussian noise on position, heading and velocities, a lower sample rate (hold or dead
  reckoning in between) and measurement dropout windows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace

import numpy as np

from fleet import num
from fleet.model import G, ShipParameters, coriolis_times, damping_times, earth_from_body, mass_times, mat3_vec, rk4

Array = np.ndarray

RHO_AIR = 1.225  # kg/m^3, ISA sea level (15 C)
RHO_WATER = 1025.0  # kg/m^3, sea water
SATURATION_SIGMAS = 3.0  # a Gauss-Markov deviation is saturated at this many stationary sigmas

# One random stream per process, so each can be reseeded or switched on while the others keep their
# draws: stream(seed, name, *ids) seeds a Generator with (seed, the stream's number, ids...).
STREAMS = {"current_speed": 1, "current_direction": 2, "wind_gust": 3, "waves": 4, "sensors": 5}


def stream(seed: int, name: str, *ids: int) -> np.random.Generator:
    """The Generator of one random process (`STREAMS`), e.g. stream(7, "sensors", ship_id)."""
    return np.random.default_rng(np.random.SeedSequence([seed, STREAMS[name], *ids]))


class ShipNormals:
    """Standard normals for a per-ship process: ship i's from its own stream (seed, name, id_i), so
    one ship's draws never depend on which other ships exist. Drawn in blocks per ship (the same
    sequence as one at a time, at a fraction of the per-call cost)."""

    def __init__(self, seed: int, name: str, ship_ids: Sequence[int], block: int = 1024):
        self.rngs = [stream(seed, name, sid) for sid in ship_ids]
        self.block = block
        self.buf = np.empty((len(self.rngs), 0))
        self.pos = 0

    def draw(self, k: int) -> Array:
        """The next k normals of every ship, shape (n, k)."""
        if self.pos + k > self.buf.shape[1]:
            size = max(self.block, k)
            fresh = np.array([g.standard_normal(size) for g in self.rngs]).reshape(len(self.rngs), size)
            self.buf = np.concatenate([self.buf[:, self.pos:], fresh], axis=1)
            self.pos = 0
        out = self.buf[:, self.pos:self.pos + k]
        self.pos += k
        return out


# -- Gauss-Markov processes ----------------------------------------------------------------------------

@dataclass(frozen=True)
class GaussMarkov:
    """x_dot = -mu x + w with w white noise scaled so that the stationary standard deviation is
    `sigma` (its intensity is 2 mu sigma^2); x saturated at +-limit. Correlation time 1/mu."""

    mu: float  # 1/s, > 0
    sigma: float  # stationary standard deviation, >= 0
    limit: float = math.inf  # |x| <= limit

    def decay(self, dt: float) -> float:
        """phi = exp(-mu dt): the exact discrete transition over dt."""
        return math.exp(-self.mu * dt)

    def noise_std(self, dt: float) -> float:
        """Standard deviation of the exact discrete noise: sigma sqrt(1 - phi^2)."""
        return self.sigma * math.sqrt(-math.expm1(-2.0 * self.mu * dt))

    def start(self, rng: np.random.Generator, shape: int | tuple = ()) -> Array:
        """A draw from the stationary distribution N(0, sigma^2), saturated."""
        return np.clip(self.sigma * rng.standard_normal(shape), -self.limit, self.limit)

    def step(self, x: Array | float, rng: np.random.Generator, dt: float) -> Array | float:
        """x(t + dt) given x(t): exact for the linear process, then saturated (a float for a float)."""
        if x.__class__ is float:  # one process (the current's, the gust): no array overhead
            nxt = self.decay(dt) * x + self.noise_std(dt) * float(rng.standard_normal())
            return min(max(nxt, -self.limit), self.limit)
        x = np.asarray(x, dtype=float)
        nxt = self.decay(dt) * x + self.noise_std(dt) * rng.standard_normal(x.shape)
        return np.clip(nxt, -self.limit, self.limit)


def saturated(mu: float, sigma: float) -> GaussMarkov:
    """A Gauss-Markov deviation saturated at SATURATION_SIGMAS stationary sigmas (Fossen's bounds)."""
    return GaussMarkov(mu, sigma, SATURATION_SIGMAS * sigma)


# -- current -------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Current:
    """The water's velocity: mean speed (m/s) and direction (rad, where it flows to, from north
    towards east), their Gauss-Markov deviations, and a shear (1/s): the speed grows by `shear` per
    metre to the right of the flow (across it, measured from the origin), a divergence-free field."""

    speed: float
    direction: float
    speed_gm: GaussMarkov
    direction_gm: GaussMarkov
    shear: float = 0.0


def current_velocity(c: Current, speed_dev: Array | float, direction_dev: Array | float,
                     x: Array | float, y: Array | float) -> tuple[Array, Array]:
    """Earth-fixed water velocity (V_x north, V_y east) at positions (x, y), given the processes'
    deviations. The speed never goes below zero from its deviation; the shear may reverse the flow
    far to the left of it, as a linear shear flow does."""
    beta = c.direction + direction_dev
    cb, sb = np.cos(beta), np.sin(beta)
    across = -sb * x + cb * y  # coordinate to the right of the flow direction
    speed = np.maximum(c.speed + speed_dev, 0.0) + c.shear * across
    return speed * cb, speed * sb


def relative_rates(p: ShipParameters, s: tuple, tau: tuple, b: tuple, vc: tuple) -> tuple:
    """d/dt (x, y, psi, u_r, v_r, r) of the ship in an irrotational current vc = (V_x, V_y), held
    over the step, with the state's velocity relative to the water (Fossen 2011, Section 8.3):

        eta_dot = R(psi) nu_r + [V_x, V_y, 0]
        M nu_r_dot = tau + R(psi)^T b - C(nu_r) nu_r - D(nu_r) nu_r

    With vc = 0 this is `fleet.model.ship_rates`. The ground velocity is nu = nu_r + R^T [V_c; 0]
    (`ground_from_relative`). Components: floats for one ship, arrays for many."""
    _, _, psi, ur, vr, r = s
    cp, sp = num.cos(psi), num.sin(psi)
    bb = (cp * b[0] + sp * b[1], -sp * b[0] + cp * b[1], b[2])
    cc = coriolis_times(p, ur, vr, r, ur, vr, r)
    dd = damping_times(p, ur, vr, r, ur, vr, r)
    nd = mat3_vec(p.M_inv_rows, tau[0] + bb[0] - cc[0] - dd[0], tau[1] + bb[1] - cc[1] - dd[1],
                  tau[2] + bb[2] - cc[2] - dd[2])
    return (cp * ur - sp * vr + vc[0], sp * ur + cp * vr + vc[1], r, *nd)


def relative_from_ground(psi: Array | float, nu: tuple, vc: tuple) -> tuple:
    """nu_r = nu - nu_c with nu_c = R(psi)^T [V_x, V_y, 0]."""
    cp, sp = num.cos(psi), num.sin(psi)
    return (nu[0] - (cp * vc[0] + sp * vc[1]), nu[1] - (-sp * vc[0] + cp * vc[1]), nu[2])


def ground_from_relative(psi: Array | float, nu_r: tuple, vc: tuple) -> tuple:
    """nu = nu_r + nu_c."""
    cp, sp = num.cos(psi), num.sin(psi)
    return (nu_r[0] + cp * vc[0] + sp * vc[1], nu_r[1] - sp * vc[0] + cp * vc[1], nu_r[2])


def equivalent_force(p: ShipParameters, psi: Array | float, nu: tuple, nu_r: tuple, load: tuple, b: tuple,
                     water_rate: tuple = (0.0, 0.0)) -> tuple:
    """The earth-fixed force and moment (X north, Y east, N) that, in the ship's still-water model
    M nu_dot + C(nu) nu + D(nu) nu = tau + R(psi)^T b_eq (the law's, eq. (1)-(2)), gives the motion
    the ship makes in this sea: what the law's estimate b_hat estimates. With nu = nu_r + nu_c and
    the relative-velocity equations,

        R^T b_eq = R^T b + load + C(nu) nu + D(nu) nu - C(nu_r) nu_r - D(nu_r) nu_r + M nu_c_dot
        nu_c_dot = R^T V_c_dot + r (v_c, -u_c, 0)

    load the body-fixed wind and wave (X, Y, N), water_rate V_c_dot the earth-fixed rate of the
    water's velocity along the ship's track (the shear; the slow Gauss-Markov drift of the current
    is left out, as the models leave out its acceleration). Without a current it is b + R load."""
    u, v, r = nu
    ur, vr, rr = nu_r
    cp, sp = num.cos(psi), num.sin(psi)
    uc, vc = u - ur, v - vr  # the water's velocity in body axes
    mc = mass_times(p, cp * water_rate[0] + sp * water_rate[1] + r * vc, -sp * water_rate[0] + cp * water_rate[1]
                    - r * uc, 0.0 * r)
    cg, dg = coriolis_times(p, u, v, r, u, v, r), damping_times(p, u, v, r, u, v, r)
    cw, dw = coriolis_times(p, ur, vr, rr, ur, vr, rr), damping_times(p, ur, vr, rr, ur, vr, rr)
    d = [load[i] + cg[i] + dg[i] - cw[i] - dw[i] + mc[i] for i in range(3)]
    e = earth_from_body(cp, sp, *d)
    return b[0] + e[0], b[1] + e[1], b[2] + e[2]


def rk4_relative(p: ShipParameters, s: tuple, tau: tuple, b: tuple, vc: tuple, dt: float) -> tuple:
    """One classical RK4 step of `relative_rates` with tau, b and the current held over the step
    (`fleet.model.rk4`, the plant's scheme)."""
    return rk4(lambda q: relative_rates(p, q, tau, b, vc), s, dt)


SCALAR_FLEET = 12  # up to this many ships, stepping each on floats beats numpy's per-call overhead


def rk4_relative_rows(p: ShipParameters, x: Array, tau: tuple, b: Sequence[float], vc: tuple, dt: float) -> Array:
    """`rk4_relative` for every ship (rows of x (n, 6), relative velocities), tau and vc given as
    three and two arrays of n; small fleets ship by ship on floats, the same bits either way."""
    if len(x) <= SCALAR_FLEET:
        t0, t1, t2 = (np.asarray(c, dtype=float).tolist() for c in tau)
        v0, v1 = (np.asarray(c, dtype=float).tolist() for c in vc)
        bb = tuple(float(c) for c in b)
        rows = [rk4_relative(p, tuple(xi), (t0[i], t1[i], t2[i]), bb, (v0[i], v1[i]), dt)
                for i, xi in enumerate(x.tolist())]
        return np.array(rows, dtype=float).reshape(x.shape)
    return np.stack(rk4_relative(p, tuple(x.T), tau, tuple(b), vc, dt), axis=-1)


# -- wind ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Windage:
    """What the wind acts on: frontal and lateral projected areas above water (m^2), length overall
    (m) and the coefficients of the simple model C_X = -c_x cos g, C_Y = c_y sin g, C_N = c_n sin 2g."""

    A_F: float | Array
    A_L: float | Array
    L_oa: float | Array
    c_x: float | Array
    c_y: float | Array
    c_n: float | Array
    source: str


FOSSEN_SIMPLE_WIND = (0.5, 0.7, 0.08)  # c_x, c_y, c_n: Fossen (2011), Section 8.1 (simple model)
CYBERSHIP_II_HEIGHT_ABOVE_WATER = 0.10  # m, assumed mean height of hull and superstructure (not measured)

WINDAGE: dict[str, Windage] = {
    "cybership2": Windage(
        A_F=0.29 * CYBERSHIP_II_HEIGHT_ABOVE_WATER,  # beam 0.29 m times the assumed height
        A_L=1.255 * CYBERSHIP_II_HEIGHT_ABOVE_WATER,  # length 1.255 m times the assumed height
        L_oa=1.255,
        c_x=FOSSEN_SIMPLE_WIND[0], c_y=FOSSEN_SIMPLE_WIND[1], c_n=FOSSEN_SIMPLE_WIND[2],
        source="areas: Cybership II main dimensions (L 1.255 m, B 0.29 m; Skjetne et al. 2004) times an assumed "
               "0.10 m height above water; coefficients: Fossen (2011), Handbook of Marine Craft Hydrodynamics "
               "and Motion Control, Section 8.1",
    ),
}


def wind_coefficients(w: Windage, gamma: Array | float) -> tuple:
    """(C_X, C_Y, C_N) at the relative wind's angle of attack gamma (0: wind on the bow)."""
    return -w.c_x * num.cos(gamma), w.c_y * num.sin(gamma), w.c_n * num.sin(2.0 * gamma)


def wind_force(w: Windage, psi: Array | float, u: Array | float, v: Array | float, speed: Array | float,
               toward: Array | float) -> tuple:
    """Body-fixed wind force and moment (X, Y, N) on a ship with heading psi and ground velocity
    (u, v), in a wind of `speed` (m/s) blowing towards `toward` (rad, north = 0, east = pi/2):

        u_w = V_w cos(toward - psi), v_w = V_w sin(toward - psi)      (the air's velocity, body axes)
        u_rw = u - u_w, v_rw = v - v_w, gamma = -atan2(v_rw, u_rw), q = rho_a (u_rw^2 + v_rw^2) / 2
        X = q C_X A_F,  Y = q C_Y A_L,  N = q C_N A_L L_oa
    """
    u_rw = u - speed * num.cos(toward - psi)
    v_rw = v - speed * num.sin(toward - psi)
    gamma = -num.arctan2(v_rw, u_rw)
    q = 0.5 * RHO_AIR * (u_rw * u_rw + v_rw * v_rw)
    cx, cy, cn = wind_coefficients(w, gamma)
    return q * cx * w.A_F, q * cy * w.A_L, q * cn * w.A_L * w.L_oa


# -- waves ---------------------------------------------------------------------------------------------

JONSWAP_GAMMA = 3.3  # peak enhancement of the mean JONSWAP spectrum


def jonswap(omega: Array | float, height: float, period: float, gamma: float = JONSWAP_GAMMA) -> Array:
    """One-sided JONSWAP spectrum S(omega) (m^2 s/rad) of significant height Hs and peak period Tp
    (DNV-RP-C205, Section 3.5.5): S = A_g S_PM gamma^exp(-(omega - omega_p)^2 / (2 s^2 omega_p^2)),
    S_PM = 5/16 Hs^2 omega_p^4 omega^-5 exp(-5/4 (omega/omega_p)^-4), A_g = 1 - 0.287 ln gamma,
    s = 0.07 below the peak, 0.09 above. Its integral is Hs^2/16 to about 1 %."""
    w = np.asarray(omega, dtype=float)
    wp = 2.0 * math.pi / period
    s = np.where(w <= wp, 0.07, 0.09)
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        pm = 5.0 / 16.0 * height**2 * wp**4 * w**-5.0 * np.exp(-1.25 * (w / wp) ** -4.0)
        out = (1.0 - 0.287 * math.log(gamma)) * pm * gamma ** np.exp(-((w - wp) ** 2) / (2.0 * s**2 * wp**2))
    return np.where(w > 0, out, 0.0)


@dataclass(frozen=True)
class WaveFilter:
    """h(s) = K s / (s^2 + 2 lam omega0 s + omega0^2) on unit white noise (two-sided PSD 1); its
    output, the elevation zeta, has the one-sided spectrum |h(j omega)|^2 / pi."""

    omega0: float  # rad/s
    lam: float  # relative damping
    K: float

    @property
    def variance(self) -> float:
        """Var zeta = K^2 / (4 lam omega0), the integral of |h|^2/pi over omega > 0."""
        return self.K**2 / (4.0 * self.lam * self.omega0)

    def spectrum(self, omega: Array | float) -> Array:
        """The output's one-sided spectrum |h(j omega)|^2 / pi."""
        w = np.asarray(omega, dtype=float)
        return self.K**2 * w**2 / ((self.omega0**2 - w**2) ** 2 + (2.0 * self.lam * self.omega0 * w) ** 2) / math.pi


def wave_filter(height: float, period: float, gamma: float = JONSWAP_GAMMA) -> WaveFilter:
    """The filter tuned to the JONSWAP spectrum: omega0 = 2 pi / Tp (the peak), and lam, K so that the
    filter's spectrum equals the JONSWAP at the peak, S(omega0), and its variance equals the sea's,
    m0 = Hs^2/16. Then lam = m0 / (pi omega0 S(omega0)) = 1 / (5 pi A_g gamma e^-5/4) (0.102 for
    gamma = 3.3) and K = 2 lam omega0 sigma_w with sigma_w = sqrt(pi S(omega0)) (Fossen's
    K_w = 2 lambda omega0 sigma_w, in this spectrum's convention)."""
    omega0 = 2.0 * math.pi / period
    peak = float(jonswap(omega0, height, period, gamma))
    m0 = height**2 / 16.0
    lam = m0 / (math.pi * omega0 * peak)
    return WaveFilter(omega0, lam, 2.0 * lam * omega0 * math.sqrt(math.pi * peak))


@dataclass(frozen=True)
class WaveDiscrete:
    """The filter's exact discrete form over dt: state (x1, x2) with x1_dot = x2,
    x2_dot = -omega0^2 x1 - 2 lam omega0 x2 + K w; zeta = x2 and omega0 x1 its quadrature (a
    quarter period behind). x(k+1) = Phi x(k) + L n(k), n ~ N(0, I), L L^T = P - Phi P Phi^T."""

    Phi: tuple
    L: tuple
    P: tuple  # stationary covariance (diagonal): var x1, var x2

    @staticmethod
    def of(f: WaveFilter, dt: float) -> WaveDiscrete:
        a, wd = f.lam * f.omega0, f.omega0 * math.sqrt(1.0 - f.lam**2)  # lam < 1 (validated)
        e, c, s = math.exp(-a * dt), math.cos(wd * dt), math.sin(wd * dt) / wd
        A = np.array([[0.0, 1.0], [-f.omega0**2, -2.0 * a]])
        Phi = e * (c * np.eye(2) + s * (A + a * np.eye(2)))
        P = np.diag([f.variance / f.omega0**2, f.variance])
        L = np.linalg.cholesky(P - Phi @ P @ Phi.T)
        return WaveDiscrete(tuple(map(tuple, Phi.tolist())), tuple(map(tuple, L.tolist())), (P[0, 0], P[1, 1]))

    def start(self, z: Array) -> tuple[Array, Array]:
        """A draw of (x1, x2) from the stationary distribution, one per ship, from z (n, 2)."""
        return math.sqrt(self.P[0]) * z[:, 0], math.sqrt(self.P[1]) * z[:, 1]

    def step(self, x1: Array, x2: Array, z: Array) -> tuple[Array, Array]:
        """One step of every ship's filter, z (n, 2) its standard normals (`ShipNormals.draw(2)`)."""
        (p00, p01), (p10, p11) = self.Phi
        (l00, _), (l10, l11) = self.L
        return p00 * x1 + p01 * x2 + l00 * z[:, 0], p10 * x1 + p11 * x2 + l10 * z[:, 0] + l11 * z[:, 1]


@dataclass(frozen=True)
class Box:
    """The ship's equivalent box for wave loads: length and beam of the hull, the draft that gives its
    displacement, T = m / (rho_w L B)."""

    L: float | Array
    B: float | Array
    T: float | Array


BEAM = {"cybership2": 0.29}  # m, Skjetne, Smogeli & Fossen (2004)


def box_of(p: ShipParameters, beam: float) -> Box:
    return Box(p.length, beam, p.m / (RHO_WATER * p.length * beam))


SMALL_ARGUMENT = 1e-3  # below this |argument|, sin(a)/a and the x sin(kx) integral by their series


def _sinc(a: Array | float) -> Array | float:
    """sin(a)/a (libm's sine element by element, so a ship's bits do not depend on the fleet)."""
    if a.__class__ is float:
        return 1.0 - a * a / 6.0 if abs(a) < SMALL_ARGUMENT else math.sin(a) / a
    a = np.asarray(a, dtype=float)
    small = np.abs(a) < SMALL_ARGUMENT
    safe = np.where(small, 1.0, a)
    return np.where(small, 1.0 - a * a / 6.0, num.sin(safe) / safe)


def _x_sin(k: Array | float, half: Array | float) -> Array | float:
    """The integral of x sin(k x) over [-half, half]: 2 (sin(k h)/k^2 - h cos(k h)/k), k -> 0: 2 k h^3/3."""
    kh = k * half
    if kh.__class__ is float:
        if abs(kh) < SMALL_ARGUMENT:
            return 2.0 * k * half**3 / 3.0 * (1.0 - kh * kh / 10.0)
        return 2.0 * (math.sin(kh) / k**2 - half * math.cos(kh) / k)
    k, half = np.broadcast_arrays(np.asarray(k, dtype=float), np.asarray(half, dtype=float))
    small = np.abs(k * half) < SMALL_ARGUMENT
    ks = np.where(small, 1.0, k)
    full = 2.0 * (num.sin(ks * half) / ks**2 - half * num.cos(ks * half) / ks)
    return np.where(small, 2.0 * k * half**3 / 3.0 * (1.0 - (k * half) ** 2 / 10.0), full)


def _x_sin_float(k: float, half: float, kh: float, sin_kh: float) -> float:
    """`_x_sin` on floats, given kh = k half and its sine."""
    if abs(kh) < SMALL_ARGUMENT:
        return 2.0 * k * half**3 / 3.0 * (1.0 - kh * kh / 10.0)
    return 2.0 * (sin_kh / k**2 - half * math.cos(kh) / k)


def _wave_constants(box: Box, omega0: float) -> tuple:
    """What `wave_gains` takes of one hull at omega0 whatever the heading: (k, rg B, rg L, rg, L, B)."""
    k = omega0**2 / G
    E = -math.expm1(-k * box.T) / k
    rg = 2.0 * RHO_WATER * G * E
    return k, rg * box.B, rg * box.L, rg, box.L, box.B


def wave_gains(box: Box, omega0: float, beta: Array | float) -> tuple:
    """(G_X, G_Y, G_N): the Froude-Krylov force and moment on the box per metre of elevation amplitude
    at frequency omega0 (deep water, k = omega0^2 / g), for a wave travelling at angle beta from the
    bow (towards starboard positive). With the elevation at the ship's origin zeta = a cos(theta):

        X = -G_X a sin(theta),  Y = -G_Y a sin(theta),  N = G_N a cos(theta)
        G_X = 2 rho g E B sinc(k_y B/2) sin(k_x L/2),  G_Y = 2 rho g E L sinc(k_x L/2) sin(k_y B/2)
        G_N = 2 rho g E (sin(k_y B/2) I(k_x, L/2) - sin(k_x L/2) I(k_y, B/2)),  E = (1 - e^-kT)/k
    """
    k = omega0**2 / G
    kx, ky = k * num.cos(beta), k * num.sin(beta)
    E = -math.expm1(-k * box.T) / k if box.T.__class__ is float else -np.expm1(-k * box.T) / k
    rg = 2.0 * RHO_WATER * G * E
    sx, sy = num.sin(kx * box.L / 2), num.sin(ky * box.B / 2)
    gx = rg * box.B * _sinc(ky * box.B / 2) * sx
    gy = rg * box.L * _sinc(kx * box.L / 2) * sy
    gn = rg * (sy * _x_sin(kx, box.L / 2) - sx * _x_sin(ky, box.B / 2))
    return gx, gy, gn


def wave_force(box: Box, f: WaveFilter, toward: float, psi: Array | float, x1: Array, x2: Array) -> tuple:
    """Body-fixed first-order wave force and moment (X, Y, N) from the filter's state (zeta = x2, its
    quadrature omega0 x1) on a ship with heading psi, for waves travelling towards `toward` (rad)."""
    gx, gy, gn = wave_gains(box, f.omega0, toward - psi)
    quad = f.omega0 * x1
    return -gx * quad, -gy * quad, gn * x2


# -- the sea over time --------------------------------------------------------------------------------

@dataclass(frozen=True)
class SeaModels:
    """The processes of one sea (None: absent) and what the ships present to them: `windage` and
    `box` with one value per ship in each field (arrays) or one for all (floats)."""

    current: Current | None = None
    wind_speed: float = 0.0  # m/s, mean
    wind_toward: float = 0.0  # rad, where the wind blows to
    gust: GaussMarkov | None = None
    windage: Windage | None = None
    waves: WaveFilter | None = None
    wave_toward: float = 0.0  # rad, where the waves travel to
    box: Box | None = None


class Sea:
    """A sea's processes one plant step at a time: `water` and `loads` are the current at the ships
    and the wind and wave loads on them at this step (held over the step, like tau), `advance` moves
    every process to the next step. Each process draws from its own stream (`STREAMS`), the waves
    from one per ship; a process absent from `SeaModels` draws nothing."""

    def __init__(self, m: SeaModels, seed: int, ship_ids: Sequence[int], dt: float):
        self.m, self.dt, self.n = m, dt, len(ship_ids)
        self.speed_dev = self.direction_dev = self.gust = 0.0
        if m.current is not None:
            self._speed_rng, self._direction_rng = stream(seed, "current_speed"), stream(seed, "current_direction")
            self.speed_dev = float(m.current.speed_gm.start(self._speed_rng))
            self.direction_dev = float(m.current.direction_gm.start(self._direction_rng))
        if m.gust is not None:
            self._gust_rng = stream(seed, "wind_gust")
            self.gust = float(m.gust.start(self._gust_rng))
        if m.waves is not None:
            self._waves = WaveDiscrete.of(m.waves, dt)
            self._wave_normals = ShipNormals(seed, "waves", ship_ids)
            self.x1, self.x2 = self._waves.start(self._wave_normals.draw(2))
        # small fleets ship by ship on floats (numpy's per-call overhead dominates a few ships)
        self._rows = self.n <= SCALAR_FLEET
        self._flow_at: float | None = None  # the direction deviation _flow_cs was taken at
        self._windage = [_of_ship(m.windage, i) for i in range(self.n)] if m.windage is not None else []
        self._box = [_of_ship(m.box, i) for i in range(self.n)] if m.box is not None else []

    def water(self, x: Array, y: Array) -> tuple[Array, Array]:
        """Earth-fixed water velocity (V_x, V_y) at the ships' positions."""
        c = self.m.current
        if c is None:
            return np.zeros(self.n), np.zeros(self.n)
        if self._rows:  # `current_velocity` on floats, the same operations in the same order
            cb, sb = self._flow()
            mean = max(c.speed + self.speed_dev, 0.0)
            speed = [mean + c.shear * (-sb * xi + cb * yi) for xi, yi in zip(np.asarray(x, dtype=float).tolist(),
                                                                             np.asarray(y, dtype=float).tolist(),
                                                                             strict=True)]
            return np.array([v * cb for v in speed]), np.array([v * sb for v in speed])
        return current_velocity(c, self.speed_dev, self.direction_dev, x, y)

    def _flow(self) -> tuple[float, float]:
        """(cos, sin) of the current's direction now, as `current_velocity` takes them (numpy's),
        once per step."""
        if self._flow_at != self.direction_dev:
            beta = self.m.current.direction + self.direction_dev
            self._flow_cs = (float(np.cos(beta)), float(np.sin(beta)))
            self._flow_at = self.direction_dev
        return self._flow_cs

    def water_rate(self, x_dot: Array, y_dot: Array) -> tuple[Array, Array]:
        """Earth-fixed rate of the water's velocity along the ships' tracks (ground velocity x_dot,
        y_dot): the shear met by moving across the flow. The processes' own drift is not in it."""
        c = self.m.current
        if c is None or c.shear == 0.0:
            return (0.0, 0.0) if x_dot.__class__ is float else (np.zeros(self.n), np.zeros(self.n))
        cb, sb = self._flow()
        rate = c.shear * (-sb * x_dot + cb * y_dot)
        return rate * cb, rate * sb

    @property
    def wind_speed(self) -> float:
        """The mean wind plus its gust now, never below zero."""
        return max(self.m.wind_speed + self.gust, 0.0)

    def loads(self, psi: Array, u: Array, v: Array) -> tuple[Array, Array, Array]:
        """Body-fixed (X, Y, N) of wind and waves on each ship (heading psi, ground velocity u, v)."""
        if self._rows:
            return self._loads_by_ship(np.asarray(psi, dtype=float).tolist(), np.asarray(u, dtype=float).tolist(),
                                       np.asarray(v, dtype=float).tolist())
        X, Y, N = np.zeros(self.n), np.zeros(self.n), np.zeros(self.n)
        if self.m.windage is not None:
            wx, wy, wn = wind_force(self.m.windage, psi, u, v, self.wind_speed, self.m.wind_toward)
            X, Y, N = X + wx, Y + wy, N + wn
        if self.m.waves is not None and self.m.box is not None:
            fx, fy, fn = wave_force(self.m.box, self.m.waves, self.m.wave_toward, psi, self.x1, self.x2)
            X, Y, N = X + fx, Y + fy, N + fn
        return X, Y, N

    def _loads_by_ship(self, psi: list, u: list, v: list) -> tuple[Array, Array, Array]:
        """`wind_force` and `wave_force` of each ship on floats, written out with the hull's constants
        taken once (the same operations in the same order: the same bits, a fraction of the calls)."""
        rows = []
        speed, toward = self.wind_speed, self.m.wind_toward
        waves = self.m.waves is not None and bool(self._box)
        if waves:
            x1, x2 = self.x1.tolist(), self.x2.tolist()
            omega0, wave_toward = self.m.waves.omega0, self.m.wave_toward
            if not hasattr(self, "_wave_consts"):
                self._wave_consts = [_wave_constants(b, omega0) for b in self._box]
        cos, sin = math.cos, math.sin
        for i in range(self.n):
            f = (0.0, 0.0, 0.0)
            if self._windage:  # wind_force
                w = self._windage[i]
                rel = toward - psi[i]
                u_rw = u[i] - speed * cos(rel)
                v_rw = v[i] - speed * sin(rel)
                gamma = -math.atan2(v_rw, u_rw)
                q = 0.5 * RHO_AIR * (u_rw * u_rw + v_rw * v_rw)
                f = (q * (-w.c_x * cos(gamma)) * w.A_F, q * (w.c_y * sin(gamma)) * w.A_L,
                     q * (w.c_n * sin(2.0 * gamma)) * w.A_L * w.L_oa)
            if waves:  # wave_force, wave_gains
                k, rgB, rgL, rg, L, B = self._wave_consts[i]
                beta = wave_toward - psi[i]
                kx, ky = k * cos(beta), k * sin(beta)
                ax, ay = kx * L / 2, ky * B / 2
                sx, sy = sin(ax), sin(ay)
                gx = rgB * (1.0 - ay * ay / 6.0 if abs(ay) < SMALL_ARGUMENT else sy / ay) * sx
                gy = rgL * (1.0 - ax * ax / 6.0 if abs(ax) < SMALL_ARGUMENT else sx / ax) * sy
                gn = rg * (sy * _x_sin_float(kx, L / 2, ax, sx) - sx * _x_sin_float(ky, B / 2, ay, sy))
                quad = omega0 * x1[i]
                f = (f[0] + -gx * quad, f[1] + -gy * quad, f[2] + gn * x2[i])
            rows.append(f)
        out = np.array(rows, dtype=float).reshape(self.n, 3).T
        return out[0], out[1], out[2]

    def advance(self) -> None:
        """Every process from this step to the next."""
        m, dt = self.m, self.dt
        if m.current is not None:
            self.speed_dev = float(m.current.speed_gm.step(self.speed_dev, self._speed_rng, dt))
            self.direction_dev = float(m.current.direction_gm.step(self.direction_dev, self._direction_rng, dt))
        if m.gust is not None:
            self.gust = float(m.gust.step(self.gust, self._gust_rng, dt))
        if m.waves is not None:
            z = self._wave_normals.draw(2)
            if self._rows:  # `WaveDiscrete.step` on floats, ship by ship
                (p00, p01), (p10, p11) = self._waves.Phi
                (l00, _), (l10, l11) = self._waves.L
                x1, x2 = self.x1.tolist(), self.x2.tolist()
                z0, z1 = z[:, 0].tolist(), z[:, 1].tolist()
                self.x1 = np.array([p00 * a + p01 * b + l00 * c for a, b, c in zip(x1, x2, z0, strict=True)])
                self.x2 = np.array([p10 * a + p11 * b + l10 * c + l11 * d
                                    for a, b, c, d in zip(x1, x2, z0, z1, strict=True)])
            else:
                self.x1, self.x2 = self._waves.step(self.x1, self.x2, z)


def _of_ship(values: Windage | Box, i: int) -> Windage | Box:
    """Ship i's entry of a table whose numeric fields hold one value per ship or one for all."""
    def pick(v: float | Array) -> float:
        return float(np.asarray(v, dtype=float).reshape(-1)[i]) if np.ndim(v) else float(v)
    return replace(values, **{f.name: pick(getattr(values, f.name)) for f in fields(values) if f.name != "source"})


# -- sensors -------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Sensors:
    """What a vessel measures: Gaussian noise (standard deviations of position m, heading rad, u and v
    m/s, r rad/s; one for all ships or one per ship), one sample every `every` plant steps, held (or
    dead-reckoned) in between."""

    position_sigma: float | Array = 0.0
    heading_sigma: float | Array = 0.0
    velocity_sigma: float | Array = 0.0
    yaw_rate_sigma: float | Array = 0.0
    every: int = 1
    dead_reckon: bool = False

    def samples(self, step: int) -> bool:
        """A new sample is taken at this plant step."""
        return step % self.every == 0

    def noisy(self, eta: Array, nu: Array, z: Array) -> tuple[Array, Array]:
        """One sample of every ship's (eta (n, 3), nu (n, 3)) with the standard normals z (n, 6)."""
        n = len(eta)
        sd = np.stack(np.broadcast_arrays(*(np.broadcast_to(np.asarray(v, dtype=float), (n,)) for v in (
            self.position_sigma, self.position_sigma, self.heading_sigma, self.velocity_sigma, self.velocity_sigma,
            self.yaw_rate_sigma))), axis=1)
        e = eta + sd[:, :3] * z[:, :3]
        e[:, 2] = wrapped(e[:, 2])
        return e, nu + sd[:, 3:] * z[:, 3:]


def wrapped(psi: Array) -> Array:
    """Headings in [-pi, pi), as a compass gives them; one already there keeps its every bit."""
    out = (psi + math.pi) % (2.0 * math.pi) - math.pi
    return np.where((psi >= -math.pi) & (psi < math.pi), psi, out)


@dataclass
class Measured:
    """What each vessel holds: its last delivered sample (eta, nu) and the step it was taken at."""

    eta: Array
    nu: Array
    step: Array  # int, per ship


def measure(s: Sensors, held: Measured | None, step: int, eta: Array, nu: Array, normals: ShipNormals,
            dropped: Array) -> tuple[Measured, Array]:
    """Advance the measurements to plant step `step`: (what each ship holds now, which ships got a
    fresh sample). A sample (six normals of `normals`, the "sensors" stream) is drawn for every ship
    at each sample step, dropped ones included (so a dropout never shifts the noise of later
    samples), and delivered where `dropped` is false. The
    first call (held None) delivers to every ship: a vessel starts from a measurement."""
    n = len(eta)
    if held is None:
        e, v = s.noisy(eta, nu, normals.draw(6))
        return Measured(e, v, np.zeros(n, dtype=int) + step), np.ones(n, dtype=bool)
    fresh = np.zeros(n, dtype=bool)
    if s.samples(step):
        e, v = s.noisy(eta, nu, normals.draw(6))
        fresh = ~np.asarray(dropped, dtype=bool)
        held = Measured(np.where(fresh[:, None], e, held.eta), np.where(fresh[:, None], v, held.nu),
                        np.where(fresh, step, held.step))
    return held, fresh


def seen(s: Sensors, held: Measured, step: int, dt: float) -> tuple[Array, Array]:
    """What each vessel uses at plant step `step`: the held sample, or with dead reckoning its
    position carried forward at the sample's velocity, eta + (t - t_m) R(psi_m) nu_m (heading at r_m)."""
    if not s.dead_reckon:
        return held.eta, held.nu
    age = (step - held.step) * dt
    psi, (u, v, r) = held.eta[:, 2], held.nu.T
    c, sn = np.cos(psi), np.sin(psi)
    eta = held.eta + age[:, None] * np.stack([c * u - sn * v, sn * u + c * v, r], axis=1)
    eta[:, 2] = wrapped(eta[:, 2])
    return eta, held.nu
