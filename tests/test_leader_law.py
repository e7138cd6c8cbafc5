"""Strategic path following, pure numerics: the leader's ODE, membership, the median rebuild, the law
with a varying leader speed (alpha_dot still exact), the catch-up, and anti-windup of b_hat."""

import math

import numpy as np
import pytest
from conftest import ROOT, random_states
from oracle import stack

from fleet.law import Controller, ControllerState, guided_law, hold_adaptation, split
from fleet.leader import LeaderCore, LeaderParams, leader_advance, leader_start, median_rebuild, target_speed
from fleet.paths import Sinusoid, StraightLine
from fleet.scenario_toml import parse_scenario
from launch.inprocess import run_inprocess

PAPER = (ROOT / "scenarios" / "paper.toml").read_text()


def _sent(text: str, steps: int) -> dict[str, list[bytes]]:
    sent: dict[str, list[bytes]] = {}
    run_inprocess(parse_scenario(text), "r", lambda k, b, ns: sent.setdefault(k, []).append(b), steps=steps,
                  progress=False)
    return sent


@pytest.mark.timeout(60)
def test_leader_rk4_matches_the_closed_form_on_a_line():
    # On a straight line |p'| = 1: U(t) = U* + (U0 - U*) e^{-k t}, varpi(t) = U* t + (U0 - U*)(1 - e^{-k t})/k.
    p = LeaderParams(StraightLine((0.0, 0.0), 0.3), 0.25, 0.8, 1.0, 0.5, 0.01)
    st = leader_start(p)
    U_t = 0.1
    for _ in range(2000):
        st = leader_advance(p, st, U_t)
    t = 20.0
    e = math.exp(-0.5 * t)
    assert st.step == 2000
    assert abs(st.U - (U_t + (0.25 - U_t) * e)) < 1e-12
    assert abs(st.varpi_1 - (U_t * t + (0.25 - U_t) * (1 - e) / 0.5)) < 1e-11
    assert st.U_dot == 0.5 * (U_t - st.U) and st.U_target == U_t


@pytest.mark.timeout(60)
def test_target_speed_is_bounded_and_slows_only_for_a_lag():
    p = LeaderParams(StraightLine((0.0, 0.0), 0.3), 0.25, 0.8, 2.0, 0.5, 0.01)
    assert target_speed(p, 0.0) == 0.25
    lags = np.linspace(0.0, 1e4, 1001)
    U = np.array([target_speed(p, float(x)) for x in lags])
    assert np.all(np.diff(U) < 0) and U.min() > (1 - 0.8) * 0.25
    assert abs(target_speed(p, 2.0) - 0.25 * (1 - 0.8 / math.sqrt(2))) < 1e-15  # lambda(Delta_L) = 1/sqrt 2


@pytest.mark.timeout(60)
def test_membership_a_dead_member_never_stalls_and_ahead_never_slows():
    p = LeaderParams(StraightLine((0.0, 0.0), 0.3), 0.25, 0.8, 1.0, 0.5, 0.01)
    core = LeaderCore.fresh(p)
    for s in (1, 2, 3):
        core.set_live(s, True)
    ev = []
    for s, w in ((1, 0.5), (2, 0.0), (3, -3.0)):
        ev += core.take(s, 0, w, 0.0, 0.25)
    assert ev == [("leader_member_included", 1), ("leader_member_included", 2), ("leader_member_included", 3)]
    st = core.tick()
    assert core.lag == 3.0 and st.U_target == target_speed(p, 3.0)
    assert core.set_live(3, False) == [("leader_member_dropped", 3)]
    st = core.tick()  # the laggard is gone: only the member ahead is left, which never slows the leader
    assert core.lag == 0.0 and st.U_target == 0.25 and core.message().members == [1, 2]
    assert core.take(3, 5, -1.0, 0.0, 0.25) == []  # not live: feedback alone does not make a member


