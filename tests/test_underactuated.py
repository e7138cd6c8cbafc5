"""The underactuated guided law (docs/underactuated.md) on the Otter USV: every experiment of the design
page's section 4, sampled as the simulator runs it (dt = 0.01 s, thrust held over the step), against
the numbers an independent continuous-time implementation gave; the (59) offset against its closed
form; the Lyapunov identity of section 2 along the theory's closed loop.

The formation error is computed here from the states alone, with the leader solved as arc length
(tests/oracle.py), not with the simulator's leader or metrics.
"""

from __future__ import annotations

import math
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

import msgspec
import numpy as np
import pytest
from fleetrun import ROOT
from oracle import leader_by_arc_length

from fleet import law_underactuated as ua
from fleet.model import OTTER, ship_rates
from fleet.scenario_toml import load_scenario
from launch.inprocess import run_inprocess

SETTLE = 0.2  # m: the design's "settled" (the paper's 0.1 m at twice the lengths)
SETTLE_TOL = 0.5  # s


def scenario(case: str):
    return load_scenario(ROOT / "scenarios" / "otter" / f"{case}.toml")[0]


_RUNS: dict[str, dict] = {}


@pytest.fixture(scope="module", autouse=True)
def _experiments_side_by_side(request):
    """The experiments the selected tests read, run one process per core before they start: each is a
    whole 200 s simulation of its own (the same function, `compute`, as a test alone runs)."""
    cases = sorted({c for item in request.session.items if item.module is request.module
                    for c in [getattr(item, "callspec", None) and item.callspec.params.get("case")] if c})
    if len(cases) > 1:
        with ProcessPoolExecutor(max_workers=min(len(cases), os.cpu_count() or 1),
                                 mp_context=multiprocessing.get_context("spawn")) as pool:
            _RUNS.update(zip(cases, pool.map(compute, cases), strict=True))
    yield
    _RUNS.clear()


def run(case: str) -> dict:
    if case not in _RUNS:
        _RUNS[case] = compute(case)
    return _RUNS[case]


def compute(case: str) -> dict:
    """A whole 200 s run in-process: states, and from the guidance telemetry b_hat and the thrusts."""
    sc = scenario(case)
    guid: dict[int, list[bytes]] = {s: [] for s in sc.ship_ids}

    def sink(key: str, data: bytes, ns: int) -> None:
        if key.endswith("/guidance"):
            guid[int(key.split("/")[-2])].append(data)

    res = run_inprocess(sc, case, sink, progress=False)
    dec = msgspec.json.Decoder()
    g = {sid: [dec.decode(b) for b in v] for sid, v in guid.items()}
    out = {"sc": sc, "t": res.t, "eta": res.eta, "nu": res.nu}
    out["b_hat"] = np.array([[m["b_hat"] for m in g[sid]] for sid in sc.ship_ids])  # (ship, step, 3)
    out["thrust"] = np.array([[m["thrust"] for m in g[sid]] for sid in sc.ship_ids])  # (ship, step, 2)
    out["sideslip"] = np.array([[m["sideslip"] for m in g[sid]] for sid in sc.ship_ids])
    out["err"], out["along"], out["cross"] = formation_error(sc, res.t, res.eta)
    return out


