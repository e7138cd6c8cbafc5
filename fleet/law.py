"""The guided formation law of Breivik, Hovstein & Fossen (2008), per vessel, as pure numerics.

Control eq. (12)-(14) with the adaptive disturbance estimate, guidance eq. (16)-(35) with
collaborator and mediator, synchronization eq. (47)-(52) with the virtual leader eq. (5); every
equation is on docs/guided-law.md. Written once, on components: a single vessel evaluates it on
Python floats, a sweep or a big fleet on numpy arrays (one row per vessel); every vessel's row
depends on that vessel's inputs alone.

A vessel controller is `Controller` (constants) plus `ControllerState` (b_hat, varpi_c, varpi_1):
`controller_step` takes one sampled ship state and returns tau, telemetry and the next state.
Vectors are tuples of components: eta = (x, y, psi), nu = (u, v, r), tau = (X, Y, N).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from fleet import num
from fleet.model import (
    ShipParameters,
    body_from_earth,
    coriolis_times,
    damping_times,
    earth_from_body,
    mass_times,
    mat3_vec,
)
from fleet.paths import Path, path_angle, path_speed

if TYPE_CHECKING:
    import numpy.typing as npt

Array = np.ndarray
Vec = tuple  # three components, each a float or an array


def _rows(a: npt.ArrayLike) -> tuple:
    return tuple(tuple(float(x) for x in row) for row in np.asarray(a, dtype=float))


@dataclass(frozen=True)
class Gains:
    k_psi: float
    K_nu: tuple  # 3x3 symmetric positive definite
    Gamma: tuple  # 3x3 symmetric positive definite (adaptation gain)
    gamma: float  # collaborator along-track gain, eq. (30)
    delta_e: float  # lookahead distance Delta_e~, eq. (31)
    delta_omega: float  # Delta_omega~, eq. (50)
    sigma: float  # eq. (51), in (0, 1]

    def __post_init__(self) -> None:
        object.__setattr__(self, "K_nu", _rows(self.K_nu))
        object.__setattr__(self, "Gamma", _rows(self.Gamma))


@dataclass(frozen=True)
class Controller:
    """Everything a vessel knows: the path, the leader's speed, its slot, gains and ship model.

    slot is eps_f = (along-track, cross-track): a pair of floats for one vessel, or an (n, 2) array
    for n vessels evaluated together."""

    path: Path
    leader_speed: float  # U_1
    slot: object
    gains: Gains
    model: ShipParameters
    dt: float
    varpi_1_0: float = 0.0
    catch_up: bool = False  # strategic path following: a member behind catches up at U_1, not at U
    anti_windup: bool = False  # conditional integration of b_hat: no update over a saturated step
    s_f: object = field(init=False, repr=False)
    e_f: object = field(init=False, repr=False)

    def __post_init__(self) -> None:
        a = np.asarray(self.slot, dtype=float)
        if a.ndim == 1:
            object.__setattr__(self, "s_f", float(a[0]))
            object.__setattr__(self, "e_f", float(a[1]))
        else:
            object.__setattr__(self, "s_f", a[:, 0].copy())
            object.__setattr__(self, "e_f", a[:, 1].copy())

    @property
    def scalar(self) -> bool:
        return self.s_f.__class__ is float


class ControllerState(NamedTuple):
    b_hat: Vec  # disturbance estimate, earth-fixed (3 components)
    varpi_c: object  # collaborator path parameter
    varpi_1: object  # the vessel's own copy of the virtual leader's path parameter


class LawOutput(NamedTuple):
    """tau, the derivatives of the controller's own states, and telemetry."""

    tau: Vec
    b_hat_dot: Vec
    varpi_c_dot: object
    varpi_1_dot: object
    s_tilde: object
    e_tilde: object
    omega_tilde: object
    z_psi: object
    z_nu: Vec
    chi_d: object
    U_dm: object
    psi_d: object
    V_g: object  # the part of eq. (7) a vessel can evaluate: (z_psi^2 + z_nu^T M z_nu)/2
    alpha: Vec
    alpha_dot: Vec


def split(a: Array) -> tuple:
    """Rows of an (n, k) array as k component arrays."""
    a = np.asarray(a, dtype=float)
    return tuple(a[:, i] for i in range(a.shape[1]))


def ssa(angle: num.Num) -> num.Num:
    """Smallest signed angle, wrapped to [-pi, pi)."""
    return num.wrap_pi(angle)


