"""The plant's integrator: classical RK4 of the ship model with tau and b held over a step.

The plant integrates every ship at once on arrays of shape (n, 6); small fleets step ship by ship on
floats. Either way the arithmetic is the same element-wise operations (fleet.num takes sin/cos from
libm for arrays too), so a ship's bits do not depend on the fleet's size.
"""

from __future__ import annotations

import numpy as np

from fleet.model import ShipParameters, ship_rates

Array = np.ndarray


def rk4_components(p: ShipParameters, s: tuple, tau: tuple, b: tuple, dt: float) -> tuple:
    """One classical RK4 step with tau and b held over the step, on components."""
    h2 = 0.5 * dt
    k1 = ship_rates(p, s, tau, b)
    k2 = ship_rates(p, tuple(a + h2 * k for a, k in zip(s, k1, strict=True)), tau, b)
    k3 = ship_rates(p, tuple(a + h2 * k for a, k in zip(s, k2, strict=True)), tau, b)
    k4 = ship_rates(p, tuple(a + dt * k for a, k in zip(s, k3, strict=True)), tau, b)
    d6 = dt / 6.0
    return tuple(a + d6 * (q1 + 2.0 * q2 + 2.0 * q3 + q4) for a, q1, q2, q3, q4 in zip(s, k1, k2, k3, k4, strict=True))


SCALAR_FLEET = 12  # up to this many ships, stepping each on floats beats numpy's per-call overhead


def rk4_step(p: ShipParameters, x: Array, tau: Array, b: Array, dt: float) -> Array:
    """One RK4 step of every ship (rows of x (n, 6)) with tau and b held over the step."""
    b = np.broadcast_to(np.asarray(b, dtype=float), tau.shape)
    if len(x) <= SCALAR_FLEET:
        rows = [rk4_components(p, tuple(xi), tuple(ti), tuple(bi), dt)
                for xi, ti, bi in zip(x.tolist(), tau.tolist(), b.tolist(), strict=True)]
        return np.array(rows, dtype=float).reshape(x.shape)
    return np.stack(rk4_components(p, tuple(x.T), tuple(tau.T), tuple(b.T), dt), axis=-1)


def saturate(tau: Array, limit: Array | None) -> Array:
    """Clip each thrust axis to [-limit, limit]; limit is (3,) or (n, 3) with inf meaning none."""
    if limit is None:
        return tau
    return np.clip(tau, -limit, limit)
