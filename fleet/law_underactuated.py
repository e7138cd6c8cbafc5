"""The guided formation law for a ship with no sway force (docs/underactuated.md), as pure numerics.

Leader eq. (5), guidance eq. (17)-(35) and synchronization eq. (48)-(52) are the fully actuated
law's (`fleet.law.guidance`), unchanged. What follows alpha_v^I is new: the heading is dedicated to the
orientation of the velocity (the paper's Section 3). The heading command is the paper's eq. (59),
psi_cmd = chi_d ("course"), the redesign psi_cmd = chi_d - beta with the measured sideslip beta
("course_minus_sideslip", the default), or chi_d - beta_hat with an adaptive sideslip estimate
("alos"); a second-order filter makes it a smooth heading reference psi_f; the surge and yaw rows of
the control law eq. (13) track U_d cos(psi - chi_d) and psi_f; sway, which has no actuator, becomes
an observer of the sway momentum w = M22 v + M23 r that makes the 3-D disturbance estimate
identifiable.

Written on Python floats (one vessel); a vessel's state is `UnderactuatedState`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

from fleet.law import Controller, ControllerState, guidance, leader_at_step, leader_step, project_collaborator, ssa
from fleet.model import ShipParameters, body_from_earth, coriolis_times, damping_times, propeller_thrusts

Heading = Literal["course", "course_minus_sideslip", "alos"]


@dataclass(frozen=True)
class UnderactuatedGains:
    """The underactuated controller's constants; the defaults are docs/underactuated.md's."""

    heading: Heading = "course_minus_sideslip"
    k_psi_u: float = 1.0  # heading error gain about psi_f
    K_u: float = 100.0  # surge error gain
    K_r: float = 100.0  # yaw-rate error gain
    Gamma_u: float = 25.0  # adaptation gain (times I)
    observer: float = 0.8  # sway-momentum observer gain, 1/s
    omega_f: float = 1.0  # heading reference filter
    zeta_f: float = 1.0
    u_min: float = 0.1  # m/s: beta = atan2(v, max(u, u_min))
    alos_gain: float = 0.05  # "alos": beta_hat_dot = alos_gain Delta_e e~ / sqrt(Delta_e^2 + e~^2)
    alos_bound: float = 0.35  # rad: the projection keeps |beta_hat| from growing beyond this


@dataclass(frozen=True)
class UnderactuatedController(Controller):
    """A vessel's constants (path, leader, slot, guidance gains, hull, dt: `Controller`'s) and the
    underactuated controller's own gains."""

    ua: UnderactuatedGains = UnderactuatedGains()

    @classmethod
    def of(cls, ctl: Controller, ua: UnderactuatedGains) -> UnderactuatedController:
        return cls(ctl.path, ctl.leader_speed, ctl.slot, ctl.gains, ctl.model, ctl.dt, ctl.varpi_1_0, ctl.catch_up,
                   ctl.anti_windup, ua)


class UnderactuatedState(NamedTuple):
    b_hat: tuple  # disturbance estimate, earth-fixed (3 components)
    varpi_c: float  # collaborator path parameter
    varpi_1: float  # the vessel's copy of the virtual leader's path parameter
    psi_f: float  # heading reference filter: filtered heading ...
    r_f: float  # ... and its rate
    w_hat: float  # sway-momentum observer
    beta_hat: float  # "alos": sideslip estimate


class UnderactuatedOutput(NamedTuple):
    """tau, the derivatives of the controller's states, and telemetry (the fully actuated law's
    fields first, with the same meaning where there is one)."""

    tau: tuple
    b_hat_dot: tuple
    varpi_c_dot: float
    varpi_1_dot: float
    s_tilde: float
    e_tilde: float
    omega_tilde: float
    z_psi: float  # ssa(psi - psi_f)
    z_nu: tuple  # (z_u, v - alpha_v, z_r)
    chi_d: float  # atan2(alpha_v^I): the desired course
    U_dm: float
    psi_d: float  # the heading reference psi_f
    V_g: float  # V without its b~ term: z_psi^2/2 + M11 z_u^2/2 + m_r z_r^2/2 + z_w^2/(2 M22)
    sideslip: float  # beta, measured
    psi_cmd: float
    U_d: float  # |alpha_v^I|
    psi_f_dot: float
    r_f_dot: float
    w_hat_dot: float
    beta_hat_dot: float
    z_w: float
    thrust: tuple | None  # (T_p, T_s) as sent, for a hull with propellers
    clipped: bool  # a propeller was clipped: b_hat frozen over this step