def leader_rate(ctl: Controller, varpi_1: num.Num) -> num.Num:
    """eq. (5): varpi_1_dot = U_1 / |p'(varpi_1)|."""
    return ctl.leader_speed / path_speed(ctl.path.jet(varpi_1))


def leader_step(ctl: Controller, varpi_1: num.Num) -> num.Num:
    """One RK4 step of the leader ODE, eq. (5); autonomous, so any vessel reproduces it from the clock."""
    h = ctl.dt
    k1 = leader_rate(ctl, varpi_1)
    k2 = leader_rate(ctl, varpi_1 + 0.5 * h * k1)
    k3 = leader_rate(ctl, varpi_1 + 0.5 * h * k2)
    k4 = leader_rate(ctl, varpi_1 + h * k3)
    return varpi_1 + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def leader_at_step(ctl: Controller, step: int) -> num.Num:
    """varpi_1 at a plant step, rebuilt from the clock by the same RK4 steps every vessel takes."""
    w = float(ctl.varpi_1_0) if ctl.scalar else np.full(len(ctl.s_f), float(ctl.varpi_1_0))
    for _ in range(step):
        w = leader_step(ctl, w)
    return w


def along_cross(path: Path, varpi: Array, px: num.Num, py: num.Num) -> tuple[Array, Array]:
    """eps = R_C^T (p - p_p(varpi)) = [s, e], eq. (18), at each path parameter."""
    j = path.jet(varpi)
    chi = np.arctan2(j.y1, j.x1)
    c, s = np.cos(chi), np.sin(chi)
    dx, dy = px - j.x, py - j.y
    return c * dx + s * dy, -s * dx + c * dy


def _project_one(path: Path, px: float, py: float, s_f: float, e_f: float, near: float, span: float,
                 grid: float) -> float:
    w = np.arange(near - span, near + span + grid, grid)
    s, e = along_cross(path, w, px, py)
    st = s - s_f
    idx = np.nonzero(np.sign(st[:-1]) * np.sign(st[1:]) <= 0)[0]
    if len(idx) == 0:  # no abeam point in range: the one closest to abeam
        return float(w[np.argmin(np.abs(st))])
    lo, hi, flo = w[idx].copy(), w[idx + 1].copy(), st[idx]
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        fm = along_cross(path, mid, px, py)[0] - s_f
        left = np.sign(fm) == np.sign(flo)
        lo, flo, hi = np.where(left, mid, lo), np.where(left, fm, flo), np.where(left, hi, mid)
    roots = 0.5 * (lo + hi)
    e_t = np.abs(along_cross(path, roots, px, py)[1] - e_f)
    order = np.lexsort((np.abs(roots - near), np.round(e_t, 9)))
    return float(roots[order[0]])


def project_collaborator(ctl: Controller, px: num.Num, py: num.Num, near: num.Num, span: float = 60.0,
                         grid: float = 0.05) -> num.Num:
    """varpi_c with s~(varpi_c) = 0: the collaborator abeam of the mediator (docs/guided-law.md section 6).

    Scans [near - span, near + span] for sign changes of s~, refines each by bisection and keeps the
    root with the smallest |e~| (ties: closest to `near`). Falls back to the smallest |s~| in range.
    """
    if ctl.scalar:
        return _project_one(ctl.path, px, py, ctl.s_f, ctl.e_f, near, span, grid)
    return np.array([_project_one(ctl.path, float(a), float(b), float(c), float(d), float(w), span, grid)
                     for a, b, c, d, w in zip(px, py, ctl.s_f, ctl.e_f, near, strict=True)])


def initial_state(ctl: Controller, eta: Vec, step: int = 0) -> ControllerState:
    """A vessel (re)starting at `step`: leader rebuilt from the clock, collaborator by projection
    (s~ = 0, never naively at the leader), disturbance estimate from zero."""
    varpi_1 = leader_at_step(ctl, step)
    varpi_c = project_collaborator(ctl, eta[0], eta[1], varpi_1)
    z = num.zeros_like(varpi_1)
    return ControllerState((z, z, z), varpi_c, varpi_1)


def _plus_nonzero(a: num.Num, test: num.Num, b: num.Num) -> num.Num:
    """a + b where `test` is not zero, a itself (sign of zero included) where it is."""
    if test.__class__ is float:
        return a if test == 0.0 else a + b
    return np.where(np.asarray(test) == 0.0, a, a + b)


