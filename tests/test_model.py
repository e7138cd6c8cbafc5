"""The ship model (1)-(3) with Cybership II: structural properties, steady states, RK4 order."""

import numpy as np
import pytest
from conftest import random_states

from fleet.model import CYBERSHIP_II as P
from fleet.model import coriolis_times, disturbance_from
from plant.integrator import rk4_step, saturate


def test_mass_matrix_symmetric_positive_definite():
    M = P.M
    assert np.array_equal(M, M.T)
    assert np.linalg.eigvalsh(M).min() > 0
    assert M[1, 2] == pytest.approx(1.0948)


def test_coriolis_is_skew_nu_C_nu_zero():
    rng = np.random.default_rng(0)
    _, nu = random_states(rng, 1000)
    x = rng.normal(size=(1000, 3))
    # nu^T C(nu) nu = 0 and, more generally, x^T C(nu) x = 0 for every x.
    C_nu = np.stack(coriolis_times(P, *nu.T, *nu.T), axis=1)
    C_x = np.stack(coriolis_times(P, *nu.T, *x.T), axis=1)
    assert np.abs(np.sum(nu * C_nu, axis=1)).max() < 1e-12
    assert np.abs(np.sum(x * C_x, axis=1)).max() < 1e-12
    # and on plain floats (one vessel)
    u, v, r = (float(c) for c in nu[0])
    assert abs(sum(a * b for a, b in zip((u, v, r), coriolis_times(P, u, v, r, u, v, r), strict=True))) < 1e-12


@pytest.mark.parametrize("thrust, surge", [(1.0, 0.4256), (2.0, 0.5787)])
def test_steady_surge(thrust, surge):
    x = np.zeros((1, 6))
    tau = np.array([[thrust, 0.0, 0.0]])
    for _ in range(6000):
        x = rk4_step(P, x, tau, np.zeros(3), 0.01)
    assert x[0, 3] == pytest.approx(surge, abs=5e-5)
    assert abs(x[0, 4]) < 1e-12 and abs(x[0, 5]) < 1e-12


def _integrate(dt: float, T: float = 2.0) -> np.ndarray:
    x = np.array([[0.0, 0.0, 0.2, 0.3, -0.1, 0.2]])
    tau, b = np.array([[2.0, 1.0, 0.3]]), np.array([-1.0, 0.5, 0.0])
    for _ in range(int(round(T / dt))):
        x = rk4_step(P, x, tau, b, dt)
    return x[0]


def test_rk4_converges_at_fourth_order():
    ref = _integrate(0.0025 / 4)
    errs = [np.abs(_integrate(dt) - ref).max() for dt in (0.04, 0.02, 0.01)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 3.7), (errs, orders)


def test_batch_of_ships_gives_the_same_bits_as_one_ship():
    rng = np.random.default_rng(3)
    eta, nu = random_states(rng, 50)
    x = np.concatenate([eta, nu], axis=1)
    tau = rng.normal(size=(50, 3))
    b = np.array([-1.0, 0.0, 0.0])
    whole = rk4_step(P, x, tau, b, 0.01)
    single = np.concatenate([rk4_step(P, x[i:i + 1], tau[i:i + 1], b, 0.01) for i in range(50)])
    assert np.array_equal(whole.view(np.int64), single.view(np.int64))


def test_disturbance_from_north_points_south():
    assert np.array_equal(disturbance_from(1.0, 0.0), [-1.0, 0.0, 0.0])
    assert np.allclose(disturbance_from(2.0, 90.0), [0.0, -2.0, 0.0])  # from the east pushes west


def test_thrust_saturation_per_axis():
    tau = np.array([[5.0, -5.0, 0.5]])
    assert np.array_equal(saturate(tau, np.array([1.0, 2.0, np.inf])), [[1.0, -2.0, 0.5]])
