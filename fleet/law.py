"""The guided formation law of Breivik, Hovstein & Fossen (2008), per vessel, as pure numerics.

Control (12)-(14) with the adaptive disturbance estimate, guidance (16)-(35) with collaborator and
mediator, synchronization (47)-(52) with the virtual leader (5). All functions take arrays whose
leading axis is the vessel, so one vessel (n = 1) and a whole fleet (n = 100) run the same code;
component-wise arithmetic keeps every vessel's bits independent of the batch it is in.

A vessel controller is `Controller` (constants) plus `ControllerState` (b_hat, varpi_c, varpi_1):
`controller_step` takes one sampled ship state and returns tau, telemetry and the next state.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from fleet.paths import Path, path_angle
from plant.model import (
    ShipParameters,
    body_from_earth,
    coriolis_times,
    damping_times,
    earth_from_body,
    mass_times,
    mat3_vec,
)

Array = np.ndarray


@dataclass(frozen=True)
class Gains:
    k_psi: float
    K_nu: Array  # 3x3 symmetric positive definite
    Gamma: Array  # 3x3 symmetric positive definite (adaptation gain)
    gamma: float  # collaborator along-track gain (30)
    delta_e: float  # lookahead distance Delta_e~ (31)
    delta_omega: float  # Delta_omega~ (50)
    sigma: float  # (51), in (0, 1]


@dataclass(frozen=True)
class Controller:
    """Everything a vessel knows: the path, the leader's speed, its slot(s), gains and ship model."""

    path: Path
    leader_speed: float  # U_1
    slot: Array  # eps_f, shape (n, 2): [along-track, cross-track]
    gains: Gains
    model: ShipParameters
    dt: float
    varpi_1_0: float = 0.0
    _Gamma_inv: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "slot", np.atleast_2d(np.asarray(self.slot, dtype=float)))
        object.__setattr__(self, "_Gamma_inv", np.linalg.inv(self.gains.Gamma))


class ControllerState(NamedTuple):
    b_hat: Array  # (n, 3) disturbance estimate, earth-fixed
    varpi_c: Array  # (n,) collaborator path parameter
    varpi_1: Array  # (n,) the vessel's own copy of the virtual leader's path parameter


class LawOutput(NamedTuple):
    """tau, the derivatives of the controller's own states, and telemetry (one row per vessel)."""

    tau: Array
    b_hat_dot: Array
    varpi_c_dot: Array
    varpi_1_dot: Array
    s_tilde: Array
    e_tilde: Array
    omega_tilde: Array
    z_psi: Array
    z_nu: Array
    chi_d: Array
    U_dm: Array
    psi_d: Array
    V_g: Array  # the part of (7) a vessel can evaluate: (z_psi^2 + z_nu^T M z_nu)/2
    alpha: Array
    alpha_dot: Array


def ssa(angle: Array) -> Array:
    """Smallest signed angle, wrapped to [-pi, pi)."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def leader_rate(ctl: Controller, varpi_1: Array) -> Array:
    """(5): varpi_1_dot = U_1 / |p'(varpi_1)|."""
    return ctl.leader_speed / path_angle(ctl.path.jet(varpi_1)).speed


def leader_step(ctl: Controller, varpi_1: Array) -> Array:
    """One RK4 step of the leader ODE (5); autonomous, so any vessel reproduces it from the clock."""
    h = ctl.dt
    k1 = leader_rate(ctl, varpi_1)
    k2 = leader_rate(ctl, varpi_1 + 0.5 * h * k1)
    k3 = leader_rate(ctl, varpi_1 + 0.5 * h * k2)
    k4 = leader_rate(ctl, varpi_1 + h * k3)
    return varpi_1 + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def leader_at_step(ctl: Controller, step: int, n: int = 1) -> Array:
    """varpi_1 at a plant step, rebuilt from the clock by the same RK4 steps every vessel takes."""
    w = np.full(n, ctl.varpi_1_0)
    for _ in range(step):
        w = leader_step(ctl, w)
    return w


def along_cross(path: Path, varpi: Array, p: Array) -> tuple[Array, Array]:
    """eps = R_C^T (p - p_p(varpi)) = [s, e] (18) for each row."""
    jet = path.jet(varpi)
    chi = np.arctan2(jet.d1[..., 1], jet.d1[..., 0])
    c, s = np.cos(chi), np.sin(chi)
    dx, dy = p[..., 0] - jet.p[..., 0], p[..., 1] - jet.p[..., 1]
    return c * dx + s * dy, -s * dx + c * dy


