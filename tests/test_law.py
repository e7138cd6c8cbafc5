"""The guided law: exact alpha_dot, the Lyapunov identity (15), the manifold, the adaptation sign."""

import dataclasses

import msgspec
import numpy as np
import pytest
from conftest import ROOT, random_states
from oracle import closed_loop_derivative, law_at, oracle_run, stack

from fleet.law import Controller, ControllerState, guided_law, initial_state, split
from fleet.model import damping_times, mass_times

pytestmark = pytest.mark.timeout(120)  # pure numerics; the slowest (60 s of the closed loop) says its own


def _random_setup(paper, n=40, seed=0):
    sc, _ = paper
    rng = np.random.default_rng(seed)
    base = sc.controller()
    ctl = Controller(base.path, base.leader_speed, rng.uniform(-3, 3, (n, 2)), base.gains, base.model, base.dt)
    eta, nu = random_states(rng, n)
    varpi_1 = rng.uniform(-20, 20, n)
    st = ControllerState(split(rng.normal(size=(n, 3))), varpi_1 + rng.uniform(-3, 3, n), varpi_1)
    return ctl, st, eta, nu, rng


def _paper_start(sc):
    ctl = sc.controller()
    eta0 = np.array([s.eta0 for s in sc.ships])
    return ctl, eta0, initial_state(ctl, split(eta0))


def test_alpha_dot_is_the_derivative_along_the_trajectory(paper):
    ctl, st, eta, nu, _ = _random_setup(paper)
    out = guided_law(ctl, st, split(eta), split(nu))
    psi = eta[:, 2]
    p_dot = np.column_stack([np.cos(psi) * nu[:, 0] - np.sin(psi) * nu[:, 1],
                             np.sin(psi) * nu[:, 0] + np.cos(psi) * nu[:, 1], nu[:, 2]])

    def alpha_at(h):
        s = ControllerState(st.b_hat, st.varpi_c + h * out.varpi_c_dot, st.varpi_1 + h * out.varpi_1_dot)
        return stack(guided_law(ctl, s, split(eta + h * p_dot), split(nu)).alpha)

    h = 1e-6
    fd = (alpha_at(h) - alpha_at(-h)) / (2 * h)
    assert np.allclose(fd, stack(out.alpha_dot), rtol=1e-5, atol=1e-6)


def _eq15(ctl, out, nu):
    """The right-hand side of (15): -k_psi z_psi^2 - z_nu^T (D(nu) + K_nu) z_nu."""
    z_psi, z_nu = out.z_psi, stack(out.z_nu)
    K = np.array(ctl.gains.K_nu)
    Dz = stack(damping_times(ctl.model, *split(nu), *split(z_nu)))
    return -ctl.gains.k_psi * z_psi**2 - np.sum(z_nu * (Dz + z_nu @ K.T), axis=1)


def _V_full(ctl, z, b):
    """The CLF (7) at closed-loop states z (rows [eta, nu, b_hat, varpi_c, varpi_1]), written out
    here: (z_psi^2 + z_nu^T M z_nu + b~^T Gamma^-1 b~)/2 with the law's errors z_psi, z_nu."""
    out = law_at(ctl, z)
    z_nu = stack(out.z_nu)
    bt = z[:, 6:9] - b
    M, Gamma = ctl.model.M, np.array(ctl.gains.Gamma)
    return 0.5 * (out.z_psi**2 + np.einsum("ni,ij,nj->n", z_nu, M, z_nu)
                  + np.einsum("ni,ij,nj->n", bt, np.linalg.inv(Gamma), bt))


