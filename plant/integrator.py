"""The plant's integrator: classical RK4 of the ship model with tau and b held over a step.

The plant integrates every ship at once on arrays of shape (n, 6); small fleets step ship by ship on
floats. Either way the arithmetic is the same element-wise operations (fleet.num takes sin/cos from
libm for arrays too), so a ship's bits do not depend on the fleet's size.
"""

from __future__ import annotations

import numpy as np

from fleet.model import ShipParameters, rk4, ship_rates

Array = np.ndarray


def rk4_components(p: ShipParameters, s: tuple, tau: tuple, b: tuple, dt: float) -> tuple:
    """One classical RK4 step with tau and b held over the step, on components."""
    return rk4(lambda q: ship_rates(p, q, tau, b), s, dt)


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