def sway_yaw_constants(p: ShipParameters) -> tuple[float, float]:
    """m_r = M33 - M23 M32 / M22 and lambda = M32 / M22: eliminating v_dot between the sway and yaw
    rows of M nu_dot = tau + f (with no sway force) leaves m_r r_dot = tau_N + f_N - lambda f_Y."""
    (_, _, _), (_, m22, m23), (_, m32, m33) = p.M_rows
    return m33 - m23 * m32 / m22, m32 / m22


def initial_state(ctl: UnderactuatedController, eta: tuple, nu: tuple, step: int = 0,
                  varpi_1: float | None = None) -> UnderactuatedState:
    """A vessel (re)starting at `step`: leader rebuilt from the clock (or given), collaborator by
    projection, b_hat = 0, the filter at the measured heading and at rest, the observer at the measured
    sway momentum (0 for a ship at rest), beta_hat = 0."""
    w1 = leader_at_step(ctl, step) if varpi_1 is None else varpi_1
    wc = project_collaborator(ctl, eta[0], eta[1], w1)
    (_, _, _), (_, m22, m23), _ = ctl.model.M_rows
    return UnderactuatedState((0.0, 0.0, 0.0), wc, w1, eta[2], 0.0, m22 * nu[1] + m23 * nu[2], 0.0)


def sideslip(u: float, v: float, u_min: float) -> float:
    """beta = atan2(v, max(u, u_min)): the angle of the velocity off the bow, kept finite near u = 0."""
    return math.atan2(v, u if u > u_min else u_min)


def alos_rate(ug: UnderactuatedGains, delta_e: float, e_tilde: float, beta_hat: float) -> float:
    """beta_hat_dot = alos_gain Delta_e e~ / sqrt(Delta_e^2 + e~^2), zero while |beta_hat| >= alos_bound
    and the update would take it further out (projection: without it the estimate winds up during a
    large initial cross-track error)."""
    rate = ug.alos_gain * delta_e * e_tilde / math.sqrt(delta_e * delta_e + e_tilde * e_tilde)
    if abs(beta_hat) >= ug.alos_bound and beta_hat * rate > 0.0:
        return 0.0
    return rate