def test_V_g_dot_equals_15_at_random_states(paper):
    """(15) against the derivative of the CLF (7) taken numerically along the closed-loop flow:
    the plant's (1)-(2) driven by the law's tau, b_hat by (14), varpi_c by (33), varpi_1 by (5).
    Nothing of the law's own alpha_dot enters but through tau, so a wrong alpha_dot fails here."""
    ctl, st, eta, nu, rng = _random_setup(paper, seed=1)
    b = rng.normal(size=(len(eta), 3))
    z = np.concatenate([eta, nu, stack(st.b_hat), st.varpi_c[:, None], st.varpi_1[:, None]], axis=1)
    f = closed_loop_derivative(ctl, z, b)
    def V_dot_along(flow, h=1e-6):  # central difference, Richardson-extrapolated: O(h^4)
        d = [(_V_full(ctl, z + k * flow, b) - _V_full(ctl, z - k * flow, b)) / (2 * k) for k in (h, h / 2)]
        return (4 * d[1] - d[0]) / 3

    V_dot = V_dot_along(f)
    eq15 = _eq15(ctl, law_at(ctl, z), nu)
    assert np.allclose(V_dot, eq15, rtol=1e-6, atol=1e-6), np.abs(V_dot / eq15 - 1).max()
    assert np.all(eq15 <= 0)  # sym(D + K_nu) > 0 along these states
    # The check has teeth: with alpha_dot taken as zero in (13) the flow's V_dot is not (15).
    out = law_at(ctl, z)
    Ma = stack(mass_times(ctl.model, *out.alpha_dot))
    f0 = f.copy()
    f0[:, 3:6] -= np.linalg.solve(ctl.model.M, Ma.T).T  # tau without its M alpha_dot term
    assert np.all(np.abs(V_dot_along(f0) / eq15 - 1) > 1e-3)


def test_V_g_along_an_integrated_trajectory_falls_as_15_says(paper):
    """Increments of V_g (7) along the theory's closed loop (RK4 at dt) against (15) integrated over
    the same two steps by Simpson's rule: the CLF decreases by what the derivation says, not just
    monotonically."""
    sc, _ = paper
    ctl, eta0, st = _paper_start(sc)
    b = sc.b()
    Z, V = oracle_run(ctl, eta0, st.varpi_c, b, 400)
    dt = ctl.dt
    eq15 = np.array([_eq15(ctl, law_at(ctl, z), z[:, 3:6]) for z in Z])
    dV = V[2:] - V[:-2]
    simpson = dt / 3 * (eq15[:-2] + 4 * eq15[1:-1] + eq15[2:])
    err = np.abs(dV - simpson)
    # RK4 against Simpson, both O(dt^4): relative differences of a few 1e-6 here; a wrong tau is O(1).
    assert np.all(err <= 1e-4 * np.abs(dV) + 1e-12), (err / np.abs(dV)).max(axis=0)
    assert np.all(eq15 <= 0)


def test_control_loop_started_on_its_manifold_stays_there(paper):
    sc, _ = paper
    ctl, eta0, st = _paper_start(sc)
    # z_g(0) = 0: heading on psi_d, velocity on alpha, b_hat = b.
    eta0 = eta0.copy()
    eta0[:, 2] = guided_law(ctl, st, split(eta0), split(np.zeros((3, 3)))).psi_d
    st = initial_state(ctl, split(eta0))
    nu0 = stack(guided_law(ctl, st, split(eta0), split(np.zeros((3, 3)))).alpha)
    b = sc.b()
    Z, V = oracle_run(ctl, eta0, st.varpi_c, b, 500, nu0=nu0, b_hat0=np.tile(b, (3, 1)))
    outs = [law_at(ctl, z) for z in Z[::50]]
    assert max(np.abs(stack(o.z_nu)).max() for o in outs) < 1e-7
    assert max(np.abs(o.z_psi).max() for o in outs) < 1e-7
    assert np.abs(Z[:, :, 6:9] - b).max() < 1e-7
    assert V.max() < 1e-12


def test_adaptation_sign(paper):
    """b_hat_dot = +Gamma R z_nu cancels the cross term; the opposite sign makes V_g grow."""
    sc, _ = paper
    ctl, eta0, st = _paper_start(sc)
    b = sc.b()
    Z_right, V_right = oracle_run(ctl, eta0, st.varpi_c, b, 1500)
    Z_wrong, V_wrong = oracle_run(ctl, eta0, st.varpi_c, b, 1500, adapt_sign=-1.0)
    assert np.all(np.diff(V_right, axis=0) <= 1e-12)
    assert np.any(np.diff(V_wrong, axis=0) > 1e-3)
    err_wrong = np.abs(Z_wrong[-1, :, 6:9] - b).max()
    # Regression pins of the measured runs (after 15 s the wrong sign's estimate is 3.3 N off a 1 N
    # force, the right one's 1.0 N; V_g ends 6x to 48x higher); the physics is the V_g growth above.
    assert err_wrong > 2 * np.abs(b).max()  # runs away from b
    assert err_wrong > 2 * np.abs(Z_right[-1, :, 6:9] - b).max()
    assert np.all(V_wrong[-1] > 5 * V_right[-1])
    assert V_wrong[-1, 1] > V_wrong[0, 1]  # ship 2 starts near its slot: V_g grows above its start