def project_collaborator(path: Path, p: Array, slot: Array, near: Array, span: float = 60.0,
                         grid: float = 0.05) -> Array:
    """varpi_c with s~(varpi_c) = 0: the collaborator abeam of the mediator (GUIDED-LAW.md 4).

    Scans [near - span, near + span] for sign changes of s~, refines each by bisection and keeps the
    root with the smallest |e~| (ties: closest to `near`). Falls back to the nearest path point.
    """
    p, slot = np.atleast_2d(p), np.atleast_2d(slot)
    out = np.empty(len(p))
    for i in range(len(p)):
        w = np.arange(near[i] - span, near[i] + span + grid, grid)
        pi = np.broadcast_to(p[i], (len(w), 2))
        s, e = along_cross(path, w, pi)
        st = s - slot[i, 0]
        idx = np.nonzero(np.sign(st[:-1]) * np.sign(st[1:]) <= 0)[0]
        if len(idx) == 0:
            out[i] = w[np.argmin(np.hypot(s, e))]
            continue
        lo, hi = w[idx].copy(), w[idx + 1].copy()
        flo = st[idx]
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            fm = along_cross(path, mid, np.broadcast_to(p[i], (len(mid), 2)))[0] - slot[i, 0]
            left = np.sign(fm) == np.sign(flo)
            lo, flo = np.where(left, mid, lo), np.where(left, fm, flo)
            hi = np.where(left, hi, mid)
        roots = 0.5 * (lo + hi)
        e_t = np.abs(along_cross(path, roots, np.broadcast_to(p[i], (len(roots), 2)))[1] - slot[i, 1])
        order = np.lexsort((np.abs(roots - near[i]), np.round(e_t, 9)))
        out[i] = roots[order[0]]
    return out


def initial_state(ctl: Controller, eta: Array, step: int = 0) -> ControllerState:
    """A vessel (re)starting at `step`: leader rebuilt from the clock, collaborator by projection
    (s~ = 0, never naively at the leader), disturbance estimate from zero."""
    eta = np.atleast_2d(eta)
    n = len(eta)
    varpi_1 = leader_at_step(ctl, step, n)
    varpi_c = project_collaborator(ctl.path, eta[:, :2], ctl.slot, varpi_1)
    return ControllerState(np.zeros((n, 3)), varpi_c, varpi_1)


