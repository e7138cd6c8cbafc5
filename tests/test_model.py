"""The ship model (1)-(3) with Cybership II: structural properties, steady states, RK4 order."""

import numpy as np
import pytest
from conftest import random_states
from oracle import ship_derivative

from fleet.model import CYBERSHIP_II as P
from fleet.model import (
    body_from_earth,
    coriolis_times,
    damping_times,
    disturbance_from,
    earth_from_body,
    mass_times,
    ship_rates,
)
from plant.integrator import SCALAR_FLEET, rk4_step, saturate

pytestmark = pytest.mark.timeout(60)  # pure numerics: seconds at most, even under load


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


# Skjetne, Smogeli & Fossen (2004), "A nonlinear ship manoeuvering model: identification and adaptive
# control with experiments for a model ship", Modeling, Identification and Control 25(1):3-27: the
# identified Cybership II (1:70) parameters, written out here independently of fleet/model.py
# (docs/guided-law.md, "Cybership II parameters", gives the same table).
PUBLISHED_CYBERSHIP_II = {
    "m": 23.8, "Iz": 1.76, "xg": 0.046,
    "X_udot": -2.0, "Y_vdot": -10.0, "Y_rdot": 0.0, "N_vdot": 0.0, "N_rdot": -1.0,
    "X_u": -0.72253, "X_uu": -1.32742, "X_uuu": -5.86643,
    "Y_v": -0.88965, "Y_vv": -36.47287, "Y_rv": -0.805, "Y_r": -7.250, "Y_vr": -0.845, "Y_rr": -3.45,
    "N_v": 0.03130, "N_vv": 3.95645, "N_rv": 0.130, "N_r": -1.900, "N_vr": 0.080, "N_rr": -0.750,
    "length": 1.255,  # m, length overall of the 1:70 model
}


def test_every_cybership_ii_coefficient_is_the_published_one():
    from dataclasses import fields

    hull = {"beam", "crossflow_k", "crossflow_x", "propellers", "outline"}  # geometry and actuators, not identified
    names = {f.name for f in fields(P)} - {"name", "source"} - hull
    assert names == set(PUBLISHED_CYBERSHIP_II)
    for k, want in PUBLISHED_CYBERSHIP_II.items():
        assert getattr(P, k) == want, k  # exact: these are the published digits
    assert "Skjetne" in P.source and "2004" in P.source
    # fully actuated, no cross-flow term beside the identified damping
    assert P.propellers is None and P.sway_actuated and P.crossflow_k == 0.0 and P.crossflow_x == ()


def test_mass_matrix_entries_by_hand():
    # M = M_RB + M_A: m - X_udot = 25.8, m - Y_vdot = 33.8, m xg - Y_rdot = 23.8 * 0.046 = 1.0948,
    # Iz - N_rdot = 2.76.
    want = np.array([[25.8, 0.0, 0.0], [0.0, 33.8, 1.0948], [0.0, 1.0948, 2.76]])
    assert np.allclose(P.M, want, rtol=0, atol=1e-12)
    assert np.allclose(P.M_inv @ want, np.eye(3), rtol=0, atol=1e-12)
    assert np.allclose(mass_times(P, 1.0, -2.0, 0.5), want @ [1.0, -2.0, 0.5], rtol=0, atol=1e-12)
    assert np.allclose(np.array(P.M_inv_rows), np.linalg.inv(want), rtol=0, atol=1e-12)


# A known nu with every component nonzero and of mixed signs.
NU = (0.5, -0.2, 0.3)


def _matrix(times, p, nu):
    """The 3x3 matrix of a `*_times` product, column by column (applied to the unit vectors)."""
    return np.column_stack([times(p, *nu, *e) for e in np.eye(3).tolist()])