def test_initial_collaborator_is_the_projection_of_the_mediator(paper):
    sc, _ = paper
    ctl, eta0, st = _paper_start(sc)
    assert st.varpi_c == pytest.approx([-0.5903, -3.0465, -2.5498], abs=1e-4)  # docs/guided-law.md section 6
    out = guided_law(ctl, st, split(eta0), split(np.zeros((3, 3))))
    assert np.abs(out.s_tilde).max() < 1e-9
    assert np.abs(out.z_psi - np.array([-0.485, 0.0, 0.515])).max() < 2e-3
    # Not naively at the leader: that would ask for a collaborator speed of hundreds of m/s.
    naive = guided_law(ctl, ControllerState(st.b_hat, st.varpi_1.copy(), st.varpi_1), split(eta0),
                       split(np.zeros((3, 3))))
    assert np.abs(naive.varpi_c_dot).max() > 100 * np.abs(out.varpi_c_dot).max()
    # one vessel alone, on floats, finds the same collaborator
    for i, sid in enumerate(sc.ship_ids):
        one = initial_state(sc.controller_of(sid), tuple(eta0[i]))
        assert one.varpi_c == pytest.approx(st.varpi_c[i], abs=1e-12)


def test_float_path_and_array_path_are_the_same_law(paper):
    """One vessel on floats and the same vessel in a numpy batch: bit for bit (fleet.num takes the
    transcendental functions from libm for arrays too); rows never depend on each other."""
    ctl, st, eta, nu, _ = _random_setup(paper, n=12, seed=4)
    whole = guided_law(ctl, st, split(eta), split(nu))
    for i in range(12):
        one = Controller(ctl.path, ctl.leader_speed, tuple(ctl.slot[i]), ctl.gains, ctl.model, ctl.dt)
        s1 = ControllerState(tuple(float(c[i]) for c in st.b_hat), float(st.varpi_c[i]), float(st.varpi_1[i]))
        o = guided_law(one, s1, tuple(eta[i].tolist()), tuple(nu[i].tolist()))
        assert np.array_equal(np.array(o.tau).view(np.int64), stack(whole.tau)[i].view(np.int64))
        assert np.array_equal(np.array(o.alpha_dot).view(np.int64), stack(whole.alpha_dot)[i].view(np.int64))
        sub = Controller(ctl.path, ctl.leader_speed, ctl.slot[i:i + 1], ctl.gains, ctl.model, ctl.dt)
        s2 = ControllerState(tuple(c[i:i + 1] for c in st.b_hat), st.varpi_c[i:i + 1], st.varpi_1[i:i + 1])
        o2 = guided_law(sub, s2, split(eta[i:i + 1]), split(nu[i:i + 1]))
        assert np.array_equal(stack(o2.tau)[0].view(np.int64), stack(whole.tau)[i].view(np.int64))


@pytest.mark.timeout(300)
def test_oracle_V_g_never_increases_and_sampled_engine_stays_close(paper):
    """The continuous closed loop (theory) against the sampled simulator, 60 s of the case study."""
    from launch.inprocess import run_inprocess

    sc, _ = paper
    ctl, eta0, st = _paper_start(sc)
    steps = 6000
    Z, V = oracle_run(ctl, eta0, st.varpi_c, sc.b(), steps)
    assert np.diff(V, axis=0).max() <= 0.0  # measured: max increment -4e-6 (strictly decreasing)
    res = run_inprocess(sc, "oracle", lambda *a: None, steps=steps, progress=False)
    dev = np.hypot(*(res.eta[:, :, :2] - Z[:, :, :2]).transpose(2, 0, 1))
    # Regression pins: zero-order hold of tau and Euler steps of b_hat, varpi_c put the sampled run
    # at most 9.4 mm off the continuous one (measured, during the 60 N transient of ship 3) and
    # 1.2 mm at 60 s. The physics beside them: V_g (7) of the theory's loop never increases (above),
    # and (15) holds along it step by step (test_V_g_along_an_integrated_trajectory_falls_as_15_says).
    assert dev.max() < 0.01
    assert dev[-1].max() < 0.002