def underactuated_law(ctl: UnderactuatedController, state: UnderactuatedState, eta: tuple, nu: tuple,
                      U: float | None = None, U_dot: float | None = None) -> UnderactuatedOutput:
    """Evaluate the underactuated guided law at one state (docs/underactuated.md section 2)."""
    ug, p = ctl.ua, ctl.model
    b_hat = state.b_hat
    psi = eta[2]
    u, v, r = nu
    gd = guidance(ctl, ControllerState(b_hat, state.varpi_c, state.varpi_1), eta, nu, U, U_dot)
    cp, sp = gd.cp, gd.sp
    (ax, ay), (ax_dot, ay_dot) = gd.aI, gd.aI_dot

    # The total desired velocity, eq. (36)-(37): its speed U_d and direction chi_d, and chi_d's rate.
    U_d2 = ax * ax + ay * ay
    U_d = math.sqrt(U_d2)
    chi_d = math.atan2(ay, ax)
    chi_d_dot = (ax * ay_dot - ay * ax_dot) / U_d2

    # Heading command: eq. (59), or the course corrected by the sideslip (the course is psi + beta).
    beta = sideslip(u, v, ug.u_min)
    beta_hat_dot = 0.0
    if ug.heading == "course":
        psi_cmd, rho = chi_d, chi_d_dot
    elif ug.heading == "course_minus_sideslip":
        psi_cmd, rho = chi_d - beta, chi_d_dot
    else:
        beta_hat_dot = alos_rate(ug, ctl.gains.delta_e, gd.e_tilde, state.beta_hat)
        psi_cmd, rho = chi_d - state.beta_hat, chi_d_dot - beta_hat_dot

    # Heading reference filter: psi_f_ddot = omega_f^2 ssa(psi_cmd - psi_f) + 2 zeta_f omega_f (rho - r_f).
    psi_f, r_f = state.psi_f, state.r_f
    wf = ug.omega_f
    r_f_dot = wf * wf * ssa(psi_cmd - psi_f) + 2.0 * ug.zeta_f * wf * (rho - r_f)

    # Surge and yaw rows of eq. (13): alpha_u from eq. (42), alpha_r tracking psi_f.
    k = ug.k_psi_u
    z_psi = ssa(psi - psi_f)
    alpha_r = r_f - k * z_psi
    alpha_r_dot = r_f_dot - k * (r - r_f)
    alpha_u = cp * ax + sp * ay  # U_d cos(psi - chi_d)
    alpha_v = -sp * ax + cp * ay
    alpha_u_dot = cp * ax_dot + sp * ay_dot + r * alpha_v
    z_u, z_r = u - alpha_u, r - alpha_r

    # f^ = -C(nu) nu - d(nu) + R(psi)^T b_hat: the model's forces with the estimated disturbance.
    cc = coriolis_times(p, u, v, r, u, v, r)
    dd = damping_times(p, u, v, r, u, v, r)
    Rb = body_from_earth(cp, sp, *b_hat)
    fX, fY, fN = -cc[0] - dd[0] + Rb[0], -cc[1] - dd[1] + Rb[1], -cc[2] - dd[2] + Rb[2]
    (m11, _, _), (_, m22, m23), _ = p.M_rows
    m_r, lam = sway_yaw_constants(p)
    tau_X = m11 * alpha_u_dot - fX - ug.K_u * z_u
    tau_N = m_r * alpha_r_dot - (fN - lam * fY) - z_psi - ug.K_r * z_r

    # Sway-momentum observer: w_dot = f_Y exactly (no sway force), so w_hat_dot = f^_Y + l (w - w_hat).
    w = m22 * v + m23 * r
    z_w = w - state.w_hat
    w_hat_dot = fY + ug.observer * z_w

    # The thrusts: a hull with propellers makes only what they can, so the law asks for no more.
    thrust, clipped = None, False
    if p.propellers is not None:
        pr = p.propellers
        tp, ts = propeller_thrusts(pr, tau_X, tau_N)
        cp_, cs_ = min(max(tp, pr.thrust_min), pr.thrust_max), min(max(ts, pr.thrust_min), pr.thrust_max)
        clipped = cp_ != tp or cs_ != ts
        thrust = (cp_, cs_)
        tau = (cp_ + cs_, 0.0, pr.arm * (cp_ - cs_))
    else:
        tau = (tau_X, 0.0, tau_N)

    # Adaptation: b_hat_dot = Gamma R(psi) [z_u, z_w / M22 - lambda z_r, z_r], frozen while clipped.
    if clipped:
        b_hat_dot = (0.0, 0.0, 0.0)
    else:
        q1 = z_w / m22 - lam * z_r
        G = ug.Gamma_u
        b_hat_dot = (G * (cp * z_u - sp * q1), G * (sp * z_u + cp * q1), G * z_r)
    V_g = 0.5 * (z_psi * z_psi + m11 * z_u * z_u + m_r * z_r * z_r + z_w * z_w / m22)
    return UnderactuatedOutput(tau, b_hat_dot, gd.varpi_c_dot, gd.a_1, gd.s_tilde, gd.e_tilde, gd.omega_tilde,
                               z_psi, (z_u, v - alpha_v, z_r), chi_d, gd.U_dm, psi_f, V_g, beta, psi_cmd, U_d, r_f,
                               r_f_dot, w_hat_dot, beta_hat_dot, z_w, thrust, clipped)


def controller_step(ctl: UnderactuatedController, state: UnderactuatedState, eta: tuple, nu: tuple,
                    U: float | None = None, U_dot: float | None = None, varpi_1_next: float | None = None
                    ) -> tuple[tuple, UnderactuatedOutput, UnderactuatedState]:
    """One sampled step: tau to hold over [t_k, t_k + dt], telemetry, and the state at t_k + dt (every
    controller state by forward Euler on the sample, varpi_1 by RK4 of eq. (5), as `fleet.law`)."""
    out = underactuated_law(ctl, state, eta, nu, U, U_dot)
    dt = ctl.dt
    b, bd = state.b_hat, out.b_hat_dot
    w1 = leader_step(ctl, state.varpi_1) if varpi_1_next is None else varpi_1_next
    nxt = UnderactuatedState((b[0] + dt * bd[0], b[1] + dt * bd[1], b[2] + dt * bd[2]),
                             state.varpi_c + dt * out.varpi_c_dot, w1, state.psi_f + dt * out.psi_f_dot,
                             state.r_f + dt * out.r_f_dot, state.w_hat + dt * out.w_hat_dot,
                             state.beta_hat + dt * out.beta_hat_dot)
    return out.tau, out, nxt