@pytest.mark.timeout(60)
def test_a_restarted_leader_rebuilds_from_the_median_of_the_members():
    p = LeaderParams(StraightLine((0.0, 0.0), 0.3), 0.25, 0.0, 1.0, 0.5, 0.01)
    assert median_rebuild(p, 7, [(3.0, 0.2), (1.0, 0.1), (2.0, 0.25)]) == (7, 2.0, 0.2, 0.0, 0.2)
    core = LeaderCore(p)  # restarted: no state
    for s, (w, U) in zip((1, 2, 3), ((5.0, 0.2), (5.0, 0.2), (9.0, 0.1)), strict=True):
        core.set_live(s, True)
        core.take(s, 40, 0.0, w, U)
    st = core.tick()
    ref = leader_advance(p, median_rebuild(p, 40, [(5.0, 0.2)] * 3), 0.25)
    assert st == ref and st.step == 41


def _random_pf(paper_sc, seed, n=40):
    rng = np.random.default_rng(seed)
    base = paper_sc.controller()
    ctl = Controller(base.path, base.leader_speed, rng.uniform(-3, 3, (n, 2)), base.gains, base.model, base.dt,
                     catch_up=True)
    eta, nu = random_states(rng, n)
    varpi_1 = rng.uniform(-20, 20, n)
    st = ControllerState(split(rng.normal(size=(n, 3))), varpi_1 + rng.uniform(-3, 3, n), varpi_1)
    U = rng.uniform(0.05, 0.25, n)
    U_dot = rng.uniform(-0.1, 0.1, n)
    return ctl, st, eta, nu, U, U_dot


@pytest.mark.timeout(60)
def test_alpha_dot_is_exact_with_a_varying_leader_speed(paper):
    sc, _ = paper
    ctl, st, eta, nu, U, U_dot = _random_pf(sc, 3)
    out = guided_law(ctl, st, split(eta), split(nu), U, U_dot)
    psi = eta[:, 2]
    p_dot = np.column_stack([np.cos(psi) * nu[:, 0] - np.sin(psi) * nu[:, 1],
                             np.sin(psi) * nu[:, 0] + np.cos(psi) * nu[:, 1], nu[:, 2]])

    def alpha_at(h):
        s = ControllerState(st.b_hat, st.varpi_c + h * out.varpi_c_dot, st.varpi_1 + h * out.varpi_1_dot)
        return stack(guided_law(ctl, s, split(eta + h * p_dot), split(nu), U + h * U_dot, U_dot).alpha)

    h = 1e-6
    fd = (alpha_at(h) - alpha_at(-h)) / (2 * h)
    behind = np.asarray(out.omega_tilde) < 0
    assert behind.any() and (~behind).any()  # both branches of the catch-up are exercised
    assert np.allclose(fd, stack(out.alpha_dot), rtol=1e-5, atol=1e-6)
    # and the scalar path is the same law, bit for bit
    one = Controller(ctl.path, ctl.leader_speed, tuple(ctl.slot[0]), ctl.gains, ctl.model, ctl.dt, catch_up=True)
    s1 = ControllerState(tuple(float(c[0]) for c in st.b_hat), float(st.varpi_c[0]), float(st.varpi_1[0]))
    o = guided_law(one, s1, tuple(eta[0].tolist()), tuple(nu[0].tolist()), float(U[0]), float(U_dot[0]))
    assert np.array_equal(np.array(o.alpha_dot), stack(out.alpha_dot)[0])


@pytest.mark.timeout(60)
def test_catch_up_behind_runs_at_the_nominal_speed(paper):
    sc, _ = paper
    path = Sinusoid((0.0, 0.0), math.pi / 2, 5.0, 0.2)
    base = sc.controller_of(1)
    ctl = Controller(path, 0.25, (0.0, 0.0), base.gains, base.model, base.dt, catch_up=True)
    w1, U = 2.0, 0.1
    for w_c in (w1 - 1.5, w1 + 1.5):
        out = guided_law(ctl, ControllerState((0.0, 0.0, 0.0), w_c, w1), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), U, 0.0)
        om = w_c - w1
        sat = om / math.sqrt(om * om + ctl.gains.delta_omega ** 2)
        U_ref = 0.25 if om < 0 else U
        n_c, n_1 = (math.hypot(*(lambda j: (j.x1, j.y1))(path.jet(w))) for w in (w_c, w1))
        assert math.isclose(out.U_dm, n_c / n_1 * (U - ctl.gains.sigma * U_ref * sat), rel_tol=1e-13)