@pytest.mark.parametrize("name", ["paper", "line", "circle", "waypoints", "ten_ships", "hundred_ships"])
def test_fleet_evaluated_together_answers_as_each_vessel_alone(name):
    """The in-process engine's FleetBatch (the law once per step on arrays, one row per ship) against
    VesselCore (each vessel's own controller on floats, as a vessel process runs it), along 300 steps
    of a closed loop: every command and guidance message encodes to the same bytes."""
    from fleet import messages as m
    from fleet.scenario_toml import load_scenario
    from fleet.vessel import FleetBatch, VesselCore
    from plant.core import PlantCore

    sc, _ = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    plant = PlantCore(sc)
    batch, alone = FleetBatch(sc, sc.ship_ids), VesselCore(sc, sc.ship_ids)
    batch.alone = None  # arrays at every fleet size (small fleets would take the float path)
    for _ in range(300):
        tau, cmds_b, guid_b = batch.answer(plant.states(), plant.x)
        cmds_a, guid_a = alone.answer(plant.states())
        assert [m.encode(c) for c in cmds_b] == [m.encode(c) for c in cmds_a]
        assert [m.encode(g) for g in guid_b] == [m.encode(g) for g in guid_a]
        assert np.array_equal(tau, np.array([c.tau for c in cmds_a]))
        plant.tau[:] = tau
        plant.advance()
    assert np.abs(plant.tau).max() > 0.0  # the loop was closed, not idle


@pytest.mark.parametrize("name", ["line", "sinusoid", "sinusoid-tilted", "circle", "circle-ccw", "waypoints"])
def test_leader_moves_at_U_1_along_every_path_kind(paper, name):
    """(5): |p'(varpi_1)| varpi_1_dot = U_1, in the law's output and along the leader's RK4 steps:
    the arc length between two steps (by quadrature) is U_1 dt, and the whole track agrees with the
    leader solved independently as arc length U_1 t."""
    from oracle import leader_by_arc_length
    from test_paths import PATHS

    from fleet.law import leader_at_step, leader_step
    from fleet.paths import path_speed

    sc, _ = paper
    base = sc.controller()
    path = PATHS[name]
    U_1 = 0.3
    ctl = Controller(path, U_1, base.slot, base.gains, base.model, base.dt, varpi_1_0=1.5)
    rng = np.random.default_rng(11)
    eta, nu = random_states(rng, 3)
    w = np.array([1.5, 7.0, 22.0])
    st = ControllerState(split(np.zeros((3, 3))), w + 0.5, w)
    out = guided_law(ctl, st, split(eta), split(nu))
    assert np.allclose(path_speed(path.jet(w)) * out.varpi_1_dot, U_1, rtol=1e-13, atol=0)
    # one RK4 step of the leader covers U_1 dt of arc length
    w1 = leader_step(ctl, w)
    from oracle import _gauss_arc

    assert np.allclose(_gauss_arc(path, w, w1), U_1 * ctl.dt, rtol=1e-9, atol=0)
    # 60 s of steps against the independent leader
    steps = 6000
    one = Controller(path, U_1, (0.0, 0.0), base.gains, base.model, base.dt, varpi_1_0=1.5)
    track = leader_at_step(one, steps)
    want = leader_by_arc_length(path, U_1, 1.5, np.array([steps * ctl.dt]))[0]
    assert track == pytest.approx(want, abs=1e-8)