def guided_law(ctl: Controller, state: ControllerState, eta: Array, nu: Array) -> LawOutput:
    """Evaluate control, guidance and synchronization at one state (GUIDED-LAW.md section 3)."""
    g = ctl.gains
    b_hat, varpi_c, varpi_1 = state
    x, y, psi = eta[..., 0], eta[..., 1], eta[..., 2]
    u, v, r = nu[..., 0], nu[..., 1], nu[..., 2]
    s_f, e_f = ctl.slot[..., 0], ctl.slot[..., 1]
    U_1, sigma, gamma, De, Dw = ctl.leader_speed, g.sigma, g.gamma, g.delta_e, g.delta_omega

    # Leader (5) and desired heading psi_d = chi(varpi_1).
    lead = path_angle(ctl.path.jet(varpi_1))
    a_1 = U_1 / lead.speed  # varpi_1_dot
    varpi_1_ddot = -U_1 * lead.speed1 / (lead.speed * lead.speed) * a_1
    psi_d = lead.chi
    psi_d_dot = lead.chi1 * a_1
    psi_d_ddot = lead.chi2 * a_1 * a_1 + lead.chi1 * varpi_1_ddot

    # Synchronization (48), (50)-(52).
    omega_tilde = varpi_c - varpi_1
    root_w = np.sqrt(omega_tilde * omega_tilde + Dw * Dw)
    sat = omega_tilde / root_w
    g_sync = 1.0 - sigma * sat
    jet_c = ctl.path.jet(varpi_c)
    col = path_angle(jet_c)
    n_c = col.speed
    U_dm = n_c * a_1 * g_sync  # (52)

    # Guidance (17)-(35): collaborator frame, along-/cross-track errors, mediator's desired velocity.
    cc, sc = np.cos(col.chi), np.sin(col.chi)
    dx, dy = x - jet_c.p[..., 0], y - jet_c.p[..., 1]
    s_along, e_cross = cc * dx + sc * dy, -sc * dx + cc * dy  # (18)
    s_tilde, e_tilde = s_along - s_f, e_cross - e_f  # (17)
    chi_r = np.arctan(-e_tilde / De)  # (31)
    cr, sr = np.cos(chi_r), np.sin(chi_r)
    U_c = U_dm * cr + gamma * s_tilde  # (30)
    varpi_c_dot = U_c / n_c  # (33)
    chi_c_dot = col.chi1 * varpi_c_dot
    chi_d = col.chi + chi_r  # (34)
    cd, sd = np.cos(chi_d), np.sin(chi_d)
    # R_C S_C eps_f with S_C = chi_c_dot J, J eps_f = [-e_f, s_f].
    Jx, Jy = cc * -e_f - sc * s_f, sc * -e_f + cc * s_f  # R_C J eps_f
    aIx = U_dm * cd + chi_c_dot * Jx  # (35)
    aIy = U_dm * sd + chi_c_dot * Jy
    cp, sp = np.cos(psi), np.sin(psi)
    alpha_u, alpha_v = cp * aIx + sp * aIy, -sp * aIx + cp * aIy  # (42)

    # Heading loop (8), (12).
    z_psi = ssa(psi - psi_d)
    alpha_r = psi_d_dot - g.k_psi * z_psi
    alpha = np.stack([alpha_u, alpha_v, alpha_r], axis=-1)
    z_nu = nu - alpha  # (9)

    # Exact alpha_dot along (R(psi) nu, varpi_c_dot, varpi_1_dot).
    px_dot, py_dot = cp * u - sp * v, sp * u + cp * v
    s_dot = chi_c_dot * e_cross + cc * px_dot + sc * py_dot - U_c
    e_dot = -chi_c_dot * s_along - sc * px_dot + cc * py_dot
    omega_tilde_dot = varpi_c_dot - a_1
    sat_dot = Dw * Dw / (root_w * root_w * root_w) * omega_tilde_dot
    n_c_dot = col.speed1 * varpi_c_dot
    U_dm_dot = n_c_dot * a_1 * g_sync + n_c * varpi_1_ddot * g_sync - n_c * a_1 * sigma * sat_dot
    chi_r_dot = -De / (De * De + e_tilde * e_tilde) * e_dot
    U_c_dot = U_dm_dot * cr - U_dm * sr * chi_r_dot + gamma * s_dot
    varpi_c_ddot = (U_c_dot - n_c_dot * varpi_c_dot) / n_c
    chi_c_ddot = col.chi2 * varpi_c_dot * varpi_c_dot + col.chi1 * varpi_c_ddot
    chi_d_dot = chi_c_dot + chi_r_dot
    ccd2 = chi_c_dot * chi_c_dot
    aIx_dot = U_dm_dot * cd - U_dm * chi_d_dot * sd + chi_c_ddot * Jx - ccd2 * (cc * s_f - sc * e_f)
    aIy_dot = U_dm_dot * sd + U_dm * chi_d_dot * cd + chi_c_ddot * Jy - ccd2 * (sc * s_f + cc * e_f)
    alpha_u_dot = cp * aIx_dot + sp * aIy_dot + r * alpha_v
    alpha_v_dot = -sp * aIx_dot + cp * aIy_dot - r * alpha_u
    alpha_r_dot = psi_d_ddot - g.k_psi * (r - psi_d_dot)
    alpha_dot = np.stack([alpha_u_dot, alpha_v_dot, alpha_r_dot], axis=-1)

    # Control law (13) with b_hat (paper's b~ is a typo) and adaptation (14): b_hat_dot = +Gamma R z_nu.
    m = ctl.model
    heading_term = np.zeros_like(nu)
    heading_term[..., 2] = z_psi
    tau = (
        mass_times(m, alpha_dot)
        + coriolis_times(m, nu, alpha)
        + damping_times(m, nu, alpha)
        - body_from_earth(psi, b_hat)
        - heading_term
        - mat3_vec(g.K_nu, z_nu)
    )
    b_hat_dot = mat3_vec(g.Gamma, earth_from_body(psi, z_nu))
    Mz = mass_times(m, z_nu)
    V_g = 0.5 * (z_psi * z_psi + z_nu[..., 0] * Mz[..., 0] + z_nu[..., 1] * Mz[..., 1] + z_nu[..., 2] * Mz[..., 2])
    return LawOutput(tau, b_hat_dot, varpi_c_dot, a_1, s_tilde, e_tilde, omega_tilde, z_psi, z_nu, chi_d,
                     U_dm, psi_d, V_g, alpha, alpha_dot)


def lyapunov_g(ctl: Controller, out: LawOutput, b_hat: Array, b: Array) -> Array:
    """The full CLF (7), V_g = (z_psi^2 + z_nu^T M z_nu + b~^T Gamma^-1 b~)/2, given the true b."""
    bt = b_hat - b
    Gb = mat3_vec(ctl._Gamma_inv, bt)
    return out.V_g + 0.5 * (bt[..., 0] * Gb[..., 0] + bt[..., 1] * Gb[..., 1] + bt[..., 2] * Gb[..., 2])


def controller_step(ctl: Controller, state: ControllerState, eta: Array, nu: Array
                    ) -> tuple[Array, LawOutput, ControllerState]:
    """One sampled step: tau to hold over [t_k, t_k + dt], telemetry, and the state at t_k + dt.

    b_hat and varpi_c advance by forward Euler on the sample; varpi_1 by RK4 of (5), which needs no
    measurement, so it equals the leader rebuilt from the clock after a restart.
    """
    out = guided_law(ctl, state, eta, nu)
    dt = ctl.dt
    nxt = ControllerState(state.b_hat + dt * out.b_hat_dot, state.varpi_c + dt * out.varpi_c_dot,
                          leader_step(ctl, state.varpi_1))
    return out.tau, out, nxt
