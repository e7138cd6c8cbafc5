"""The guided law: exact alpha_dot, the Lyapunov identity (15), the manifold, the adaptation sign."""

import numpy as np
import pytest
from conftest import random_states
from oracle import oracle_run

from fleet.law import ControllerState, guided_law, initial_state, project_collaborator
from plant.model import damping_times, mass_times, ship_derivative


def _random_setup(paper, n=40, seed=0):
    sc, _ = paper
    rng = np.random.default_rng(seed)
    ctl = sc.controller()
    ctl = type(ctl)(ctl.path, ctl.leader_speed, rng.uniform(-3, 3, (n, 2)), ctl.gains, ctl.model, ctl.dt)
    eta, nu = random_states(rng, n)
    varpi_1 = rng.uniform(-20, 20, n)
    st = ControllerState(rng.normal(size=(n, 3)), varpi_1 + rng.uniform(-3, 3, n), varpi_1)
    return ctl, st, eta, nu, rng


def test_alpha_dot_is_the_derivative_along_the_trajectory(paper):
    ctl, st, eta, nu, _ = _random_setup(paper)
    out = guided_law(ctl, st, eta, nu)
    psi = eta[:, 2]
    p_dot = np.column_stack([np.cos(psi) * nu[:, 0] - np.sin(psi) * nu[:, 1],
                             np.sin(psi) * nu[:, 0] + np.cos(psi) * nu[:, 1], nu[:, 2]])

    def alpha_at(h):
        s = ControllerState(st.b_hat, st.varpi_c + h * out.varpi_c_dot, st.varpi_1 + h * out.varpi_1_dot)
        return guided_law(ctl, s, eta + h * p_dot, nu).alpha

    h = 1e-6
    fd = (alpha_at(h) - alpha_at(-h)) / (2 * h)
    assert np.allclose(fd, out.alpha_dot, rtol=1e-5, atol=1e-6)


def test_V_g_dot_equals_15_at_random_states(paper):
    sc, _ = paper
    ctl, st, eta, nu, rng = _random_setup(paper, seed=1)
    b = rng.normal(size=(len(eta), 3))
    out = guided_law(ctl, st, eta, nu)
    x = np.concatenate([eta, nu], axis=1)
    nu_dot = ship_derivative(ctl.model, x, out.tau, b)[:, 3:]
    z_psi, z_nu = out.z_psi, out.z_nu
    bt = st.b_hat - b
    V_dot = (z_psi * (nu[:, 2] - (out.alpha[:, 2] + ctl.gains.k_psi * z_psi))
             + np.sum(z_nu * mass_times(ctl.model, nu_dot - out.alpha_dot), axis=1)
             + np.sum(bt * np.linalg.solve(ctl.gains.Gamma, out.b_hat_dot.T).T, axis=1))
    K = ctl.gains.K_nu
    eq15 = -ctl.gains.k_psi * z_psi**2 - np.sum(z_nu * (damping_times(ctl.model, nu, z_nu) + z_nu @ K.T), axis=1)
    assert np.allclose(V_dot, eq15, rtol=1e-9, atol=1e-9)
    assert np.all(eq15 <= 0)  # sym(D + K_nu) > 0 along these states


def test_control_loop_started_on_its_manifold_stays_there(paper):
    sc, _ = paper
    ctl = sc.controller()
    eta0 = np.array([s.eta0 for s in sc.ships])
    st = initial_state(ctl, eta0)
    # z_g(0) = 0: heading on psi_d, velocity on alpha, b_hat = b.
    out = guided_law(ctl, st, eta0, np.zeros((3, 3)))
    eta0 = eta0.copy()
    eta0[:, 2] = out.psi_d
    st = initial_state(ctl, eta0)
    nu0 = guided_law(ctl, st, eta0, np.zeros((3, 3))).alpha
    b = sc.b()
    Z, V = oracle_run(ctl, eta0, st.varpi_c, b, 500, nu0=nu0, b_hat0=np.tile(b, (3, 1)))
    zs = [guided_law(ctl, ControllerState(z[:, 6:9], z[:, 9], z[:, 10]), z[:, :3], z[:, 3:6]) for z in Z[::50]]
    assert max(np.abs(o.z_nu).max() for o in zs) < 1e-7
    assert max(np.abs(o.z_psi).max() for o in zs) < 1e-7
    assert np.abs(Z[:, :, 6:9] - b).max() < 1e-7
    assert V.max() < 1e-12