def test_controller_step_advances_its_states_by_euler_and_the_leader_by_rk4(paper):
    """The sampled scheme: b_hat and varpi_c by one forward-Euler step of eq. (14) and eq. (33),
    varpi_1 by one RK4 step of eq. (5); tau is the law's at the sample."""
    from fleet.law import controller_step, leader_step

    ctl, st, eta, nu, _ = _random_setup(paper, n=5, seed=9)
    out = guided_law(ctl, st, split(eta), split(nu))
    tau, out2, nxt = controller_step(ctl, st, split(eta), split(nu))
    dt = ctl.dt
    assert np.array_equal(stack(tau), stack(out.tau)) and np.array_equal(stack(out2.tau), stack(out.tau))
    assert np.allclose(stack(nxt.b_hat), stack(st.b_hat) + dt * stack(out.b_hat_dot), rtol=0, atol=1e-15)
    assert np.allclose(nxt.varpi_c, st.varpi_c + dt * out.varpi_c_dot, rtol=0, atol=1e-13)
    assert np.array_equal(nxt.varpi_1, leader_step(ctl, st.varpi_1))


def test_controller_step_with_a_leader_on_the_network(paper):
    """With the leader's speed U and rate U_dot given (strategic path following): varpi_1 moves at
    U/|p'| by eq. (5), with |p'| = sqrt(1 + cos(0.1 w)^2) of the paper's x = 10 sin(0.1 w), y = w;
    alpha_dot is the derivative of alpha along the flow with U growing at U_dot; and varpi_1 goes
    where the caller says, not where the vessel's own RK4 of U_1 would take it."""
    from fleet.law import controller_step

    ctl, st, eta, nu, rng = _random_setup(paper, n=6, seed=11)
    U, U_dot = rng.uniform(0.05, 0.25, 6), np.array([0.0, 1.0, -0.07, 0.04, 0.0, 1.0])  # 0 and 1 exactly too
    nxt_1 = st.varpi_1 + rng.uniform(0.01, 0.02, 6)
    tau, out, nxt = controller_step(ctl, st, split(eta), split(nu), U, U_dot, nxt_1)
    assert np.allclose(out.varpi_1_dot, U / np.sqrt(1.0 + np.cos(0.1 * st.varpi_1) ** 2), rtol=1e-13, atol=0)
    assert np.array_equal(nxt.varpi_1, nxt_1)
    assert np.allclose(nxt.varpi_c, st.varpi_c + ctl.dt * out.varpi_c_dot, rtol=0, atol=1e-13)
    psi = eta[:, 2]
    p_dot = np.column_stack([np.cos(psi) * nu[:, 0] - np.sin(psi) * nu[:, 1],
                             np.sin(psi) * nu[:, 0] + np.cos(psi) * nu[:, 1], nu[:, 2]])

    def alpha_at(h):
        s = ControllerState(st.b_hat, st.varpi_c + h * out.varpi_c_dot, st.varpi_1 + h * out.varpi_1_dot)
        return stack(controller_step(ctl, s, split(eta + h * p_dot), split(nu), U + h * U_dot, U_dot)[1].alpha)

    h = 1e-6
    fd = (alpha_at(h) - alpha_at(-h)) / (2 * h)
    assert np.allclose(fd, stack(out.alpha_dot), rtol=1e-5, atol=1e-6)
    assert np.array_equal(stack(tau), stack(out.tau))
    # one vessel on floats, as a vessel process runs it: the same bits as its row of the arrays
    for i in range(6):
        one = Controller(ctl.path, ctl.leader_speed, tuple(ctl.slot[i]), ctl.gains, ctl.model, ctl.dt)
        s1 = ControllerState(tuple(float(c[i]) for c in st.b_hat), float(st.varpi_c[i]), float(st.varpi_1[i]))
        t1, o1, n1 = controller_step(one, s1, tuple(eta[i].tolist()), tuple(nu[i].tolist()), float(U[i]),
                                     float(U_dot[i]), float(nxt_1[i]))
        assert np.array_equal(np.array(o1.alpha_dot), stack(out.alpha_dot)[i]), i
        assert np.array_equal(np.array(t1), stack(tau)[i]) and n1.varpi_1 == nxt_1[i], i


