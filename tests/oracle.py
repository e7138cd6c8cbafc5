"""Test helper: the theory's continuous-time closed loop (controller inside every RK4 stage).

State per ship (rows): [x, y, psi, u, v, r, b_hat(3), varpi_c, varpi_1]; the law runs on arrays.
"""

from __future__ import annotations

import numpy as np

from fleet.law import Controller, ControllerState, LawOutput, guided_law, split
from fleet.model import ShipParameters, mat3_vec, ship_rates


def stack(v) -> np.ndarray:
    """Components back to an (n, k) array (or a (k,) array for one vessel): `fleet.law.split` undone."""
    return np.stack([np.asarray(c, dtype=float) for c in v], axis=-1)


def lyapunov_g(ctl: Controller, out: LawOutput, b_hat, b):
    """The full CLF, eq. (7), V_g = (z_psi^2 + z_nu^T M z_nu + b~^T Gamma^-1 b~)/2, given the true b:
    the vessel's reported part `out.V_g` plus the b~ term only the test (and the replay) can know."""
    bt = (b_hat[0] - b[0], b_hat[1] - b[1], b_hat[2] - b[2])
    Gb = mat3_vec(tuple(map(tuple, np.linalg.inv(np.array(ctl.gains.Gamma)))), *bt)
    return out.V_g + 0.5 * (bt[0] * Gb[0] + bt[1] * Gb[1] + bt[2] * Gb[2])


def ship_derivative(p: ShipParameters, x: np.ndarray, tau: np.ndarray, b: np.ndarray) -> np.ndarray:
    """ship_rates for every ship at once: rows of x (n, 6), tau (n, 3); b (3,) or (n, 3)."""
    b = np.broadcast_to(b, tau.shape)
    return np.stack(ship_rates(p, tuple(x.T), tuple(tau.T), tuple(b.T)), axis=-1)


def law_at(ctl: Controller, z: np.ndarray):
    c = split(z)
    return guided_law(ctl, ControllerState(c[6:9], c[9], c[10]), c[0:3], c[3:6])


def closed_loop_derivative(ctl: Controller, z: np.ndarray, b: np.ndarray, adapt_sign: float = 1.0) -> np.ndarray:
    out = law_at(ctl, z)
    dx = ship_derivative(ctl.model, z[:, :6], stack(out.tau), b)
    return np.concatenate([dx, adapt_sign * stack(out.b_hat_dot), out.varpi_c_dot[:, None],
                           out.varpi_1_dot[:, None]], axis=1)


def oracle_run(ctl: Controller, eta0: np.ndarray, varpi_c0: np.ndarray, b: np.ndarray, steps: int,
               nu0: np.ndarray | None = None, b_hat0: np.ndarray | None = None, adapt_sign: float = 1.0):
    """Integrate the continuous closed loop with RK4 at ctl.dt; returns (Z (steps+1, n, 11), V_g (steps+1, n))."""
    n = len(eta0)
    z = np.zeros((n, 11))
    z[:, :3] = eta0
    z[:, 3:6] = 0.0 if nu0 is None else nu0
    z[:, 6:9] = 0.0 if b_hat0 is None else b_hat0
    z[:, 9] = varpi_c0
    z[:, 10] = ctl.varpi_1_0
    h = ctl.dt
    Z = np.empty((steps + 1, n, 11))
    V = np.empty((steps + 1, n))
    for k in range(steps + 1):
        Z[k] = z
        V[k] = lyapunov_g(ctl, law_at(ctl, z), split(z[:, 6:9]), tuple(b))
        if k == steps:
            break
        k1 = closed_loop_derivative(ctl, z, b, adapt_sign)
        k2 = closed_loop_derivative(ctl, z + 0.5 * h * k1, b, adapt_sign)
        k3 = closed_loop_derivative(ctl, z + 0.5 * h * k2, b, adapt_sign)
        k4 = closed_loop_derivative(ctl, z + h * k3, b, adapt_sign)
        z = z + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return Z, V


def _gauss_arc(path, a: np.ndarray, b: np.ndarray, nodes: int = 16) -> np.ndarray:
    """Arc length of the path from a to b (elementwise), Gauss-Legendre on |p'| over 8 panels."""
    x, wts = np.polynomial.legendre.leggauss(nodes)
    total = np.zeros(np.broadcast(a, b).shape)
    edges = np.linspace(0.0, 1.0, 9)
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        pa, pb = a + lo * (b - a), a + hi * (b - a)
        mid, half = 0.5 * (pa + pb), 0.5 * (pb - pa)
        w = mid[..., None] + half[..., None] * x
        j = path.jet(w)
        total = total + half * np.sum(wts * np.hypot(j.x1, j.y1), axis=-1)
    return total


def leader_by_arc_length(path, U_1: float, varpi_0: float, t: np.ndarray, panel: float = 0.5) -> np.ndarray:
    """varpi_1(t) from (5) solved as arc length: the leader has travelled U_1 t along the path.

    Independent of fleet.law's leader (no ODE steps): the arc length from varpi_0 is built by
    Gauss-Legendre quadrature on a grid of panels and inverted by Newton's method."""
    t = np.asarray(t, dtype=float)
    s_target = U_1 * t
    # every panel [g_i, g_i + panel] of the parameter, far enough to hold the furthest target
    n = int(np.ceil((s_target.max() + 1.0) / (panel * 0.5))) + 2  # |p'| >= 0.5 on the paths used here
    grid = varpi_0 + panel * np.arange(n + 1)
    S = np.concatenate([[0.0], np.cumsum(_gauss_arc(path, grid[:-1], grid[1:]))])
    if S[-1] < s_target.max():
        raise ValueError("grid too short for this path")
    i = np.clip(np.searchsorted(S, s_target, side="right") - 1, 0, n - 1)
    w = np.interp(s_target, S, grid)
    for _ in range(30):
        s = S[i] + _gauss_arc(path, grid[i], w)
        j = path.jet(w)
        step = (s - s_target) / np.hypot(j.x1, j.y1)
        w = w - step
        if np.abs(step).max() < 1e-14:
            break
    return w