def catch_up_ratio(ctl: Controller, omega_tilde: num.Num, U: num.Num, U_dot: num.Num
                   ) -> tuple[num.Num, num.Num | None]:
    """rho = U_ref / U and its time derivative: a member behind (omega~ < 0) catches up at the nominal
    speed, U_dm = |p'(varpi_c)|/|p'(varpi_1)| (U - sigma U_ref sat(omega~)) with U_ref = U_1, one
    level with or ahead of the leader at U (then rho = 1 exactly and (52) is unchanged)."""
    U_1 = ctl.leader_speed
    if omega_tilde.__class__ is float:
        if omega_tilde < 0.0 and (U != U_1 or U_dot != 0.0):
            return U_1 / U, -U_1 * U_dot / (U * U)
        return 1.0, None
    behind = (np.asarray(omega_tilde) < 0.0) & ((np.asarray(U) != U_1) | (np.asarray(U_dot) != 0.0))
    rho = np.where(behind, U_1 / U, 1.0)
    return rho, np.where(behind, -U_1 * U_dot / (U * U), 0.0)


class Guide(NamedTuple):
    """Guidance and synchronization at one state (everything before the heading and control loops):
    the mediator's desired velocity alpha_v^I of eq. (35) and its exact time derivative."""

    psi_d: object  # path-tangential angle at the leader
    psi_d_dot: object
    psi_d_ddot: object
    a_1: object  # varpi_1_dot
    omega_tilde: object
    s_tilde: object
    e_tilde: object
    chi_d: object  # eq. (34)
    U_dm: object
    varpi_c_dot: object
    aI: tuple  # alpha_v^I, earth-fixed (north, east)
    aI_dot: tuple
    cp: object  # cos psi, sin psi
    sp: object