def test_full_clf_with_a_non_identity_gamma(paper):
    """lyapunov_g (7) against the quadratic form written out, with a Gamma that is not I."""
    from oracle import lyapunov_g

    from fleet.law import Gains
    from fleet.metrics import full_clf

    ctl, st, eta, nu, rng = _random_setup(paper, n=6, seed=5)
    g = ctl.gains
    Gamma = np.array([[2.0, 0.3, 0.0], [0.3, 1.5, 0.2], [0.0, 0.2, 0.7]])
    gains = Gains(g.k_psi, g.K_nu, Gamma, g.gamma, g.delta_e, g.delta_omega, g.sigma)
    ctl = Controller(ctl.path, ctl.leader_speed, ctl.slot, gains, ctl.model, ctl.dt)
    b = (0.4, -1.1, 0.25)
    out = guided_law(ctl, st, split(eta), split(nu))
    z_nu = stack(out.z_nu)
    bt = stack(st.b_hat) - np.array(b)
    want = 0.5 * (out.z_psi**2 + np.einsum("ni,ij,nj->n", z_nu, ctl.model.M, z_nu)
                  + np.einsum("ni,ij,nj->n", bt, np.linalg.inv(Gamma), bt))
    assert np.allclose(lyapunov_g(ctl, out, st.b_hat, b), want, rtol=1e-12, atol=0)
    # the replay's and the report's V: the same form from the scenario's Gamma and the reported V_g
    spec = paper[0]
    sc = msgspec.structs.replace(spec, gains=msgspec.structs.replace(spec.gains, Gamma=tuple(map(tuple, Gamma))))
    assert np.allclose(full_clf(sc, out.V_g, stack(st.b_hat), np.tile(b, (6, 1))), want, rtol=1e-12, atol=0)
    assert np.allclose(out.V_g, 0.5 * (out.z_psi**2 + np.einsum("ni,ij,nj->n", z_nu, ctl.model.M, z_nu)),
                       rtol=1e-12, atol=0)


def test_split_and_stack_are_inverse_and_stack_takes_one_vessels_floats():
    from oracle import stack as stk

    a = np.arange(12.0).reshape(4, 3)
    assert np.array_equal(stk(split(a)), a)
    assert np.array_equal(stk((1.0, 2.0, 3.0)), [1.0, 2.0, 3.0])


def test_collaborator_on_a_small_circle_is_the_nearest_point_next_to_near(paper):
    """Outside a circle of 0.25 m radius the abeam points (s~ = 0) are where the line through the
    centre and the mediator meets the circle: the near side (|e~| = 2.75 m) and the far side
    (3.25 m), half a circumference (0.79 m) apart in w. The collaborator of a zero slot is the near
    side's point closest to `near`, at w = R (angle - start) + k 2 pi R; both sides' roots lie
    within 0.9 m of `near` here, so the scan must be finer than that to tell them apart."""
    from fleet.law import project_collaborator
    from fleet.paths import Circle

    sc, _ = paper
    base = sc.controller_of(1)
    R, start, angle = 0.25, 0.3, 1.1
    ctl = Controller(Circle((2.0, -1.0), R, start, True), base.leader_speed, (0.0, 0.0), base.gains, base.model,
                     base.dt)
    px, py = 2.0 + 3.0 * np.cos(angle), -1.0 + 3.0 * np.sin(angle)  # 3 m from the centre, at `angle`
    want = R * (angle - start) + 5 * 2 * np.pi * R
    for near in (want - 0.1, want - 0.2, want + 0.15, want + 0.5):  # + 0.5: a far-side root is closer
        assert project_collaborator(ctl, px, py, near) == pytest.approx(want, abs=1e-9), near
    # A slot 3 m out: the far side (e = +3.25 m there, the near side -2.75 m) is now the better one.
    out = Controller(ctl.path, ctl.leader_speed, (0.0, 3.0), ctl.gains, ctl.model, ctl.dt)
    far = want + np.pi * R
    for near in (far - 0.1, far + 0.2):
        assert project_collaborator(out, px, py, near) == pytest.approx(far, abs=1e-9), near


def test_collaborator_is_found_up_to_both_ends_of_the_scan(paper):
    """project_collaborator scans [near - span, near + span]: on a line due north from the origin the
    point abeam of (x, y) is w = x exactly, found however close x is to either end of the window."""
    from fleet.law import project_collaborator
    from fleet.paths import StraightLine

    sc, _ = paper
    base = sc.controller_of(1)
    ctl = Controller(StraightLine((0.0, 0.0), 0.0), base.leader_speed, (0.0, 0.0), base.gains, base.model, base.dt)
    for x in (59.97, 59.999, -59.97, -59.999, 0.013):
        assert project_collaborator(ctl, x, 2.5, 0.0) == pytest.approx(x, abs=1e-9), x
    # Nothing abeam within the window: the grid point nearest to abeam, its end (w = 60, not beyond).
    assert project_collaborator(ctl, 100.0, 2.5, 0.0) == pytest.approx(60.0, abs=1e-9)
    assert project_collaborator(ctl, -100.0, 2.5, 0.0) == pytest.approx(-60.0, abs=1e-9)


