"""The Otter USV's parameter set against its source, the 3-DOF reduction against the source's 6-DOF
equations, and the plant's thrust allocation and clipping.

The source is T. I. Fossen's PythonVehicleSimulator, src/python_vehicle_simulator/vehicles/otter.py
and lib/gnc.py at commit 61a8f411a53b5d666a8b8a4b906df3742e5771c8; its formulas are written out here
by hand (`source_otter`), independently of fleet/model.py, and evaluated.
"""

import math

import numpy as np
import pytest

from fleet.model import CYBERSHIP_II, OTTER, SHIP_MODELS, allocate, ship_rates


def _S(a):  # gnc.Smtrx: S(a) b = a x b
    return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=float)


def _H(r):  # gnc.Hmtrx
    H = np.identity(6)
    H[0:3, 3:6] = _S(r).T
    return H


def _m2c(M, nu):  # gnc.m2c, 6-DOF branch
    M = 0.5 * (M + M.T)
    d1 = M[0:3, 0:3] @ nu[0:3] + M[0:3, 3:6] @ nu[3:6]
    d2 = M[3:6, 0:3] @ nu[0:3] + M[3:6, 3:6] @ nu[3:6]
    C = np.zeros((6, 6))
    C[0:3, 3:6] = -_S(d1)
    C[3:6, 0:3] = -_S(d1)
    C[3:6, 3:6] = -_S(d2)
    return C


_HOERNER_B2T = [0.0109, 0.1766, 0.3530, 0.4519, 0.4728, 0.4929, 0.4933, 0.5585, 0.6464, 0.8336, 0.9880, 1.3081,
                1.6392, 1.8600, 2.3129, 2.6000, 3.0088, 3.4508, 3.7379, 4.0031]
_HOERNER_CD = [1.9661, 1.9657, 1.8976, 1.7872, 1.5837, 1.2786, 1.2108, 1.0836, 0.9986, 0.8796, 0.8284, 0.7599,
               0.6914, 0.6571, 0.6307, 0.5962, 0.5868, 0.5859, 0.5599, 0.5593]


def source_otter():
    """otter.__init__ (25 kg payload, no current) evaluated: the 6-DOF matrices and constants."""
    g, rho = 9.81, 1025
    L, B, m, mp = 2.0, 1.08, 55.0, 25.0
    rp = np.array([0.05, 0, -0.35])
    rg = (m * np.array([0.2, 0, -0.2]) + mp * rp) / (m + mp)
    B_pont, y_pont, Cb_pont = 0.25, 0.395, 0.4
    nabla = (m + mp) / rho
    T = nabla / (2 * Cb_pont * B_pont * L)
    Ig = m * np.diag([(0.4 * B) ** 2, (0.25 * L) ** 2, (0.25 * L) ** 2]) - m * _S(rg) @ _S(rg) - mp * _S(rp) @ _S(rp)
    MRB_CG = np.zeros((6, 6))
    MRB_CG[0:3, 0:3] = (m + mp) * np.identity(3)
    MRB_CG[3:6, 3:6] = Ig
    MRB = _H(rg).T @ MRB_CG @ _H(rg)
    MA = -np.diag([-0.1 * m, -1.5 * m, -1.0 * m, -0.2 * Ig[0, 0], -0.8 * Ig[1, 1], -1.7 * Ig[2, 2]])
    M = MRB + MA
    Umax = 6 * 0.5144
    D = -np.diag([-24.4 * g / Umax, -M[1, 1] / 1.0, 0.0, 0.0, 0.0, -M[5, 5] / 1.0])  # heave/roll/pitch unused
    k_pos, k_neg = 0.02216 / 2, 0.01289 / 2
    n_max = math.sqrt((0.5 * 24.4 * g) / k_pos)
    n_min = -math.sqrt((0.5 * 13.6 * g) / k_neg)
    Cd = float(np.interp(B_pont / (2 * T), _HOERNER_B2T, _HOERNER_CD))
    return dict(L=L, m_total=m + mp, rg=rg, Ig=Ig, MRB=MRB, MA=MA, M=M, D=D, T=T, Cd=Cd, B_pont=B_pont,
                l1=-y_pont, l2=y_pont, thrust_max=k_pos * n_max * abs(n_max), thrust_min=k_neg * n_min * abs(n_min))


