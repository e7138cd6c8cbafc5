"""The underactuated law's pieces at single states, against the design's formulas written out here."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fleetrun import ROOT

from fleet import law_underactuated as ua
from fleet.law import ControllerState, guided_law
from fleet.model import CYBERSHIP_II, OTTER
from fleet.scenario_toml import load_scenario

CASE = ROOT / "scenarios" / "otter" / "sinusoid_force_{}.toml"


def controller(heading: str = "course_minus_sideslip", ship: int = 1):
    sc, _ = load_scenario(str(CASE).format(heading))
    return sc, sc.controller_of(ship)


def a_state(ctl, rng, near: bool = True):
    eta = (rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-math.pi, math.pi))
    nu = (rng.uniform(0.2, 0.8), rng.uniform(-0.1, 0.1), rng.uniform(-0.2, 0.2))
    st = ua.UnderactuatedState((rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-1, 1)), rng.uniform(-2, 2),
                               rng.uniform(-2, 2), eta[2] + rng.uniform(-0.3, 0.3), rng.uniform(-0.1, 0.1),
                               rng.uniform(-50, 50), rng.uniform(-0.3, 0.3))
    return eta, nu, st


def test_sideslip_is_the_velocitys_angle_off_the_bow_kept_finite_near_rest():
    assert ua.sideslip(1.0, 1.0, 0.1) == pytest.approx(math.pi / 4)
    assert ua.sideslip(0.5, -0.1, 0.1) == pytest.approx(math.atan(-0.2))
    assert ua.sideslip(0.0, 0.1, 0.1) == pytest.approx(math.pi / 4)  # u below u_min counts as u_min
    assert ua.sideslip(-1.0, 0.1, 0.1) == pytest.approx(math.pi / 4)


def test_alos_estimate_rate_and_its_projection():
    g = ua.UnderactuatedGains(heading="alos")
    De = 2.0
    for e in (-10.0, -0.5, 0.3, 4.0):
        assert ua.alos_rate(g, De, e, 0.0) == pytest.approx(0.05 * De * e / math.sqrt(De * De + e * e))
    assert ua.alos_rate(g, De, 3.0, 0.35) == 0.0 and ua.alos_rate(g, De, -3.0, -0.4) == 0.0  # held at the bound
    assert ua.alos_rate(g, De, -3.0, 0.35) < 0.0 and ua.alos_rate(g, De, 3.0, -0.4) > 0.0  # free to come back
    assert ua.alos_rate(g, De, 3.0, 0.3499) > 0.0


def test_sway_yaw_constants_eliminate_v_dot():
    for p in (OTTER, CYBERSHIP_II):
        M = p.M
        m_r, lam = ua.sway_yaw_constants(p)
        # any (f_Y, tau_N + f_N): the solved r_dot of the sway and yaw rows is (tau_N + f_N - lambda f_Y) / m_r
        for fY, fN in ((1.0, 0.0), (0.0, 1.0), (3.0, -2.0)):
            r_dot = np.linalg.solve(M[1:, 1:], [fY, fN])[1]
            assert m_r * r_dot == pytest.approx(fN - lam * fY, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("heading", ["course", "course_minus_sideslip", "alos"])
def test_heading_command_and_the_filter(heading):
    sc, ctl = controller(heading if heading != "course" else "course")
    rng = np.random.default_rng(3)
    for _ in range(20):
        eta, nu, st = a_state(ctl, rng)
        out = ua.underactuated_law(ctl, st, eta, nu)
        # alpha_v^I from the fully actuated law's body-frame alpha (same guidance), rotated to earth
        full = guided_law(ctl, ControllerState(st.b_hat, st.varpi_c, st.varpi_1), eta, nu)
        c, s = math.cos(eta[2]), math.sin(eta[2])
        au, av = full.alpha[0], full.alpha[1]
        ax, ay = c * au - s * av, s * au + c * av
        chi_d = math.atan2(ay, ax)
        assert out.chi_d == pytest.approx(chi_d, abs=1e-12) and out.U_d == pytest.approx(math.hypot(ax, ay))
        beta = math.atan2(nu[1], max(nu[0], 0.1))
        want = {"course": chi_d, "course_minus_sideslip": chi_d - beta, "alos": chi_d - st.beta_hat}[heading]
        assert out.psi_cmd == pytest.approx(want, abs=1e-12)
        assert out.sideslip == pytest.approx(beta)
        # chi_d_dot by the chain rule of atan2 on the fully actuated law's exact alpha_dot
        aud, avd = full.alpha_dot[0], full.alpha_dot[1]
        r = nu[2]
        ax_dot = c * (aud - r * av) - s * (avd + r * au)
        ay_dot = s * (aud - r * av) + c * (avd + r * au)
        chi_d_dot = (ax * ay_dot - ay * ax_dot) / (ax * ax + ay * ay)
        rho = chi_d_dot - (out.beta_hat_dot if heading == "alos" else 0.0)
        psi_err = math.remainder(want - st.psi_f, 2 * math.pi)
        assert out.r_f_dot == pytest.approx(psi_err + 2.0 * (rho - st.r_f), rel=1e-9, abs=1e-12)
        assert out.psi_f_dot == st.r_f
        assert out.psi_d == st.psi_f and out.z_psi == pytest.approx(math.remainder(eta[2] - st.psi_f, 2 * math.pi))
        assert (out.beta_hat_dot != 0.0) == (heading == "alos")


def test_the_law_asks_only_for_what_the_propellers_make_and_freezes_b_hat_when_clipped():
    sc, ctl = controller()
    pr = OTTER.propellers
    rng = np.random.default_rng(5)
    seen = {True: 0, False: 0}
    for i in range(200):
        eta, nu, st = a_state(ctl, rng)
        if i % 2:
            eta, nu, st = near_slot(ctl, rng)
        out = ua.underactuated_law(ctl, st, eta, nu)
        tp, ts = out.thrust
        assert pr.thrust_min <= tp <= pr.thrust_max and pr.thrust_min <= ts <= pr.thrust_max
        assert out.tau == (tp + ts, 0.0, pr.arm * (tp - ts))
        seen[out.clipped] += 1
        if out.clipped:
            assert out.b_hat_dot == (0.0, 0.0, 0.0)
        else:
            M = OTTER.M
            m_r, lam = ua.sway_yaw_constants(OTTER)
            z_u, z_r, z_w = out.z_nu[0], out.z_nu[2], out.z_w
            q = np.array([z_u, z_w / M[1, 1] - lam * z_r, z_r])
            c, s = math.cos(eta[2]), math.sin(eta[2])
            want = 25.0 * np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ q
            assert np.allclose(out.b_hat_dot, want, rtol=1e-12, atol=1e-12)
            assert z_w == pytest.approx(M[1, 1] * nu[1] + M[1, 2] * nu[2] - st.w_hat)
    assert seen[True] and seen[False]


def test_a_fully_actuated_hull_runs_the_underactuated_law_with_no_sway_force():
    text = (ROOT / "scenarios" / "otter" / "line_calm_course_minus_sideslip.toml").read_text()
    text = text.replace('model = "otter"', 'model = "cybership2"\ncontroller = "guided_underactuated"')
    from fleet.scenario_toml import parse_scenario
    from launch.inprocess import run_inprocess

    sc = parse_scenario(text.replace("duration = 200.0", "duration = 5.0"))
    assert all(sc.controller_kind(i) == "guided_underactuated" for i in sc.ship_ids)
    res = run_inprocess(sc, "cs2-under", lambda *a: None, progress=False)
    assert np.all(res.tau[:, :, 1] == 0.0) and np.abs(res.tau[:, :, [0, 2]]).max() > 0.0


def near_slot(ctl, rng):
    """A state near its slot, moving as asked, with a disturbance estimate: the propellers unclipped."""
    eta, nu, st = a_state(ctl, rng)
    st = st._replace(varpi_c=ua.initial_state(ctl, eta, nu, varpi_1=st.varpi_1).varpi_c, r_f=0.01,
                     b_hat=(1.0, -1.0, 0.0), w_hat=OTTER.M[1, 1] * nu[1] + OTTER.M[1, 2] * nu[2])
    psi = ua.underactuated_law(ctl, st, eta, nu).psi_cmd  # heading along the command, the filter close by
    eta, st = (eta[0], eta[1], psi), st._replace(psi_f=psi + 0.02)
    z = ua.underactuated_law(ctl, st, eta, nu).z_nu
    return eta, (nu[0] - z[0], nu[1], nu[2] - z[2]), st


def test_initial_state_and_one_sampled_step():
    from fleet.law import leader_at_step, leader_step

    sc, ctl = controller("alos")
    s0 = sc.ship(1)
    st = ua.initial_state(ctl, s0.eta0, (0.2, 0.05, 0.01))
    M = OTTER.M
    assert st.psi_f == s0.eta0[2] and st.r_f == 0.0 and st.b_hat == (0.0, 0.0, 0.0) and st.beta_hat == 0.0
    assert st.w_hat == pytest.approx(M[1, 1] * 0.05 + M[1, 2] * 0.01)
    assert st.varpi_1 == sc.leader.varpi0  # a vessel starting at step 0: the leader where it starts
    assert ua.initial_state(ctl, s0.eta0, (0.0,) * 3, 250).varpi_1 == leader_at_step(ctl, 250)
    assert ua.initial_state(ctl, s0.eta0, (0.0,) * 3, 250, varpi_1=7.5).varpi_1 == 7.5  # the leader's own copy
    rng = np.random.default_rng(11)
    dt = sc.timing.dt
    for _ in range(10):
        eta, nu, st = near_slot(ctl, rng)
        tau, out, nxt = ua.controller_step(ctl, st, eta, nu)
        assert not out.clipped and out.beta_hat_dot != 0.0
        assert all(d != 0.0 for d in out.b_hat_dot[:2]) and out.psi_f_dot != 0.0
        assert nxt.psi_f == st.psi_f + dt * out.psi_f_dot and nxt.r_f == st.r_f + dt * out.r_f_dot
        assert nxt.w_hat == st.w_hat + dt * out.w_hat_dot and nxt.varpi_c == st.varpi_c + dt * out.varpi_c_dot
        assert nxt.beta_hat == st.beta_hat + dt * out.beta_hat_dot
        assert nxt.b_hat == tuple(b + dt * d for b, d in zip(st.b_hat, out.b_hat_dot, strict=True))
        assert nxt.varpi_1 == leader_step(ctl, st.varpi_1)
        assert tau == out.tau
        assert ua.controller_step(ctl, st, eta, nu, varpi_1_next=3.25)[2].varpi_1 == 3.25
        # a leader on the network: its speed and rate reach the law
        U, U_dot = 0.4, -0.01
        assert ua.controller_step(ctl, st, eta, nu, U, U_dot)[1] == ua.underactuated_law(ctl, st, eta, nu, U, U_dot)
        assert ua.controller_step(ctl, st, eta, nu, U, U_dot)[0] != tau


def test_filter_gains_telemetry_and_the_leader_on_the_network():
    """Non-default omega_f, zeta_f in the filter; the telemetry against the fully actuated law's
    guidance and the design's V; a leader's U reaching the guidance."""
    import dataclasses

    sc, ctl = controller()
    ctl = dataclasses.replace(ctl, ua=dataclasses.replace(ctl.ua, omega_f=1.7, zeta_f=0.6))
    rng = np.random.default_rng(8)
    M = OTTER.M
    m_r, _ = ua.sway_yaw_constants(OTTER)
    for U, U_dot in ((None, None), (0.4, -0.01)):
        for _ in range(5):
            eta, nu, st = near_slot(ctl, rng)
            out = ua.underactuated_law(ctl, st, eta, nu, U, U_dot)
            full = guided_law(ctl, ControllerState(st.b_hat, st.varpi_c, st.varpi_1), eta, nu, U, U_dot)
            assert (out.s_tilde, out.e_tilde, out.omega_tilde, out.U_dm) == (full.s_tilde, full.e_tilde,
                                                                            full.omega_tilde, full.U_dm)
            assert out.z_nu[1] == pytest.approx(full.z_nu[1], abs=1e-12)  # v - alpha_v
            err = math.remainder(out.psi_cmd - st.psi_f, 2 * math.pi)
            c, s = math.cos(eta[2]), math.sin(eta[2])
            au, av = full.alpha[0], full.alpha[1]
            aud, avd, r = full.alpha_dot[0], full.alpha_dot[1], nu[2]
            ax, ay = c * au - s * av, s * au + c * av
            axd, ayd = c * (aud - r * av) - s * (avd + r * au), s * (aud - r * av) + c * (avd + r * au)
            rho = (ax * ayd - ay * axd) / (ax * ax + ay * ay)
            assert out.r_f_dot == pytest.approx(1.7 ** 2 * err + 2 * 0.6 * 1.7 * (rho - st.r_f), rel=1e-9, abs=1e-12)
            z_psi, z_u, z_r, z_w = out.z_psi, out.z_nu[0], out.z_nu[2], out.z_w
            V = 0.5 * (z_psi ** 2 + M[0, 0] * z_u ** 2 + m_r * z_r ** 2 + z_w ** 2 / M[1, 1])
            assert out.V_g == pytest.approx(V, rel=1e-12)
    # a vessel's constants carried over whole
    pf = parse_pf()
    for sid in pf.ship_ids:
        u = pf.controller_of(sid)
        assert isinstance(u, ua.UnderactuatedController)
        assert u.catch_up is True and u.anti_windup is False and u.varpi_1_0 == pf.leader.varpi0
        assert u.slot == pf.ship(sid).slot and u.dt == pf.timing.dt and u.leader_speed == pf.leader.speed


def parse_pf():
    from fleet.scenario_toml import parse_scenario

    text = (ROOT / "scenarios" / "otter" / "line_calm_course.toml").read_text()
    return parse_scenario(text + '\n[formation]\nstrategy = "path_following"\n')


def test_a_fully_actuated_hull_adapts_on_the_underactuated_law():
    from fleet.scenario_toml import parse_scenario

    t = open(str(CASE).format("course_minus_sideslip")).read()
    cs = parse_scenario(t.replace('model = "otter"', 'model = "cybership2"\ncontroller = "guided_underactuated"', 1))
    ctl = cs.controller_of(1)
    assert ctl.model is CYBERSHIP_II
    rng = np.random.default_rng(2)
    eta, nu, st = a_state(ctl, rng)
    out = ua.underactuated_law(ctl, st, eta, nu)
    assert out.thrust is None and not out.clipped and all(d != 0.0 for d in out.b_hat_dot)
    assert out.tau[1] == 0.0