def test_catch_up_ratio_behind_level_and_ahead(paper):
    """rho = U_ref/U with U_ref = U_1 for a member behind (omega~ < 0), so rho_dot = d/dt (U_1/U) =
    -U_1 U_dot / U^2; level (omega~ = 0) or ahead, rho = 1 exactly and no rho_dot term; behind with the
    leader at U_1 and steady, rho = 1 and no term either. Floats and arrays alike."""
    from fleet.law import catch_up_ratio

    sc, _ = paper
    ctl = dataclasses.replace(sc.controller_of(1), catch_up=True)
    U_1 = ctl.leader_speed
    cases = [(-0.5, 0.1, 0.02), (-0.5, U_1, 0.03), (-2.0, 0.4, -0.05), (0.0, 0.1, 0.02), (0.3, 0.1, 0.02),
             (0.999, 0.1, 0.02), (-0.5, U_1, 0.0), (-0.5, 0.1, 0.0)]
    want = [(U_1 / U, -U_1 * Ud / U**2) if om < 0 and (U != U_1 or Ud != 0) else (1.0, None) for om, U, Ud in cases]
    for (om, U, Ud), (rho, rho_dot) in zip(cases, want, strict=True):
        got = catch_up_ratio(ctl, om, U, Ud)
        assert got[0] == pytest.approx(rho, rel=1e-15), (om, U, Ud)
        assert (got[1] is None) if rho_dot is None else got[1] == pytest.approx(rho_dot, rel=1e-14), (om, U, Ud)
    arr = [np.array(c) for c in zip(*cases, strict=True)]
    rho, rho_dot = catch_up_ratio(ctl, *arr)
    assert np.allclose(rho, [w[0] for w in want], rtol=1e-15, atol=0)
    assert np.allclose(rho_dot, [0.0 if w[1] is None else w[1] for w in want], rtol=1e-14, atol=0)


def test_hold_adaptation_undoes_the_update_of_saturated_steps_only(paper):
    """Conditional integration: b_hat goes back to its value before the step where the plant clipped
    any axis over that step, and only there (one vessel's three flags, or one row per vessel); with
    anti-windup off nothing is ever undone."""
    from fleet.law import hold_adaptation

    sc, _ = paper
    on = dataclasses.replace(sc.controller_of(1), anti_windup=True)
    off = sc.controller_of(1)
    st = ControllerState((1.0, 2.0, 3.0), 0.5, 0.25)
    before = (7.0, 8.0, 9.0)
    for axis in range(3):
        flags = [False, False, False]
        flags[axis] = True
        assert hold_adaptation(on, st, before, flags) == ControllerState(before, 0.5, 0.25)
        assert hold_adaptation(off, st, before, flags) == st
    assert hold_adaptation(on, st, before, [False, False, False]) == st
    many_on = dataclasses.replace(sc.controller([1, 2, 3]), anti_windup=True)
    rows = ControllerState(tuple(np.array([1.0, 2.0, 3.0]) + k for k in range(3)), np.zeros(3), np.ones(3))
    prev = tuple(np.array([7.0, 8.0, 9.0]) + k for k in range(3))
    got = hold_adaptation(many_on, rows, prev, [[False, False, False], [False, False, True], [True, True, False]])
    assert [c.tolist() for c in got.b_hat] == [[1.0, 8.0, 9.0], [2.0, 9.0, 10.0], [3.0, 10.0, 11.0]]
    assert got.varpi_c is rows.varpi_c and got.varpi_1 is rows.varpi_1
    assert hold_adaptation(many_on, rows, prev, np.zeros((3, 3), dtype=bool)) == rows
    assert hold_adaptation(sc.controller([1, 2, 3]), rows, prev, np.ones((3, 3), dtype=bool)) == rows