@pytest.mark.timeout(120)
def test_kappa_zero_path_following_is_trajectory_tracking_in_every_byte():
    tt = _sent(PAPER, 4000)
    pf = _sent(PAPER + '\n[formation]\nstrategy = "path_following"\nkappa = 0.0\n', 4000)
    for key, payloads in tt.items():
        if not key.endswith("/events"):
            assert pf[key] == payloads, key
    import msgspec

    lead = [msgspec.json.decode(b) for b in pf["fleet/r/leader"]]
    assert len(lead) == 4001 and all(x["U"] == 0.25 and x["U_dot"] == 0.0 for x in lead)
    assert all(x["members"] == [1, 2, 3] for x in lead[1:])


def _limited(strategy: str, anti_windup: str) -> str:
    # The design page's trade-off as shipped: the paper's fleet on a straight path heading north-east
    # into the 1 N disturbance from the north, ship 3 limited to [0.8 N, 1.5 N, 0.2 Nm] from 60 s.
    name = {"trajectory_tracking": "tradeoff_tracking", "path_following": "tradeoff_path_following"}[strategy]
    text = (ROOT / "scenarios" / f"{name}.toml").read_text()
    return text.replace('anti_windup = "freeze"', f'anti_windup = "{anti_windup}"', 1)


def _b_hat(sent, ship):
    import msgspec

    return np.array([msgspec.json.decode(b)["b_hat"] for b in sent[f"fleet/r/ship/{ship}/guidance"]])


@pytest.mark.timeout(300)
def test_anti_windup_changes_nothing_without_limits_and_bounds_b_hat_with_them():
    free = PAPER.replace("sigma = 0.9", 'sigma = 0.9\nanti_windup = "freeze"', 1)
    a, b = _sent(PAPER, 3000), _sent(free, 3000)
    assert all(a[k] == b[k] for k in a if not k.endswith("/events"))
    steps = 12000  # 120 s: 60 s limited
    held, wound = _sent(_limited("trajectory_tracking", "freeze"), steps), _sent(
        _limited("trajectory_tracking", "none"), steps)
    # The true disturbance is 1 N; a consistent estimate stays near it. Conditional integration keeps
    # |b_hat| within twice the truth; the paper's adaptation as printed winds up past it.
    bh, bw = _b_hat(held, 3), _b_hat(wound, 3)
    assert np.linalg.norm(bh[:, :2], axis=1)[6000:].max() < 2.0
    assert np.linalg.norm(bw[:, :2], axis=1)[-1] > 2.0
    import msgspec

    sat = [msgspec.json.decode(x)["saturated"] for x in held["fleet/r/ship/3/state"]]
    assert not any(any(s) for s in sat[:6001]) and any(any(s) for s in sat[6001:])


@pytest.mark.timeout(60)
def test_hold_adaptation_undoes_only_the_saturated_rows(paper):
    import dataclasses

    ctl = dataclasses.replace(paper[0].controller([1, 2]), anti_windup=True)
    st = ControllerState((np.array([1.0, 2.0]),) * 3, np.zeros(2), np.zeros(2))
    out = hold_adaptation(ctl, st, (np.array([9.0, 9.0]),) * 3, [[False, True, False], [False, False, False]])
    assert [c.tolist() for c in out.b_hat] == [[9.0, 2.0]] * 3