def test_coriolis_entries_at_a_known_nu_by_hand():
    # c13 = -(M22 v + (M23 + M32)/2 r) = -(33.8 (-0.2) + 1.0948 (0.3)) = -(-6.76 + 0.32844) = 6.43156
    # c23 = M11 u = 25.8 (0.5) = 12.9
    want = np.array([[0.0, 0.0, 6.43156], [0.0, 0.0, 12.9], [-6.43156, -12.9, 0.0]])
    assert np.allclose(_matrix(coriolis_times, P, NU), want, rtol=0, atol=1e-12)
    # C(nu) nu = (c13 r, c23 r, -c13 u - c23 v) = (1.929468, 3.87, -3.21578 + 2.58)
    assert np.allclose(coriolis_times(P, *NU, *NU), [1.929468, 3.87, -0.63578], rtol=0, atol=1e-12)


def test_damping_entries_at_a_known_nu_by_hand():
    # d11 = -X_u - X_|u|u |u| - X_uuu u^2 = 0.72253 + 1.32742 (0.5) + 5.86643 (0.25)       = 2.8528475
    # d22 = -Y_v - Y_|v|v |v| - Y_|r|v |r| = 0.88965 + 36.47287 (0.2) + 0.805 (0.3)         = 8.425724
    # d23 = -Y_r - Y_|v|r |v| - Y_|r|r |r| = 7.25 + 0.845 (0.2) + 3.45 (0.3)                = 8.454
    # d32 = -N_v - N_|v|v |v| - N_|r|v |r| = -0.0313 - 3.95645 (0.2) - 0.130 (0.3)          = -0.86159
    # d33 = -N_r - N_|v|r |v| - N_|r|r |r| = 1.9 - 0.080 (0.2) + 0.750 (0.3)                = 2.109
    want = np.array([[2.8528475, 0.0, 0.0], [0.0, 8.425724, 8.454], [0.0, -0.86159, 2.109]])
    assert np.allclose(_matrix(damping_times, P, NU), want, rtol=0, atol=1e-12)
    # Every damping term depends on |u|, |v|, |r| or u^2: D(-nu) = D(nu), also at the other signs.
    for signs in ((-1, -1, -1), (-1, 1, 1), (1, -1, 1), (1, 1, -1)):
        nu = tuple(s * c for s, c in zip(signs, NU, strict=True))
        assert np.allclose(_matrix(damping_times, P, nu), want, rtol=0, atol=1e-12), signs
    # At rest only the linear terms remain: D(0) = -[[X_u, 0, 0], [0, Y_v, Y_r], [0, N_v, N_r]].
    assert np.allclose(_matrix(damping_times, P, (0.0, 0.0, 0.0)),
                       [[0.72253, 0, 0], [0, 0.88965, 7.25], [0, -0.0313, 1.9]], rtol=0, atol=1e-12)


def test_rotations_by_hand():
    # Heading east (psi = pi/2): the body x axis points east, y (starboard) points south.
    c, s = 0.0, 1.0
    assert body_from_earth(c, s, -1.0, 0.0, 0.3) == (0.0, 1.0, 0.3)  # a force to the south acts to starboard
    assert earth_from_body(c, s, 1.0, 0.0, 0.3) == (0.0, 1.0, 0.3)  # surging ahead moves the ship east
    assert earth_from_body(c, s, 0.0, 1.0, 0.0) == (-1.0, 0.0, 0.0)  # sway to starboard moves it south
    cp, sp = np.cos(0.7), np.sin(0.7)
    x = earth_from_body(cp, sp, *body_from_earth(cp, sp, 0.3, -1.2, 0.5))
    assert np.allclose(x, (0.3, -1.2, 0.5), rtol=0, atol=1e-15)