def test_synchronization_with_other_gains_and_the_catch_up(paper):
    """(50)-(52) written out with Delta_omega = 2.5 and sigma = 0.6 (the paper's gains of 1 hide a
    square taken as a ratio): U_dm = |p'(varpi_c)|/|p'(varpi_1)| (U - sigma U_ref omega~/sqrt(omega~^2 +
    Delta_omega^2)), U_ref = U_1 behind with the catch-up, U level or ahead; alpha_dot is still the
    derivative of alpha along the flow with U growing at U_dot."""
    from fleet.law import Gains

    ctl, st, eta, nu, rng = _random_setup(paper, n=12, seed=21)
    g = ctl.gains
    gains = Gains(g.k_psi, g.K_nu, g.Gamma, g.gamma, 2.0, 2.5, 0.6)  # Delta_e~ = 2 in (31) too
    ctl = Controller(ctl.path, ctl.leader_speed, ctl.slot, gains, ctl.model, ctl.dt, catch_up=True)
    U, U_dot = rng.uniform(0.05, 0.25, 12), rng.uniform(-0.1, 0.1, 12)
    out = guided_law(ctl, st, split(eta), split(nu), U, U_dot)
    om = st.varpi_c - st.varpi_1
    assert (om < 0).any() and (om > 0).any()
    U_ref = np.where(om < 0, ctl.leader_speed, U)

    def speed(w):  # |p'| of x = 10 sin(0.1 w), y = w
        return np.sqrt(1.0 + np.cos(0.1 * w) ** 2)

    want = speed(st.varpi_c) / speed(st.varpi_1) * (U - 0.6 * U_ref * om / np.sqrt(om**2 + 2.5**2))
    assert np.allclose(out.U_dm, want, rtol=1e-12, atol=0)
    psi = eta[:, 2]
    p_dot = np.column_stack([np.cos(psi) * nu[:, 0] - np.sin(psi) * nu[:, 1],
                             np.sin(psi) * nu[:, 0] + np.cos(psi) * nu[:, 1], nu[:, 2]])

    def alpha_at(h):
        s = ControllerState(st.b_hat, st.varpi_c + h * out.varpi_c_dot, st.varpi_1 + h * out.varpi_1_dot)
        return stack(guided_law(ctl, s, split(eta + h * p_dot), split(nu), U + h * U_dot, U_dot).alpha)

    h = 1e-6
    assert np.allclose((alpha_at(h) - alpha_at(-h)) / (2 * h), stack(out.alpha_dot), rtol=1e-5, atol=1e-6)
    # the paper's leader (U = U_1 for ever, no catch-up): the same formula with U_ref = U = U_1
    plain = Controller(ctl.path, ctl.leader_speed, ctl.slot, gains, ctl.model, ctl.dt)
    U_1 = ctl.leader_speed
    want = speed(st.varpi_c) / speed(st.varpi_1) * U_1 * (1 - 0.6 * om / np.sqrt(om**2 + 2.5**2))
    assert np.allclose(guided_law(plain, st, split(eta), split(nu)).U_dm, want, rtol=1e-12, atol=0)
    # a leader on the network without the catch-up: U_ref = U, behind too
    want = speed(st.varpi_c) / speed(st.varpi_1) * U * (1 - 0.6 * om / np.sqrt(om**2 + 2.5**2))
    assert np.allclose(guided_law(plain, st, split(eta), split(nu), U, U_dot).U_dm, want, rtol=1e-12, atol=0)


def test_gains_are_taken_as_nested_tuples_of_floats(paper):
    """K_nu and Gamma given as arrays are kept as rows of Python floats, so a vessel's law runs on
    floats alone and its tau is three Python floats."""
    from fleet.law import Gains

    sc, _ = paper
    base = sc.controller_of(1)
    g = base.gains
    gains = Gains(g.k_psi, np.diag([10, 10, 10]), np.eye(3, dtype=int), g.gamma, g.delta_e, g.delta_omega, g.sigma)
    for m in (gains.K_nu, gains.Gamma):
        assert type(m) is tuple and all(type(r) is tuple and all(type(x) is float for x in r) for r in m)
    assert gains.K_nu == ((10.0, 0.0, 0.0), (0.0, 10.0, 0.0), (0.0, 0.0, 10.0))
    assert gains.Gamma == ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