@pytest.mark.timeout(300)
def test_trade_off_tracking_loses_the_laggard_path_following_keeps_the_shape():
    """The design page's experiment, with bounds from the physics: ship 3, thrust-limited from 60 s,
    makes at most u_max (its damping against the surge limit less the headwind) on the 45 degree
    heading. Tracking: the leader keeps U_1, so ship 3 falls behind at about U_1 - u_max. Path
    following: the leader settles at u_max, where U* = U_1 (1 - kappa lambda) with lambda =
    lag / sqrt(lag^2 + Delta_L^2) fixes the laggard's steady lag, and the shape holds to about it."""
    import msgspec

    from fleet.metrics import composition_error, formation_error, steady_speed

    steps = 20000
    res = {}
    for strat in ("trajectory_tracking", "path_following"):
        text = _limited(strat, "freeze")
        sc = parse_scenario(text)
        s = _sent(text, steps)
        eta = {i: np.array([msgspec.json.decode(b)["eta"] for b in s[f"fleet/r/ship/{i}/state"]]) for i in (1, 2, 3)}
        w1 = np.array([msgspec.json.decode(b)["varpi_1"] for b in s["fleet/r/ship/1/guidance"]])
        fe = {i: formation_error(sc, i, np.arange(steps + 1), eta[i], w1) for i in eta}
        ce = composition_error(sc, w1, {i: e[:, :2] for i, e in eta.items()})
        res[strat] = (sc, s, fe, ce)
    sc = res["path_following"][0]
    U_1, kappa, D_L = sc.leader.speed, sc.formation.kappa, sc.formation.lag_scale
    u_max = steady_speed(sc, (0.8, 1.5, 0.2), math.radians(45.0))
    assert (1 - kappa) * U_1 < u_max < U_1  # the case where path following can hold the formation
    k120, k200 = 12000, 20000
    # tracking: ship 3 keeps falling behind at about U_1 - u_max (80 % of it, for the transient), 1-2 hold
    _, _, fe, _ = res["trajectory_tracking"]
    assert fe[3][k200] - fe[3][k120] > 0.8 * (U_1 - u_max) * 80.0
    assert np.all(np.diff(fe[3][9000::100]) > 0)
    assert max(fe[1][k120:].max(), fe[2][k120:].max()) < 0.1
    # path following: U >= (1 - kappa) U_1 always, settles near u_max; the shape error stays near the
    # steady lag, ships 1-2 in their slots
    _, s, fe, ce = res["path_following"]
    lead = [msgspec.json.decode(b) for b in s["fleet/r/leader"]]
    U = np.array([x["U"] for x in lead])
    assert U.min() >= (1 - kappa) * U_1
    assert abs(U[k200] - u_max) < 0.05 * u_max
    lam = (1 - u_max / U_1) / kappa
    lag_eq = D_L * lam / math.sqrt(1 - lam * lam)
    assert ce[k120:].max() < 1.5 * lag_eq
    assert abs(lead[k200]["lag"] - lag_eq) < 0.1 * lag_eq
    assert max(fe[1][k120:].max(), fe[2][k120:].max()) < 0.1


@pytest.mark.timeout(300)
def test_range_limit_cuts_a_laggard_off_and_the_leader_goes_back_to_U_1():
    import msgspec

    text = (ROOT / "scenarios" / "range_limited.toml").read_text()
    sc = parse_scenario(text)
    sent: dict[str, list[bytes]] = {}

    def sink(k, b, ns):
        sent.setdefault(k, []).append(b)

    res = run_inprocess(sc, "r", sink, progress=False)
    events = [e for e in res.events if e.kind == "leader_member_dropped" and e.ship == 3]
    assert events, "ship 3 never left the membership"
    k_drop = events[-1].step
    lead = [msgspec.json.decode(b) for b in sent["fleet/r/leader"]]
    path = sc.build_path()
    eta3 = np.array([msgspec.json.decode(b)["eta"] for b in sent["fleet/r/ship/3/state"]])
    # its feedback was cut for the 2 s before it was dropped: it was farther than the range from the
    # broadcast leader's point p_1 at every step from k_drop - 200 to k_drop (the drop's step is the
    # leader's own, whose feedback it judged), and within range just before
    w1 = np.array([x["varpi_1"] for x in lead])
    span = slice(k_drop - 200, k_drop + 1)
    j = path.jet(w1[span])
    d = np.hypot(eta3[span, 0] - j.x, eta3[span, 1] - j.y)
    assert d.min() > sc.comms.range
    j = path.jet(w1[k_drop - 201:k_drop - 200])
    assert np.hypot(eta3[k_drop - 201, 0] - j.x[0], eta3[k_drop - 201, 1] - j.y[0]) <= sc.comms.range
    assert lead[-1]["U"] > 0.99 * sc.leader.speed and 3 not in lead[-1]["members"]