def test_ship_rates_against_the_model_written_out_with_matrices():
    """(1)-(2) evaluated independently: eta_dot = R(psi) nu, nu_dot = M^-1 (tau + R^T b - C nu - D nu),
    with M, C(nu), D(nu) the hand-computed matrices at NU above."""
    psi = 0.4
    Rm = np.array([[np.cos(psi), -np.sin(psi), 0.0], [np.sin(psi), np.cos(psi), 0.0], [0.0, 0.0, 1.0]])
    M = np.array([[25.8, 0.0, 0.0], [0.0, 33.8, 1.0948], [0.0, 1.0948, 2.76]])
    C = np.array([[0.0, 0.0, 6.43156], [0.0, 0.0, 12.9], [-6.43156, -12.9, 0.0]])
    D = np.array([[2.8528475, 0.0, 0.0], [0.0, 8.425724, 8.454], [0.0, -0.86159, 2.109]])
    nu, tau, b = np.array(NU), np.array([2.0, -1.0, 0.4]), np.array([-1.0, 0.5, 0.1])
    want_eta = Rm @ nu
    want_nu = np.linalg.solve(M, tau + Rm.T @ b - C @ nu - D @ nu)
    got = ship_rates(P, (1.0, 2.0, psi, *NU), tuple(tau), tuple(b))
    assert np.allclose(got[:3], want_eta, rtol=0, atol=1e-12)
    assert np.allclose(got[3:], want_nu, rtol=0, atol=1e-12)
    arr = ship_derivative(P, np.array([[1.0, 2.0, psi, *NU]]), tau[None], b)
    assert np.allclose(arr[0], got, rtol=0, atol=1e-15)


def test_steady_surge_balances_the_surge_damping():
    """Physics beside the pinned surges above: at steady surge, tau_X = d11(u) u exactly."""
    for thrust, surge in [(1.0, 0.4256), (2.0, 0.5787)]:
        d11 = 0.72253 + 1.32742 * surge + 5.86643 * surge * surge
        assert d11 * surge == pytest.approx(thrust, rel=2e-3)


def test_one_rk4_step_is_the_classical_tableau():
    """One step against the classical RK4 tableau written out here on the independent rates."""
    x0 = np.array([0.0, 0.0, 0.2, 0.3, -0.1, 0.2])
    tau, b, h = np.array([2.0, 1.0, 0.3]), np.array([-1.0, 0.5, 0.0]), 0.05

    def f(x):
        return np.array(ship_rates(P, tuple(x), tuple(tau), tuple(b)))

    k1 = f(x0)
    k2 = f(x0 + h / 2 * k1)
    k3 = f(x0 + h / 2 * k2)
    k4 = f(x0 + h * k3)
    want = x0 + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    for n in (1, SCALAR_FLEET + 1):  # the float path and the array path
        got = rk4_step(P, np.tile(x0, (n, 1)), np.tile(tau, (n, 1)), b, h)
        assert np.allclose(got, want, rtol=0, atol=1e-14), n


def test_saturation_with_no_limit_and_per_ship_limits():
    tau = np.array([[5.0, -5.0, 0.5], [-3.0, 0.1, -2.0]])
    assert saturate(tau, None) is tau
    lim = np.array([[1.0, 2.0, np.inf], [np.inf, 0.05, 1.0]])
    assert np.array_equal(saturate(tau, lim), [[1.0, -2.0, 0.5], [-3.0, 0.05, -1.0]])


def test_disturbance_from_every_quarter():
    assert np.array_equal(disturbance_from(2.0, 180.0), [2.0, 0.0, 0.0])  # from the south pushes north
    assert np.array_equal(disturbance_from(2.0, 270.0), [0.0, 2.0, 0.0])  # from the west pushes east
    assert np.allclose(disturbance_from(1.0, 45.0), [-np.sqrt(0.5), -np.sqrt(0.5), 0.0], rtol=0, atol=1e-15)
    b = disturbance_from(1.0, 90.0)
    assert b[0] == 0.0 and not np.signbit(b[0]) and b[2] == 0.0 and not np.signbit(b[2])


def test_command_bound_is_100_g_on_each_axis_from_the_published_coefficients():
    """|X| <= 100 g (m - X_udot), |Y| <= 100 g (m - Y_vdot), |N| <= 100 g (Iz - N_rdot) / (L/2): the
    Cybership II numbers (m 23.8 kg, X_udot -2, Y_vdot -10, Iz 1.76, N_rdot -1, L 1.255 m) written out."""
    from fleet.model import command_bound

    g100 = 100 * 9.81
    want = (g100 * (23.8 + 2.0), g100 * (23.8 + 10.0), g100 * (1.76 + 1.0) / (1.255 / 2))
    assert command_bound(P) == pytest.approx(want, rel=1e-12, abs=0)
    assert all(isinstance(x, float) for x in command_bound(P))