def test_adaptation_sign(paper):
    """b_hat_dot = +Gamma R z_nu cancels the cross term; the opposite sign makes V_g grow."""
    sc, _ = paper
    ctl = sc.controller()
    eta0 = np.array([s.eta0 for s in sc.ships])
    st = initial_state(ctl, eta0)
    b = sc.b()
    Z_right, V_right = oracle_run(ctl, eta0, st.varpi_c, b, 1500)
    Z_wrong, V_wrong = oracle_run(ctl, eta0, st.varpi_c, b, 1500, adapt_sign=-1.0)
    assert np.all(np.diff(V_right, axis=0) <= 1e-12)
    assert np.any(np.diff(V_wrong, axis=0) > 1e-3)
    err_wrong = np.abs(Z_wrong[-1, :, 6:9] - b).max()
    assert err_wrong > 2 * np.abs(st.b_hat - b).max()  # runs away from b (measured 3.3 N after 15 s)
    assert err_wrong > 2 * np.abs(Z_right[-1, :, 6:9] - b).max()  # measured 3.3 N against 1.0 N
    assert np.all(V_wrong[-1] > 5 * V_right[-1])  # measured 6x to 48x
    assert V_wrong[-1, 1] > V_wrong[0, 1]  # ship 2 starts near its slot: V_g grows above its start


def test_initial_collaborator_is_the_projection_of_the_mediator(paper):
    sc, _ = paper
    ctl = sc.controller()
    eta0 = np.array([s.eta0 for s in sc.ships])
    st = initial_state(ctl, eta0)
    assert st.varpi_c == pytest.approx([-0.5903, -3.0465, -2.5498], abs=1e-4)  # GUIDED-LAW.md section 4
    out = guided_law(ctl, st, eta0, np.zeros((3, 3)))
    assert np.abs(out.s_tilde).max() < 1e-9
    assert np.abs(out.z_psi - np.array([-0.485, 0.0, 0.515])).max() < 2e-3
    # Not naively at the leader: that would ask for a collaborator speed of hundreds of m/s.
    naive = guided_law(ctl, ControllerState(st.b_hat, st.varpi_1.copy(), st.varpi_1), eta0, np.zeros((3, 3)))
    assert np.abs(naive.varpi_c_dot).max() > 100 * np.abs(out.varpi_c_dot).max()
    again = project_collaborator(ctl.path, eta0[:, :2], ctl.slot, np.array([5.0, 5.0, 5.0]))
    assert np.allclose(again, st.varpi_c, atol=1e-9)


def test_one_controller_alone_gives_the_same_bits_as_in_a_batch(paper):
    sc, _ = paper
    ctl, st, eta, nu, _ = _random_setup(paper, n=10, seed=4)
    whole = guided_law(ctl, st, eta, nu)
    for i in range(10):
        one = type(ctl)(ctl.path, ctl.leader_speed, ctl.slot[i:i + 1], ctl.gains, ctl.model, ctl.dt)
        s1 = ControllerState(st.b_hat[i:i + 1], st.varpi_c[i:i + 1], st.varpi_1[i:i + 1])
        o = guided_law(one, s1, eta[i:i + 1], nu[i:i + 1])
        assert np.array_equal(o.tau[0].view(np.int64), whole.tau[i].view(np.int64))


def test_oracle_V_g_never_increases_and_sampled_engine_stays_close(paper):
    """The continuous closed loop (theory) against the sampled simulator, 60 s of the case study."""
    from launch.inprocess import run_inprocess

    sc, _ = paper
    ctl = sc.controller()
    eta0 = np.array([s.eta0 for s in sc.ships])
    st = initial_state(ctl, eta0)
    steps = 6000
    Z, V = oracle_run(ctl, eta0, st.varpi_c, sc.b(), steps)
    assert np.diff(V, axis=0).max() <= 0.0  # measured: max increment -4e-6 (strictly decreasing)
    res = run_inprocess(sc, "oracle", lambda *a: None, steps=steps, progress=False)
    dev = np.hypot(*(res.eta[:, :, :2] - Z[:, :, :2]).transpose(2, 0, 1))
    # Zero-order hold of tau and Euler steps of b_hat, varpi_c: measured max 9.4 mm (during the
    # 60 N transient of ship 3), 1.2 mm at 60 s.
    assert dev.max() < 0.01
    assert dev[-1].max() < 0.002