def guidance(ctl: Controller, state: ControllerState, eta: Vec, nu: Vec, U: num.Num | None = None,
             U_dot: num.Num | None = None) -> Guide:
    """Leader, synchronization and guidance at one state (docs/guided-law.md section 3), common to the
    fully actuated and the underactuated laws.

    U, U_dot: the virtual leader's speed along the path and its rate, from a leader on the network
    (strategic path following); None is the paper's leader, U = U_1 for ever."""
    g = ctl.gains
    _, varpi_c, varpi_1 = state
    x, y, psi = eta
    u, v, r = nu
    s_f, e_f = ctl.s_f, ctl.e_f
    U_1, sigma, gamma, De, Dw = ctl.leader_speed, g.sigma, g.gamma, g.delta_e, g.delta_omega

    # Leader eq. (5) and desired heading psi_d = chi(varpi_1). With a leader on the network the speed U
    # varies: varpi_1_dot = U/|p'|, varpi_1_ddot = U_dot/|p'| - U |p'|' / |p'|^2 varpi_1_dot; the U_dot
    # term is only added where it is not zero, so U = U_1, U_dot = 0 gives today's numbers bit for bit.
    U = U_1 if U is None else U
    lead = path_angle(ctl.path.jet(varpi_1))
    a_1 = U / lead.speed  # varpi_1_dot
    varpi_1_ddot = -U * lead.speed1 / (lead.speed * lead.speed) * a_1
    if U_dot is not None:
        varpi_1_ddot = _plus_nonzero(varpi_1_ddot, U_dot, U_dot / lead.speed)
    psi_d = lead.chi
    psi_d_dot = lead.chi1 * a_1
    psi_d_ddot = lead.chi2 * a_1 * a_1 + lead.chi1 * varpi_1_ddot

    # Synchronization eq. (48), eq. (50), eq. (51) (k_w = sigma varpi_1_dot, inside g_sync), eq. (52).
    omega_tilde = varpi_c - varpi_1
    root_w = num.sqrt(omega_tilde * omega_tilde + Dw * Dw)
    sat = omega_tilde / root_w
    if ctl.catch_up and U_dot is not None:
        rho, rho_dot = catch_up_ratio(ctl, omega_tilde, U, U_dot)
    else:
        rho, rho_dot = 1.0, None  # rho_dot None: no rho_dot term at all (not even a zero)
    g_sync = 1.0 - sigma * (rho * sat)  # rho = 1: (52) as printed, bit for bit
    jet_c = ctl.path.jet(varpi_c)
    col = path_angle(jet_c)
    n_c = col.speed
    U_dm = n_c * a_1 * g_sync  # eq. (52)

    # Guidance eq. (17)-(35): collaborator frame, along-/cross-track errors, mediator's desired velocity.
    cc, sc = num.cos(col.chi), num.sin(col.chi)
    dx, dy = x - jet_c.x, y - jet_c.y
    s_along, e_cross = cc * dx + sc * dy, -sc * dx + cc * dy  # eq. (18)
    s_tilde, e_tilde = s_along - s_f, e_cross - e_f  # eq. (17)
    chi_r = num.arctan(-e_tilde / De)  # eq. (31)
    cr, sr = num.cos(chi_r), num.sin(chi_r)
    U_c = U_dm * cr + gamma * s_tilde  # eq. (30)
    varpi_c_dot = U_c / n_c  # eq. (33)
    chi_c_dot = col.chi1 * varpi_c_dot
    chi_d = col.chi + chi_r  # eq. (34)
    cd, sd = num.cos(chi_d), num.sin(chi_d)
    Jx, Jy = -cc * e_f - sc * s_f, -sc * e_f + cc * s_f  # R_C J eps_f, J eps_f = [-e_f, s_f]
    aIx = U_dm * cd + chi_c_dot * Jx  # eq. (35): U_dm [cos chi_d, sin chi_d] + R_C S_C eps_f
    aIy = U_dm * sd + chi_c_dot * Jy
    cp, sp = num.cos(psi), num.sin(psi)

    # Exact alpha_v^I_dot along (R(psi) nu, varpi_c_dot, varpi_1_dot).
    px_dot, py_dot = cp * u - sp * v, sp * u + cp * v
    s_dot = chi_c_dot * e_cross + cc * px_dot + sc * py_dot - U_c
    e_dot = -chi_c_dot * s_along - sc * px_dot + cc * py_dot
    omega_tilde_dot = varpi_c_dot - a_1
    sat_dot = Dw * Dw / (root_w * root_w * root_w) * omega_tilde_dot
    n_c_dot = col.speed1 * varpi_c_dot
    g_sync_dot_term = rho * sat_dot if rho_dot is None else rho * sat_dot + rho_dot * sat
    U_dm_dot = n_c_dot * a_1 * g_sync + n_c * varpi_1_ddot * g_sync - n_c * a_1 * sigma * g_sync_dot_term
    chi_r_dot = -De / (De * De + e_tilde * e_tilde) * e_dot
    U_c_dot = U_dm_dot * cr - U_dm * sr * chi_r_dot + gamma * s_dot
    varpi_c_ddot = (U_c_dot - n_c_dot * varpi_c_dot) / n_c
    chi_c_ddot = col.chi2 * varpi_c_dot * varpi_c_dot + col.chi1 * varpi_c_ddot
    chi_d_dot = chi_c_dot + chi_r_dot
    ccd2 = chi_c_dot * chi_c_dot  # R_C J J eps_f = -R_C eps_f
    aIx_dot = U_dm_dot * cd - U_dm * chi_d_dot * sd + chi_c_ddot * Jx - ccd2 * (cc * s_f - sc * e_f)
    aIy_dot = U_dm_dot * sd + U_dm * chi_d_dot * cd + chi_c_ddot * Jy - ccd2 * (sc * s_f + cc * e_f)
    return Guide(psi_d, psi_d_dot, psi_d_ddot, a_1, omega_tilde, s_tilde, e_tilde, chi_d, U_dm, varpi_c_dot,
                 (aIx, aIy), (aIx_dot, aIy_dot), cp, sp)