def source_forces(src, nu6, thrust):
    """otter.dynamics' sum_tau (no current, eta = 0): the generalized force on the hull."""
    CRB_CG = np.zeros((6, 6))
    CRB_CG[0:3, 0:3] = src["m_total"] * _S(nu6[3:6])
    CRB_CG[3:6, 3:6] = -_S(src["Ig"] @ nu6[3:6])
    CRB = _H(src["rg"]).T @ CRB_CG @ _H(src["rg"])
    C = CRB + _m2c(src["MA"], nu6)
    tau = np.array([thrust[0] + thrust[1], 0, 0, 0, 0, -src["l1"] * thrust[0] - src["l2"] * thrust[1]])
    damp = -src["D"] @ nu6
    damp[5] -= 10 * src["D"][5, 5] * abs(nu6[5]) * nu6[5]
    # gnc.crossFlowDrag, strip by strip
    L, n = src["L"], 20
    dx, xL, Yh, Nh = L / 20, -L / 2, 0.0, 0.0
    for _ in range(n + 1):
        Ucf = abs(nu6[1] + xL * nu6[5]) * (nu6[1] + xL * nu6[5])
        Yh -= 0.5 * 1026 * src["T"] * src["Cd"] * Ucf * dx
        Nh -= 0.5 * 1026 * src["T"] * src["Cd"] * xL * Ucf * dx
        xL += dx
    return tau + damp + np.array([0, Yh, 0, 0, 0, Nh]) - C @ nu6


def test_every_otter_coefficient_is_its_sources_formula_evaluated():
    src = source_otter()
    i3 = [0, 1, 5]
    assert np.allclose(OTTER.M, src["M"][np.ix_(i3, i3)], rtol=0, atol=1e-12)
    # the design page's table: M, m_r, lambda, the damping, the cross-flow constant, the propellers
    assert np.allclose(OTTER.M, [[85.5, 0, 0], [0, 162.5, 12.25], [0, 12.25, 42.65145]], rtol=0, atol=1e-5)
    assert OTTER.m == src["m_total"] == 80.0 and OTTER.xg == pytest.approx(src["rg"][0], abs=1e-15)
    assert OTTER.X_udot == -0.1 * 55.0 and OTTER.Y_vdot == -1.5 * 55.0
    assert OTTER.N_rdot == pytest.approx(-src["MA"][5, 5], abs=1e-12)
    assert OTTER.Iz == pytest.approx(src["MRB"][5, 5], abs=1e-12)
    assert OTTER.X_u == pytest.approx(-src["D"][0, 0], abs=1e-12) and OTTER.X_u == pytest.approx(-77.55443, abs=1e-5)
    assert OTTER.Y_v == pytest.approx(-src["D"][1, 1], abs=1e-12) == -162.5
    assert OTTER.N_r == pytest.approx(-src["D"][5, 5], abs=1e-12) and OTTER.N_r == pytest.approx(-42.65145, abs=1e-5)
    assert OTTER.N_rr == pytest.approx(-10 * src["D"][5, 5], abs=1e-12)
    k = 0.5 * 1026 * src["T"] * src["Cd"] * src["L"] / 20
    assert OTTER.crossflow_k == pytest.approx(k, rel=1e-14) and OTTER.crossflow_k == pytest.approx(10.05164, abs=1e-5)
    assert src["T"] == pytest.approx(0.195122, abs=1e-6) and src["Cd"] == pytest.approx(1.004184, abs=1e-6)
    assert len(OTTER.crossflow_x) == 21 and np.allclose(OTTER.crossflow_x, -1.0 + 0.1 * np.arange(21), atol=1e-12)
    pr = OTTER.propellers
    assert pr.arm == src["l2"] == -src["l1"] == 0.395
    assert pr.thrust_max == pytest.approx(src["thrust_max"], abs=1e-9) and pr.thrust_max == 119.682
    assert pr.thrust_min == pytest.approx(src["thrust_min"], abs=1e-9) and pr.thrust_min == -66.708
    (_, _, _), (_, m22, m23), (_, m32, m33) = OTTER.M.tolist()
    assert m33 - m23 * m32 / m22 == pytest.approx(41.72799, abs=1e-5)
    assert m32 / m22 == pytest.approx(0.0753846, abs=1e-7)
    # every other Cybership-style damping term is absent from the source: zero
    for name in ("X_uu", "X_uuu", "Y_vv", "Y_rv", "Y_r", "Y_vr", "Y_rr", "N_v", "N_vv", "N_rv", "N_vr",
                 "Y_rdot", "N_vdot"):
        assert getattr(OTTER, name) == 0.0, name
    assert "61a8f411a53b5d666a8b8a4b906df3742e5771c8" in OTTER.source and "otter.py" in OTTER.source
    assert OTTER.length == src["L"] and OTTER.beam == 1.08
    assert SHIP_MODELS["otter"] is OTTER and SHIP_MODELS["cybership2"] is CYBERSHIP_II