def formation_error(sc, t: np.ndarray, eta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """|R(chi_1)^T (p - p_1) - eps_f| per ship (ship, step), and its along- and cross-track parts."""
    path = sc.build_path()
    j = path.jet(leader_by_arc_length(path, sc.leader.speed, sc.leader.varpi0, t))
    c, s = np.cos(np.arctan2(j.y1, j.x1)), np.sin(np.arctan2(j.y1, j.x1))
    errs, alongs, crosses = [], [], []
    for i, sh in enumerate(sc.ships):
        dx, dy = eta[:, i, 0] - j.x, eta[:, i, 1] - j.y
        a, e = c * dx + s * dy - sh.slot[0], -s * dx + c * dy - sh.slot[1]
        errs.append(np.hypot(a, e))
        alongs.append(a)
        crosses.append(e)
    return np.array(errs), np.array(alongs), np.array(crosses)


def settle_times(t: np.ndarray, err: np.ndarray, level: float = SETTLE) -> list[float | None]:
    """Per ship, the time after which the error stays below `level` (None: it never does)."""
    out = []
    for e in err:
        above = np.nonzero(e >= level)[0]
        if not len(above):
            out.append(0.0)
        elif above[-1] + 1 < len(t):
            out.append(float(t[above[-1] + 1]))
        else:
            out.append(None)
    return out


def at(t: np.ndarray, seconds: float) -> int:
    return int(np.searchsorted(t, seconds - 1e-9))


# docs/underactuated.md section 4: settle times [s] per ship (None: never), from the continuous reference
SETTLE_REFERENCE = {
    "line_calm_course": (30.8, 30.3, 32.5),
    "line_calm_course_minus_sideslip": (31.0, 30.6, 32.8),
    "line_force_course": None,
    "line_force_course_minus_sideslip": (30.8, 31.2, 36.5),
    "line_force_alos": (39.5, 34.3, 40.9),
    "sinusoid_calm_course": (35.5, 34.2, 35.7),
    "sinusoid_calm_course_minus_sideslip": (35.6, 34.5, 35.9),
    "sinusoid_force_course": None,
    "sinusoid_force_course_minus_sideslip": (35.3, 35.0, 39.1),
    "sinusoid_force_alos": (42.1, 37.5, 42.9),
}
CASES = list(SETTLE_REFERENCE)


@pytest.mark.timeout(900)
@pytest.mark.parametrize("case", CASES)
def test_settle_times_are_the_references(case):
    r = run(case)
    got = settle_times(r["t"], r["err"])
    want = SETTLE_REFERENCE[case]
    if want is None:
        assert got == [None, None, None], got
    else:
        assert all(g is not None for g in got), got
        assert np.allclose(got, want, rtol=0, atol=SETTLE_TOL), (got, want)


@pytest.mark.timeout(900)
@pytest.mark.parametrize("case", [c for c in CASES if c.startswith("line") and c != "line_force_course"])
def test_on_the_line_the_formation_assembles_exactly(case):
    """Line, b = 0 (both variants) and line, 20 N (redesign, ALOS): error < 1e-6 m at 200 s."""
    r = run(case)
    assert r["err"][:, -1].max() < 1e-6


@pytest.mark.timeout(900)
def test_line_with_force_and_59_settles_off_its_slot_by_the_closed_form():
    """The force is carried by sway drag at a sideslip beta; guidance turns the course back by
    chi_r = -beta and the ship settles Delta_e tan(beta) to starboard and Delta_omega
    sat^-1((1 - cos beta) / sigma) ahead (+ about 1e-4 m of s~), with beta measured on the run."""
    r = run("line_force_course")
    sc = r["sc"]
    t, k60 = r["t"], at(r["t"], 60.0)
    assert np.all(np.abs(r["err"][:, k60:] - 0.2765) <= 0.001)
    beta = np.arctan2(r["nu"][-1, :, 1], r["nu"][-1, :, 0])  # the ships' own sideslip at 200 s
    assert np.allclose(np.degrees(beta), 7.848, atol=0.02)
    De, Dw, sigma = sc.gains.delta_e, sc.gains.delta_omega, sc.gains.sigma
    y = (1.0 - np.cos(beta)) / sigma
    across, ahead = De * np.tan(beta), Dw * y / np.sqrt(1.0 - y * y)  # sat^-1(y) = Dw y / sqrt(1 - y^2)
    assert np.allclose(r["cross"][:, -1], across, rtol=0, atol=2e-4)
    assert np.allclose(r["along"][:, -1], ahead, rtol=0, atol=2e-4)
    assert np.allclose(across, 0.2757, atol=1e-3) and np.allclose(ahead, 0.0208, atol=1e-3)
    assert len(t) == 20001


@pytest.mark.timeout(900)
@pytest.mark.parametrize("case", ["line_force_course", "line_force_course_minus_sideslip"])
def test_steady_sideslip_and_thrusts_on_the_line_with_force(case):
    r = run(case)
    k = at(r["t"], 150.0)
    assert np.allclose(np.degrees(r["sideslip"][:, k:]), 7.848, atol=0.02)
    port, starboard = r["thrust"][:, -1, 0], r["thrust"][:, -1, 1]
    assert np.allclose(port, 30.47, atol=0.1) and np.allclose(starboard, 23.88, atol=0.1)


@pytest.mark.timeout(900)
def test_the_redesign_learns_the_force_and_settles_within_2_cm_on_time():
    r = run("line_force_course_minus_sideslip")
    k100 = at(r["t"], 100.0)
    assert np.abs(r["b_hat"][:, k100:] - np.array([-20.0, 0.0, 0.0])).max() < 0.05
    assert np.allclose(settle_times(r["t"], r["err"], 0.02), (41.0, 41.4, 46.7), rtol=0, atol=SETTLE_TOL)


@pytest.mark.timeout(900)
@pytest.mark.parametrize(("case", "tol"), [("line_calm_course_minus_sideslip", 1e-3), ("line_calm_course", 1e-3),
                                         ("sinusoid_calm_course_minus_sideslip", 0.05)])
def test_with_no_force_b_hat_ends_at_zero(case, tol):
    """b_hat ends at 0 (N): on the line to 1 mN; on the sinusoid the millimetres of filter lag keep
    about 0.01 N of estimate (measured 0.0115 N), held to the 0.05 N the design allows b_hat."""
    assert np.abs(run(case)["b_hat"][:, -1]).max() < tol


@pytest.mark.timeout(900)
@pytest.mark.parametrize(("case", "until"), [("line_force_course_minus_sideslip", 4.4),
                                              ("sinusoid_force_course_minus_sideslip", 4.4),
                                              ("line_force_alos", 15.1), ("sinusoid_force_alos", 15.1)])
def test_propellers_saturate_only_in_the_initial_turns(case, until):
    r = run(case)
    T, t = r["thrust"], r["t"]
    pr = OTTER.propellers
    at_bound = np.nonzero(((T >= pr.thrust_max) | (T <= pr.thrust_min)).any(axis=(0, 2)))[0]
    assert len(at_bound) and T.max() == pr.thrust_max  # they do saturate, at the bound
    assert t[at_bound[-1]] <= until + SETTLE_TOL
    assert np.abs(T[:, at(t, 20.0):]).max() < 50.0


@pytest.mark.timeout(900)
@pytest.mark.parametrize(("case", "lo", "hi"), [
    ("sinusoid_calm_course", np.array([22.7, 16.3, 18.9]) - 4.0, np.array([22.7, 16.3, 18.9]) + 4.0),
    ("sinusoid_calm_course_minus_sideslip", 0.0, 5.0),
    ("sinusoid_force_course", 430.0, 445.0),
    ("sinusoid_force_course_minus_sideslip", 0.0, 10.0),
    ("sinusoid_force_alos", 0.0, 40.0)])
def test_on_the_sinusoid_the_steady_error_is_the_references(case, lo, hi):
    """Max over [100, 200] s, mm: (59) leaves the sideslip of the turns (and the force's offset), the
    redesign a few millimetres of filter lag."""
    r = run(case)
    worst = 1000.0 * r["err"][:, at(r["t"], 100.0):].max(axis=1)
    assert np.all(worst >= lo) and np.all(worst <= hi), worst
    if case == "sinusoid_force_course":
        assert np.allclose(r["err"][:, -1], (0.397, 0.416, 0.393), rtol=0, atol=0.005)


# -- the Lyapunov identity of section 2, along the theory's closed loop -------------------------

def loop_rates(ctl, z: np.ndarray, b: np.ndarray) -> np.ndarray:
    """d/dt of the closed loop [x, y, psi, u, v, r, b_hat(3), varpi_c, varpi_1, psi_f, r_f, w_hat, beta_hat]
    with the controller evaluated at the state (no sampling)."""
    st = ua.UnderactuatedState(tuple(z[6:9]), float(z[9]), float(z[10]), float(z[11]), float(z[12]), float(z[13]),
                               float(z[14]))
    out = ua.underactuated_law(ctl, st, tuple(z[:3]), tuple(z[3:6]))
    ship = ship_rates(ctl.model, tuple(z[:6]), out.tau, tuple(b))
    return np.array([*ship, *out.b_hat_dot, out.varpi_c_dot, out.varpi_1_dot, out.psi_f_dot, out.r_f_dot,
                     out.w_hat_dot, out.beta_hat_dot]), out


def rk4(ctl, z, b, h):
    k1 = loop_rates(ctl, z, b)[0]
    k2 = loop_rates(ctl, z + 0.5 * h * k1, b)[0]
    k3 = loop_rates(ctl, z + 0.5 * h * k2, b)[0]
    k4 = loop_rates(ctl, z + h * k3, b)[0]
    return z + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def lyapunov(ctl, z: np.ndarray, b: np.ndarray) -> float:
    """V = z_psi^2/2 + M11 z_u^2/2 + m_r z_r^2/2 + z_w^2/(2 M22) + |b_hat - b|^2/(2 Gamma), from the state:
    alpha_u, alpha_r from the law (functions of the state), m_r from M by hand."""
    _, out = loop_rates(ctl, z, b)
    M = ctl.model.M
    m_r = M[2, 2] - M[1, 2] * M[2, 1] / M[1, 1]
    u, v, r = z[3:6]
    z_psi = math.remainder(z[2] - z[11], 2 * math.pi)
    z_u, z_r = out.z_nu[0], out.z_nu[2]
    z_w = M[1, 1] * v + M[1, 2] * r - z[13]
    bt = z[6:9] - b
    return (0.5 * z_psi ** 2 + 0.5 * M[0, 0] * z_u ** 2 + 0.5 * m_r * z_r ** 2 + z_w ** 2 / (2 * M[1, 1])
            + bt @ bt / (2 * ctl.ua.Gamma_u)), (z_psi, z_u, z_r, z_w), out


@pytest.mark.timeout(300)
@pytest.mark.parametrize("case", ["sinusoid_force_course_minus_sideslip", "sinusoid_force_alos", "line_force_course"])
def test_V_dot_identity_along_the_closed_loop(case):
    """V_dot = -k z_psi^2 - K_u z_u^2 - K_r z_r^2 - (l / M22) z_w^2 (section 2), with V_dot by a central
    difference of V along the continuous closed loop: fails on a wrong m_r, lambda, observer gain or
    adaptation sign."""
    sc = scenario(case)
    b = sc.b()
    for sid in sc.ship_ids:
        ctl = sc.controller_of(sid)
        s0 = sc.ship(sid)
        st = ua.initial_state(ctl, s0.eta0, s0.nu0)
        z = np.array([*s0.eta0, *s0.nu0, *st.b_hat, st.varpi_c, st.varpi_1, st.psi_f, st.r_f, st.w_hat,
                      st.beta_hat])
        checked = 0
        for k in range(1, 2501):  # 25 s, the identity checked every second once unclipped
            z = rk4(ctl, z, b, 0.01)
            if k % 100:
                continue
            h = 1e-4
            V0, (z_psi, z_u, z_r, z_w), out = lyapunov(ctl, z, b)
            if out.clipped:
                continue
            V_dot = (lyapunov(ctl, rk4(ctl, z, b, h), b)[0] - lyapunov(ctl, rk4(ctl, z, b, -h), b)[0]) / (2 * h)
            g = ctl.ua
            terms = (g.k_psi_u * z_psi ** 2, g.K_u * z_u ** 2, g.K_r * z_r ** 2, g.observer / OTTER.M[1, 1] * z_w ** 2)
            assert V_dot == pytest.approx(-sum(terms), rel=1e-5, abs=1e-9 * max(1.0, V0)), (sid, k)
            checked += 1
        assert checked >= 8  # ALOS's propellers are clipped for the first 15 s