def guided_law(ctl: Controller, state: ControllerState, eta: Vec, nu: Vec, U: num.Num | None = None,
               U_dot: num.Num | None = None) -> LawOutput:
    """Evaluate control, guidance and synchronization at one state (docs/guided-law.md section 4).

    U, U_dot: the virtual leader's speed along the path and its rate, from a leader on the network
    (strategic path following); None is the paper's leader, U = U_1 for ever."""
    g = ctl.gains
    b_hat = state.b_hat
    psi = eta[2]
    u, v, r = nu
    gd = guidance(ctl, state, eta, nu, U, U_dot)
    cp, sp = gd.cp, gd.sp
    (aIx, aIy), (aIx_dot, aIy_dot) = gd.aI, gd.aI_dot
    psi_d, psi_d_dot, psi_d_ddot = gd.psi_d, gd.psi_d_dot, gd.psi_d_ddot
    alpha_u, alpha_v = cp * aIx + sp * aIy, -sp * aIx + cp * aIy  # eq. (42)

    # Heading loop eq. (8), eq. (12).
    z_psi = ssa(psi - psi_d)
    alpha_r = psi_d_dot - g.k_psi * z_psi
    z_nu = (u - alpha_u, v - alpha_v, r - alpha_r)  # eq. (9)

    # Exact alpha_dot along (R(psi) nu, varpi_c_dot, varpi_1_dot).
    alpha_u_dot = cp * aIx_dot + sp * aIy_dot + r * alpha_v
    alpha_v_dot = -sp * aIx_dot + cp * aIy_dot - r * alpha_u
    alpha_r_dot = psi_d_ddot - g.k_psi * (r - psi_d_dot)

    # Control law eq. (13) with b_hat (the paper's b~ is a typo) and adaptation eq. (14): b_hat_dot = +Gamma R z_nu.
    m = ctl.model
    alpha = (alpha_u, alpha_v, alpha_r)
    Ma = mass_times(m, alpha_u_dot, alpha_v_dot, alpha_r_dot)
    Ca = coriolis_times(m, u, v, r, *alpha)
    Da = damping_times(m, u, v, r, *alpha)
    Rb = body_from_earth(cp, sp, *b_hat)
    Kz = mat3_vec(g.K_nu, *z_nu)
    tau = (Ma[0] + Ca[0] + Da[0] - Rb[0] - Kz[0],
           Ma[1] + Ca[1] + Da[1] - Rb[1] - Kz[1],
           Ma[2] + Ca[2] + Da[2] - Rb[2] - z_psi - Kz[2])
    b_hat_dot = mat3_vec(g.Gamma, *earth_from_body(cp, sp, *z_nu))
    Mz = mass_times(m, *z_nu)
    V_g = 0.5 * (z_psi * z_psi + z_nu[0] * Mz[0] + z_nu[1] * Mz[1] + z_nu[2] * Mz[2])
    return LawOutput(tau, b_hat_dot, gd.varpi_c_dot, gd.a_1, gd.s_tilde, gd.e_tilde, gd.omega_tilde, z_psi, z_nu,
                     gd.chi_d, gd.U_dm, psi_d, V_g, alpha, (alpha_u_dot, alpha_v_dot, alpha_r_dot))


def controller_step(ctl: Controller, state: ControllerState, eta: Vec, nu: Vec, U: num.Num | None = None,
                    U_dot: num.Num | None = None, varpi_1_next: num.Num | None = None
                    ) -> tuple[Vec, LawOutput, ControllerState]:
    """One sampled step: tau to hold over [t_k, t_k + dt], telemetry, and the state at t_k + dt.

    b_hat and varpi_c advance by forward Euler on the sample; varpi_1 by RK4 of eq. (5), which needs no
    measurement, so it equals the leader rebuilt from the clock after a restart. With a leader on
    the network (U, U_dot given) the caller says where varpi_1 goes (`varpi_1_next`: the vessel's
    own dead-reckoned copy, replaced by the leader's next message when it comes).
    """
    out = guided_law(ctl, state, eta, nu, U, U_dot)
    dt = ctl.dt
    b, bd = state.b_hat, out.b_hat_dot
    w1 = leader_step(ctl, state.varpi_1) if varpi_1_next is None else varpi_1_next
    nxt = ControllerState((b[0] + dt * bd[0], b[1] + dt * bd[1], b[2] + dt * bd[2]),
                          state.varpi_c + dt * out.varpi_c_dot, w1)
    return out.tau, out, nxt


def hold_adaptation(ctl: Controller, state: ControllerState, b_before: Vec, saturated: object) -> ControllerState:
    """Conditional integration of b_hat (anti-windup): the update of the step [t_k, t_k+1] is undone
    when the plant clipped tau on any axis over that step (`saturated`, known once state(k+1)
    arrives, before step k+1 is evaluated). Saturation, not a late or lost command, is the criterion.
    `saturated` is three flags for one vessel or an (n, 3) array for n rows."""
    if not ctl.anti_windup:
        return state
    sat = np.asarray(saturated, dtype=bool)
    if sat.ndim == 1:
        return state._replace(b_hat=tuple(b_before)) if sat.any() else state
    held = sat.any(axis=1)
    if not held.any():
        return state
    return state._replace(b_hat=tuple(np.where(held, bb, b) for bb, b in zip(b_before, state.b_hat, strict=True)))