@pytest.mark.parametrize("seed", range(5))
def test_the_3dof_model_is_the_sources_surge_sway_yaw_rows(seed):
    """With roll, pitch and heave at rest, the source's 6-DOF force balance in surge, sway and yaw
    equals the 3-DOF one: M nu_dot = tau - C(nu) nu - d(nu) (fleet.model.ship_rates times M)."""
    rng = np.random.default_rng(seed)
    src = source_otter()
    u, v, r = rng.uniform(-2.0, 2.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)
    tp, ts = rng.uniform(-66.0, 119.0, size=2)
    f6 = source_forces(src, np.array([u, v, 0.0, 0.0, 0.0, r]), (tp, ts))
    rates = ship_rates(OTTER, (0.0, 0.0, rng.uniform(-3, 3), u, v, r), (tp + ts, 0.0, 0.395 * (tp - ts)),
                       (0.0, 0.0, 0.0))
    f3 = OTTER.M @ np.array(rates[3:])
    assert np.allclose(f3, f6[[0, 1, 5]], rtol=1e-12, atol=1e-10)


def test_the_plant_makes_what_the_propellers_can():
    pr = OTTER.propellers
    # within the bounds: T_p = 40, T_s = 10 make X = 50, N = 0.395 * 30, nothing flagged
    made, flags = allocate(OTTER, (50.0, 0.0, 0.395 * 30.0))
    assert made == pytest.approx((50.0, 0.0, 0.395 * 30.0), abs=1e-12) and flags == (False, False, False)
    # beyond: each propeller clipped on its own bound, X and N flagged
    made, flags = allocate(OTTER, (300.0, 0.0, 0.0))
    assert made == (2 * pr.thrust_max, 0.0, 0.0) and flags == (True, False, True)
    made, flags = allocate(OTTER, (0.0, 0.0, 0.395 * 400.0))  # T_p = 200, T_s = -200
    assert made == pytest.approx((pr.thrust_max + pr.thrust_min, 0.0, 0.395 * (pr.thrust_max - pr.thrust_min)))
    assert flags == (True, False, True)
    # a sway force it cannot make: not made, flagged
    made, flags = allocate(OTTER, (10.0, 5.0, 0.0))
    assert made == pytest.approx((10.0, 0.0, 0.0)) and flags == (False, True, False)
    # a fully actuated hull: as asked
    assert allocate(CYBERSHIP_II, (1.0, 2.0, 3.0)) == ((1.0, 2.0, 3.0), (False, False, False))


def test_plant_core_applies_each_hulls_allocation_in_a_mixed_fleet():
    from fleetrun import ROOT

    from fleet.scenario_toml import load_scenario
    from plant.core import PlantCore

    sc, _ = load_scenario(ROOT / "scenarios" / "otter" / "mixed_fleet.toml")
    core = PlantCore(sc)
    asked = np.array([[500.0, 3.0, 0.0], [500.0, 3.0, 0.0], [20.0, 0.0, 0.0]])
    core.apply_all(asked)
    core.advance()
    st = {s.ship: s for s in core.states()}
    pr = OTTER.propellers
    assert st[1].tau_applied == (2 * pr.thrust_max, 0.0, 0.0) and st[1].saturated == (True, True, True)
    assert st[2].tau_applied == (500.0, 3.0, 0.0) and st[2].saturated == (False, False, False)  # Cybership II
    assert st[3].tau_applied == (20.0, 0.0, 0.0) and st[3].saturated == (False, False, False)
    # each ship integrated with its own hull: the Otter at rest, pushed by 2 * 119.682 N against 85.5 kg
    # (plus the 2 N from the north along its heading), the Cybership by 500 N against 25.8 kg
    b = sc.b()
    for sid, p, X, Y in ((1, OTTER, 2 * pr.thrust_max, 0.0), (2, CYBERSHIP_II, 500.0, 3.0)):
        s0 = sc.ship(sid)
        c, s = math.cos(s0.eta0[2]), math.sin(s0.eta0[2])
        u_dot0 = np.linalg.solve(p.M, [X + c * b[0] + s * b[1], Y - s * b[0] + c * b[1], 0.0])[0]
        assert st[sid].nu[0] == pytest.approx(u_dot0 * sc.timing.dt, rel=0.02)
