"""The sea and the sensors (fleet.sea) against their theory: each process's statistics from long
seeded draws against the closed forms, the wave filter's spectrum against the JONSWAP it is tuned
to, the wind force by hand from the published coefficients, the wave loads against a quadrature of
the pressure, a ship drifting with the water. Pure numerics, seconds at most."""

import math

import numpy as np
import pytest

from fleet import sea
from fleet.faults import MeasurementDropoutFault, measurement_dropped
from fleet.model import CYBERSHIP_II as P
from fleet.model import SHIP_MODELS, ship_rates
from fleet.sea_spec import CurrentSpec, SeaSpec, WaveSpec, WindSpec, sea_models

pytestmark = pytest.mark.timeout(120)


# -- Gauss-Markov ----------------------------------------------------------------------------------------

def _ensemble_statistics(gm: sea.GaussMarkov, dt: float, seconds: float, ships: int, lag_s: float, seed: int):
    """Mean, variance and the correlation at `lag_s` of a stationary ensemble (one process per ship)."""
    rng = np.random.default_rng(seed)
    lag = round(lag_s / dt)
    x = gm.start(rng, ships)
    past = [x]
    s1 = s2 = sxy = 0.0
    count = pairs = 0
    for _ in range(round(seconds / dt)):
        x = gm.step(x, rng, dt)
        s1 += x.sum()
        s2 += (x * x).sum()
        count += x.size
        past.append(x)
        if len(past) > lag:
            sxy += (past[-1 - lag] * x).sum()
            pairs += x.size
            past.pop(0)
    mean = s1 / count
    var = s2 / count - mean**2
    return mean, var, (sxy / pairs - mean**2) / var


@pytest.mark.parametrize("dt", [0.01, 0.25])
def test_gauss_markov_mean_variance_and_correlation_time_match_theory_at_any_step(dt):
    """x_dot = -mu x + w: mean 0, variance sigma^2, correlation exp(-mu tau), whatever the step. The
    estimates' own scatter here: ~0.01 sigma for the mean, ~1 % for the variance and ~1 % for the
    correlation at tau = 1/mu (4000 processes of 40 correlation times each); the bounds are 4-5 times that.
    An Euler step with sqrt(dt)-scaled noise misses the variance by 15 % at dt = 0.25 (measured)."""
    mu, sigma = 1.0, 0.2
    mean, var, rho = _ensemble_statistics(sea.GaussMarkov(mu, sigma), dt, 40.0, 4000, 1.0 / mu, seed=11)
    assert abs(mean) < 0.05 * sigma
    assert var == pytest.approx(sigma**2, rel=0.04)
    assert rho == pytest.approx(math.exp(-1.0), rel=0.05)
    tau_c = -1.0 / mu / math.log(rho)
    assert tau_c == pytest.approx(1.0 / mu, rel=0.06)


def test_gauss_markov_relaxes_to_its_mean_at_rate_mu():
    """From x(0) = x0 the ensemble mean is x0 exp(-mu t) (the noise has mean zero), at two steps."""
    mu, sigma, x0 = 0.5, 0.1, 0.3
    for dt in (0.02, 0.5):
        rng = np.random.default_rng(5)
        x = np.full(20000, x0)
        for _ in range(round(2.0 / dt)):
            x = sea.GaussMarkov(mu, sigma).step(x, rng, dt)
        # scatter of the mean of 20000: sigma sqrt(1 - e^-2) / sqrt(20000) = 0.0007
        assert x.mean() == pytest.approx(x0 * math.exp(-mu * 2.0), abs=0.004)


def test_saturated_gauss_markov_never_leaves_its_bounds_and_loses_little_variance():
    gm = sea.saturated(2.0, 0.5)
    assert gm.limit == pytest.approx(3 * 0.5)
    rng = np.random.default_rng(2)
    x = gm.start(rng, 5000)
    worst = 0.0
    acc = []
    for _ in range(400):
        x = gm.step(x, rng, 0.05)
        worst = max(worst, float(np.abs(x).max()))
        acc.append(x)
    assert worst <= gm.limit
    assert worst == pytest.approx(gm.limit)  # 2 million draws reach 3 sigma
    # clipping at 3 sigma removes about 0.5 % of the variance of a normal (E[(X^2 - 9) 1{|X|>3}])
    assert np.var(np.array(acc)) == pytest.approx(0.25, rel=0.03)


# -- current: the ship in moving water -------------------------------------------------------------------

def test_relative_rates_without_current_are_the_ship_model():
    rng = np.random.default_rng(3)
    for _ in range(50):
        s = tuple(float(v) for v in rng.normal(size=6))
        tau = tuple(float(v) for v in rng.normal(size=3))
        b = tuple(float(v) for v in rng.normal(size=3))
        np.testing.assert_allclose(sea.relative_rates(P, s, tau, b, (0.0, 0.0)), ship_rates(P, s, tau, b),
                                   rtol=0, atol=1e-13)


def test_station_keeping_thrust_in_a_current_by_hand():
    """A ship held still heading north in 0.1 m/s flowing north sees the water at u_r = -0.1 m/s:
    the thrust that holds it is D(nu_r) nu_r, d11 = 0.72253 + 1.32742 * 0.1 + 5.86643 * 0.01."""
    d11 = 0.72253 + 1.32742 * 0.1 + 5.86643 * 0.01
    tau = (d11 * -0.1, 0.0, 0.0)
    vc = (0.1, 0.0)
    nu_r = sea.relative_from_ground(0.0, (0.0, 0.0, 0.0), vc)
    assert nu_r == pytest.approx((-0.1, 0.0, 0.0), abs=1e-15)
    rates = sea.relative_rates(P, (5.0, -3.0, 0.0, *nu_r), tau, (0.0, 0.0, 0.0), vc)
    np.testing.assert_allclose(rates, 0.0, atol=1e-15)


def _ground_rates(s, tau, vc):
    """The same ship written on its ground velocity (independent of fleet.sea): nu_r = nu - R^T V_c,
    M nu_r_dot = tau - C(nu_r) nu_r - D(nu_r) nu_r, nu_dot = nu_r_dot + d/dt(R^T V_c), eta_dot = R nu."""
    x, y, psi, u, v, r = s
    c, sn = math.cos(psi), math.sin(psi)
    uc, vcb = c * vc[0] + sn * vc[1], -sn * vc[0] + c * vc[1]
    nr = np.array([u - uc, v - vcb, r])
    M = P.M
    C = np.array([[0, 0, -(M[1, 1] * nr[1] + 0.5 * (M[1, 2] + M[2, 1]) * nr[2])],
                  [0, 0, M[0, 0] * nr[0]], [0, 0, 0.0]])
    C[2, 0], C[2, 1] = -C[0, 2], -C[1, 2]
    au, av, ar = abs(nr[0]), abs(nr[1]), abs(nr[2])
    D = np.array([[-P.X_u - P.X_uu * au - P.X_uuu * nr[0] ** 2, 0, 0],
                  [0, -P.Y_v - P.Y_vv * av - P.Y_rv * ar, -P.Y_r - P.Y_vr * av - P.Y_rr * ar],
                  [0, -P.N_v - P.N_vv * av - P.N_rv * ar, -P.N_r - P.N_vr * av - P.N_rr * ar]])
    nrd = np.linalg.solve(M, np.array(tau) - C @ nr - D @ nr)
    return np.array([c * u - sn * v, sn * u + c * v, r, nrd[0] + r * vcb, nrd[1] - r * uc, nrd[2]])


def test_a_ship_with_no_thrust_drifts_with_the_water():
    """Started at rest over ground in a 0.1 m/s current flowing east-north-east, with no thrust and no
    b, the water's drag carries the ship until it moves with the water: ground velocity V_c, no turn.
    Written on relative velocity (fleet.sea) it agrees with the same physics on ground velocity."""
    p = SHIP_MODELS["cybership2"]
    vc = (0.1 * math.cos(math.radians(60)), 0.1 * math.sin(math.radians(60)))
    psi0 = 0.4
    s = (0.0, 0.0, psi0, *sea.relative_from_ground(psi0, (0.0, 0.0, 0.0), vc))
    g = np.array([0.0, 0.0, psi0, 0.0, 0.0, 0.0])
    dt, zero = 0.05, (0.0, 0.0, 0.0)
    for k in range(12000):  # 600 s: the slowest mode of the unforced hull decays in ~36 s
        s = sea.rk4_relative(p, s, zero, zero, vc, dt)
        if k < 1200:  # the first 60 s side by side with the ground-velocity form (RK4 on it in the test)
            k1 = _ground_rates(g, zero, vc)
            k2 = _ground_rates(g + 0.5 * dt * k1, zero, vc)
            k3 = _ground_rates(g + 0.5 * dt * k2, zero, vc)
            k4 = _ground_rates(g + dt * k3, zero, vc)
            g = g + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            nu = sea.ground_from_relative(s[2], s[3:], vc)
            np.testing.assert_allclose([*s[:3], *nu], g, atol=1e-9)
        if k == 10000 - 1:
            at_500 = s
    nu = sea.ground_from_relative(s[2], s[3:], vc)
    assert abs(s[5]) < 1e-6  # no turn left
    ground = (math.cos(s[2]) * nu[0] - math.sin(s[2]) * nu[1], math.sin(s[2]) * nu[0] + math.cos(s[2]) * nu[1])
    assert ground == pytest.approx(vc, abs=1e-6)
    # over the last 100 s it covered what the water did
    assert (s[0] - at_500[0], s[1] - at_500[1]) == pytest.approx((100 * vc[0], 100 * vc[1]), abs=1e-4)
    # and a ship already moving with the water (nu_r = 0) keeps moving exactly so
    s = (1.0, 2.0, 0.3, 0.0, 0.0, 0.0)
    for _ in range(100):
        s = sea.rk4_relative(p, s, zero, zero, vc, dt)
    assert s == pytest.approx((1.0 + 5 * vc[0], 2.0 + 5 * vc[1], 0.3, 0.0, 0.0, 0.0), abs=1e-12)


def test_current_field_direction_speed_and_shear():
    """Flowing to 90 deg (east) at 0.2 m/s; a shear of 0.01 1/s adds 0.01 m/s per metre to the right
    of the flow (south of the origin for an eastward flow); the deviations add to speed and direction."""
    c = sea.Current(0.2, math.pi / 2, sea.GaussMarkov(0.1, 0.0), sea.GaussMarkov(0.1, 0.0), shear=0.01)
    vx, vy = sea.current_velocity(c, 0.0, 0.0, np.array([0.0, -10.0, 10.0]), np.array([0.0, 5.0, 5.0]))
    np.testing.assert_allclose(vx, 0.0, atol=1e-15)
    np.testing.assert_allclose(vy, [0.2, 0.3, 0.1], atol=1e-15)
    vx, vy = sea.current_velocity(sea.Current(0.2, 0.0, c.speed_gm, c.direction_gm), 0.05, math.pi / 2, 0.0, 0.0)
    assert (vx, vy) == pytest.approx((0.0, 0.25), abs=1e-15)
    vx, vy = sea.current_velocity(sea.Current(0.2, 0.0, c.speed_gm, c.direction_gm), -0.5, 0.0, 0.0, 0.0)
    assert (vx, vy) == (0.0, 0.0)  # the deviation never turns the speed negative


# -- wind -------------------------------------------------------------------------------------------------

def test_wind_force_at_a_known_relative_angle_by_hand():
    """Cybership II heading north at rest, 8 m/s from the north-east: the air comes 45 deg on the
    starboard bow, gamma = -45 deg, q = 1.225 * 64 / 2 = 39.2 Pa; the simple model's c_x = 0.5,
    c_y = 0.7, c_n = 0.08 (Fossen 2011, Section 8.1) and the areas 0.029 m^2, 0.1255 m^2, L 1.255 m."""
    w = sea.WINDAGE["cybership2"]
    assert (w.A_F, w.A_L, w.L_oa) == pytest.approx((0.029, 0.1255, 1.255))
    q = 0.5 * 1.225 * 8.0**2
    X, Y, N = sea.wind_force(w, 0.0, 0.0, 0.0, 8.0, math.radians(45.0 + 180.0))
    assert X == pytest.approx(q * -0.5 * math.cos(math.radians(-45)) * 0.029, rel=1e-12)
    assert Y == pytest.approx(q * 0.7 * math.sin(math.radians(-45)) * 0.1255, rel=1e-12)
    assert N == pytest.approx(q * 0.08 * math.sin(math.radians(-90)) * 0.1255 * 1.255, rel=1e-12)
    assert X < 0 and Y < 0  # pushed aft and to port: towards the south-west
    # head wind: a ship making 2 m/s north in still air feels 2 m/s on the bow
    X, Y, N = sea.wind_force(w, 0.0, 2.0, 0.0, 0.0, 0.0)
    assert (X, Y, N) == pytest.approx((-0.5 * 1.225 * 4 * 0.5 * 0.029, 0.0, 0.0), abs=1e-15)
    # beam wind from starboard on a ship heading east: from the south, pushing north = to port
    X, Y, N = sea.wind_force(w, math.pi / 2, 0.0, 0.0, 5.0, 0.0)
    assert (X, Y, N) == pytest.approx((0.0, -0.5 * 1.225 * 25 * 0.7 * 0.1255, 0.0), abs=1e-12)


# -- waves ------------------------------------------------------------------------------------------------

HS, TP = 0.04, 1.2  # model scale: 2.8 m and 10 s at 1:70 (Froude)


def test_jonswap_peaks_at_the_peak_period_and_holds_the_sea_s_variance():
    w = np.linspace(0.05, 60.0, 400001)
    S = sea.jonswap(w, HS, TP)
    assert w[np.argmax(S)] == pytest.approx(2 * math.pi / TP, abs=2e-4)
    assert np.trapezoid(S, w) == pytest.approx(HS**2 / 16, rel=0.015)  # Hs = 4 sqrt(m0), to DNV's ~1 %


def _welch(x: np.ndarray, dt: float, seg: int) -> tuple[np.ndarray, np.ndarray]:
    """One-sided PSD in rad/s (Hann window, half-overlapping segments), averaged over rows of x."""
    win = np.hanning(seg)
    acc, count = np.zeros(seg // 2 + 1), 0
    for start in range(0, x.shape[1] - seg + 1, seg // 2):
        X = np.fft.rfft((x[:, start:start + seg] - x.mean()) * win, axis=1)
        acc += (np.abs(X) ** 2).sum(axis=0)
        count += x.shape[0]
    psd = acc / count * dt / (win**2).sum() * 2.0 / (2.0 * math.pi)
    psd[0] /= 2.0
    return 2 * math.pi * np.fft.rfftfreq(seg, dt), psd


def test_wave_filter_spectrum_peaks_at_omega0_with_the_jonswap_peak_and_the_sea_s_variance():
    """The elevation of the exact discrete filter, 256 seeded series of 410 s: its periodogram peaks
    at omega0 = 2 pi / Tp (within the bin width 0.12 rad/s) at the JONSWAP's peak value, and its
    variance is Hs^2/16 (both within 5x the estimates' scatter)."""
    f = sea.wave_filter(HS, TP)
    assert f.omega0 == pytest.approx(2 * math.pi / TP)
    assert f.lam == pytest.approx(1 / (5 * math.pi * (1 - 0.287 * math.log(3.3)) * 3.3 * math.exp(-1.25)))
    assert f.lam == pytest.approx(0.1025, abs=5e-4)
    dt, n, steps = 0.05, 256, 8192
    d = sea.WaveDiscrete.of(f, dt)
    normals = sea.ShipNormals(1, "waves", range(n))
    x1, x2 = d.start(normals.draw(2))
    zeta = np.empty((n, steps))
    for k in range(steps):
        x1, x2 = d.step(x1, x2, normals.draw(2))
        zeta[:, k] = x2
    m0 = HS**2 / 16
    assert zeta.var() == pytest.approx(m0, rel=0.03)
    assert f.variance == pytest.approx(m0, rel=1e-12)
    w, psd = _welch(zeta, dt, 1024)
    k0 = int(np.argmin(np.abs(w - f.omega0)))
    assert abs(int(np.argmax(psd)) - k0) <= 2
    peak = float(sea.jonswap(f.omega0, HS, TP))
    assert f.spectrum(f.omega0) == pytest.approx(peak, rel=1e-12)
    # the three bins around the peak (scatter ~2 %) against the filter's analytic spectrum there
    assert psd[k0 - 1:k0 + 2].mean() == pytest.approx(f.spectrum(w[k0 - 1:k0 + 2]).mean(), rel=0.06)
    assert f.spectrum(w[k0 - 1:k0 + 2]).mean() == pytest.approx(peak, rel=0.05)
    # the whole estimated spectrum follows the analytic one (worst bin measured at 5 % off, 1 seed)
    band = (w > 0.5 * f.omega0) & (w < 2.0 * f.omega0)
    np.testing.assert_allclose(psd[band], f.spectrum(w[band]), rtol=0.12, atol=0.02 * peak)


def test_wave_discrete_form_is_the_matrix_exponential():
    """Phi against a Taylor series of expm(A dt), and the noise covariance against a quadrature of
    the integral of expm(A s) B B^T expm(A s)^T over the step."""
    f = sea.wave_filter(HS, TP)
    dt = 0.1
    A = np.array([[0.0, 1.0], [-f.omega0**2, -2 * f.lam * f.omega0]])

    def expm(M):
        out, term = np.eye(2), np.eye(2)
        for i in range(1, 40):
            term = term @ M / i
            out = out + term
        return out

    d = sea.WaveDiscrete.of(f, dt)
    np.testing.assert_allclose(d.Phi, expm(A * dt), atol=1e-12)
    B = np.array([[0.0], [f.K]])
    s = (np.arange(2000) + 0.5) * dt / 2000
    Q = sum(expm(A * si) @ B @ B.T @ expm(A * si).T for si in s) * dt / 2000
    L = np.array(d.L)
    np.testing.assert_allclose(L @ L.T, Q, rtol=1e-5, atol=1e-12)


def _box_pressure_force(box, k, beta, theta, n=200):
    """Froude-Krylov force and yaw moment on the box by midpoint quadrature of the pressure
    rho g e^{kz} cos(theta - k_x x - k_y y) (unit amplitude) over its four vertical faces."""
    kx, ky = k * math.cos(beta), k * math.sin(beta)
    z = -(np.arange(n) + 0.5) / n * box.T
    ez = np.exp(k * z).sum() * box.T / n
    xs = (np.arange(n) + 0.5) / n * box.L - box.L / 2
    ys = (np.arange(n) + 0.5) / n * box.B - box.B / 2
    rg = sea.RHO_WATER * 9.81 * ez

    def p(x, y):
        return rg * np.cos(theta - kx * x - ky * y)

    dy, dx = box.B / n, box.L / n
    fx = ((p(-box.L / 2, ys) - p(box.L / 2, ys)) * dy).sum()
    fy_x = (p(xs, -box.B / 2) - p(xs, box.B / 2)) * dx
    fx_y = (p(-box.L / 2, ys) - p(box.L / 2, ys)) * dy
    return fx, fy_x.sum(), (xs * fy_x).sum() - (ys * fx_y).sum()


@pytest.mark.parametrize("beta_deg", [0.0, 30.0, 45.0, 90.0, 135.0, 200.0])
def test_wave_gains_are_the_pressure_on_the_box(beta_deg):
    """X = -G_X a sin(theta), Y = -G_Y a sin(theta), N = G_N a cos(theta) against a quadrature of the
    pressure over the box at two phases; and the long-wave surge force is the displaced mass times
    the water's acceleration, rho L B T omega^2."""
    box = sea.box_of(P, sea.BEAM["cybership2"])
    assert box.L * box.B * box.T * sea.RHO_WATER == pytest.approx(P.m)
    omega = 2 * math.pi / TP
    k = omega**2 / 9.81
    beta = math.radians(beta_deg)
    gx, gy, gn = sea.wave_gains(box, omega, beta)
    fx, fy, n0 = _box_pressure_force(box, k, beta, 0.0)
    fxq, fyq, nq = _box_pressure_force(box, k, beta, math.pi / 2)
    scale = sea.RHO_WATER * 9.81 * box.L * box.B * box.T * k
    assert (fx, fy) == pytest.approx((0.0, 0.0), abs=1e-4 * scale)
    assert (fxq, fyq) == pytest.approx((-gx, -gy), abs=1e-4 * scale)
    assert (n0, nq) == pytest.approx((gn, 0.0), abs=1e-4 * scale * box.L)
    small = 1e-3
    gx_long, _, _ = sea.wave_gains(box, math.sqrt(9.81 * small), 0.0)
    assert gx_long == pytest.approx(sea.RHO_WATER * box.L * box.B * box.T * 9.81 * small, rel=1e-3)


# -- seeds ------------------------------------------------------------------------------------------------

def test_seeds_reproduce_and_each_process_has_its_own_stream():
    a = [sea.stream(7, name, 3).standard_normal(1000) for name in sea.STREAMS]
    b = [sea.stream(7, name, 3).standard_normal(1000) for name in sea.STREAMS]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    m = np.corrcoef(np.array(a))
    off = m[~np.eye(len(a), dtype=bool)]
    assert np.abs(off).max() < 0.15  # independent: |r| ~ 1/sqrt(1000) = 0.03
    assert not np.array_equal(sea.stream(7, "sensors", 3).standard_normal(5), sea.stream(8, "sensors", 3)
                              .standard_normal(5))
    assert not np.array_equal(sea.stream(7, "sensors", 3).standard_normal(5), sea.stream(7, "sensors", 4)
                              .standard_normal(5))


# -- sensors ----------------------------------------------------------------------------------------------

def _truth(step: int, n: int, dt: float):
    """Ships on straight lines at constant velocity (no turn): eta(t) = eta0 + t R(psi) nu."""
    psi = np.linspace(-1.0, 2.0, n)
    nu = np.stack([np.linspace(0.1, 0.4, n), np.linspace(-0.05, 0.05, n), np.zeros(n)], axis=1)
    t = step * dt
    eta = np.stack([1.0 + t * (np.cos(psi) * nu[:, 0] - np.sin(psi) * nu[:, 1]),
                    -2.0 + t * (np.sin(psi) * nu[:, 0] + np.cos(psi) * nu[:, 1]), psi], axis=1)
    return eta, nu


def test_sensor_noise_has_the_configured_standard_deviations_and_zero_mean():
    s = sea.Sensors(position_sigma=0.5, heading_sigma=0.02, velocity_sigma=0.03, yaw_rate_sigma=0.004)
    normals = sea.ShipNormals(0, "sensors", range(4))
    eta, nu = _truth(0, 4, 0.1)
    eta[3, 2] = math.pi - 0.01  # heading south: its noisy heading wraps to [-pi, pi)
    errs = []
    for _ in range(5000):
        e, v = s.noisy(eta, nu, normals.draw(6))
        assert np.all((-math.pi <= e[:, 2]) & (e[:, 2] < math.pi))
        d = e - eta
        d[:, 2] = (d[:, 2] + math.pi) % (2 * math.pi) - math.pi
        errs.append(np.concatenate([d, v - nu], axis=1))
    errs = np.array(errs).reshape(-1, 6)
    np.testing.assert_allclose(errs.std(axis=0), [0.5, 0.5, 0.02, 0.03, 0.03, 0.004], rtol=0.03)
    np.testing.assert_allclose(errs.mean(axis=0) / [0.5, 0.5, 0.02, 0.03, 0.03, 0.004], 0.0, atol=0.03)
    # independent axes and ships
    assert np.abs(np.corrcoef(errs.T)[~np.eye(6, dtype=bool)]).max() < 0.05
    # one standard deviation per ship: ship 2's position noise ten times the others'
    per = sea.Sensors(position_sigma=np.array([0.1, 1.0, 0.1, 0.1]))
    d = np.array([per.noisy(eta, nu, normals.draw(6))[0][:, 0] - eta[:, 0] for _ in range(4000)])
    np.testing.assert_allclose(d.std(axis=0), [0.1, 1.0, 0.1, 0.1], rtol=0.05)


def test_sensors_sample_at_their_rate_hold_in_between_and_skip_dropouts_without_shifting_noise():
    dt, n = 0.01, 3
    s = sea.Sensors(position_sigma=0.1, every=10)
    faults = [MeasurementDropoutFault(ship=2, t=0.5, duration=0.3)]
    ids = [1, 2, 3]

    def run(with_faults):
        normals = sea.ShipNormals(4, "sensors", ids)
        held, fresh_log, log = None, [], []
        for step in range(121):
            eta, nu = _truth(step, n, dt)
            dropped = measurement_dropped(with_faults, ids, step, dt)
            held, fresh = sea.measure(s, held, step, eta, nu, normals, np.array(dropped))
            fresh_log.append(fresh.copy())
            log.append(held.eta.copy())
        return np.array(fresh_log), np.array(log)

    fresh, log = run(faults)
    fresh_clean, log_clean = run([])
    # a sample every 10 steps for every ship, except ship 2's in [0.5, 0.8) s: steps 50, 60, 70
    expect = np.zeros((121, n), dtype=bool)
    expect[::10] = True
    expect[[50, 60, 70], 1] = False
    np.testing.assert_array_equal(fresh, expect)
    # held between samples; while dropped, ship 2 holds its step-40 sample
    np.testing.assert_array_equal(log[41:50], np.broadcast_to(log[40], (9, n, 3)))
    np.testing.assert_array_equal(log[50:80, 1], np.broadcast_to(log[40, 1], (30, 3)))
    # the dropout shifts no one's noise: every delivered sample equals the run without it
    np.testing.assert_array_equal(log[80:], log_clean[80:])
    np.testing.assert_array_equal(log[:, [0, 2]], log_clean[:, [0, 2]])


def test_dead_reckoning_between_samples_follows_a_straight_line_exactly():
    """With no noise, a ship on a straight line at constant velocity is dead-reckoned exactly."""
    dt, n = 0.05, 5
    s = sea.Sensors(every=20, dead_reckon=True)
    normals = sea.ShipNormals(0, "sensors", range(n))
    held = None
    for step in range(100):
        eta, nu = _truth(step, n, dt)
        held, _ = sea.measure(s, held, step, eta, nu, normals, np.zeros(n, dtype=bool))
        e, v = sea.seen(s, held, step, dt)
        np.testing.assert_allclose(e, eta, atol=1e-12)
        np.testing.assert_array_equal(v, nu)
        if step % 20:
            held_only = sea.seen(sea.Sensors(every=20), held, step, dt)[0]
            assert not np.allclose(held_only, eta)  # holding would lag behind


def test_ship_normals_are_each_ship_s_own_stream_in_blocks_or_not():
    """Ship 3's draws are stream(seed, name, 3)'s, whichever ships exist and whatever the block."""
    a = sea.ShipNormals(9, "waves", [1, 2, 3], block=7)
    b = sea.ShipNormals(9, "waves", [3], block=1024)
    got_a = np.concatenate([a.draw(2) for _ in range(20)], axis=1)
    got_b = np.concatenate([b.draw(2) for _ in range(20)], axis=1)
    np.testing.assert_array_equal(got_a[2], got_b[0])
    np.testing.assert_array_equal(got_b[0], sea.stream(9, "waves", 3).standard_normal(40))


# -- the sea over time ------------------------------------------------------------------------------------

def _spec(current=True, wind=True, waves=True):
    return SeaSpec(seed=5, current=CurrentSpec(speed=0.1, direction_deg=30.0, mu=0.1, sigma=0.02,
                                               direction_sigma_deg=10.0, shear=0.002) if current else None,
                   wind=WindSpec(speed=2.0, from_deg=0.0, gust_sigma=0.5, gust_tau=3.0) if wind else None,
                   waves=WaveSpec(height=HS, period=TP, from_deg=90.0) if waves else None)


def _sea_models(current=True, wind=True, waves=True):
    return sea_models(_spec(current, wind, waves), ["cybership2"] * 3)


def test_the_sea_over_time_follows_its_processes_and_each_has_its_own_stream():
    """The current's deviations are the Gauss-Markov processes of their own streams, drawn in the
    test; switching wind and waves on does not change them; the same seed gives the same sea."""
    dt = 0.1
    ids = [1, 2, 3]
    full, alone, again = (sea.Sea(_sea_models(), 5, ids, dt), sea.Sea(_sea_models(wind=False, waves=False), 5, ids, dt),
                          sea.Sea(_sea_models(), 5, ids, dt))
    c = _sea_models().current
    rs, rd = sea.stream(5, "current_speed"), sea.stream(5, "current_direction")
    xs, xd = float(c.speed_gm.start(rs)), float(c.direction_gm.start(rd))
    x, y = np.array([0.0, 3.0, -4.0]), np.array([1.0, 2.0, 0.0])
    psi, u, v = np.array([0.1, 0.2, 0.3]), np.array([0.2, 0.2, 0.1]), np.zeros(3)
    for _ in range(200):
        assert (full.speed_dev, full.direction_dev) == (xs, xd) == (alone.speed_dev, alone.direction_dev)
        np.testing.assert_array_equal(full.water(x, y), sea.current_velocity(c, xs, xd, x, y))
        np.testing.assert_array_equal(full.loads(psi, u, v), again.loads(psi, u, v))
        for s in (full, alone, again):
            s.advance()
        xs, xd = float(c.speed_gm.step(xs, rs, dt)), float(c.direction_gm.step(xd, rd, dt))
    assert alone.loads(psi, u, v) == pytest.approx((0, 0, 0))
    # wind alone on a ship at rest heading north, 2 m/s from the north plus the gust: the head wind by hand
    wind = sea.Sea(_sea_models(current=False, waves=False), 5, ids, dt)
    X, Y, N = wind.loads(np.zeros(3), np.zeros(3), np.zeros(3))
    V = 2.0 + wind.gust
    np.testing.assert_allclose(X, -0.5 * 1.225 * V**2 * 0.5 * 0.029, rtol=1e-12)
    np.testing.assert_allclose([Y, N], 0.0, atol=1e-15)
    assert wind.gust == float(sea.saturated(1 / 3.0, 0.5).start(sea.stream(5, "wind_gust")))
    # waves from the east on ships heading north: beam seas, no surge force, sway and no yaw
    waves = sea.Sea(_sea_models(current=False, wind=False), 5, ids, dt)
    for _ in range(10):
        waves.advance()
    X, Y, N = waves.loads(np.zeros(3), np.zeros(3), np.zeros(3))
    np.testing.assert_allclose([X, N], 0.0, atol=1e-12)
    assert np.all(np.abs(Y) > 0)


def test_a_ship_s_sea_and_motion_have_the_same_bits_in_a_small_fleet_and_a_large_one():
    """Three ships stepped on floats and the same three among 13 stepped on arrays: the same loads,
    the same water and the same RK4 step, to the last bit."""
    few, many = [1, 2, 3], list(range(1, 14))
    small = sea.Sea(_sea_models(), 5, few, 0.05)
    large = sea.Sea(sea_models(_spec(), ["cybership2"] * 13), 5, many, 0.05)
    rng = np.random.default_rng(8)
    x = rng.normal(scale=[5, 5, 1, 0.2, 0.05, 0.1], size=(13, 6))
    tau = tuple(rng.normal(size=(3, 13)))
    for _ in range(20):
        vs, vl = small.water(x[:3, 0], x[:3, 1]), large.water(x[:, 0], x[:, 1])
        np.testing.assert_array_equal(np.array(vs), np.array(vl)[:, :3])
        ls, ll = small.loads(x[:3, 2], x[:3, 3], x[:3, 4]), large.loads(x[:, 2], x[:, 3], x[:, 4])
        np.testing.assert_array_equal(np.array(ls), np.array(ll)[:, :3])
        xs = sea.rk4_relative_rows(P, x[:3], tuple(t[:3] for t in tau), (-1.0, 0.0, 0.0), vs, 0.05)
        xl = sea.rk4_relative_rows(P, x, tau, (-1.0, 0.0, 0.0), vl, 0.05)
        np.testing.assert_array_equal(xs, xl[:3])
        x = xl
        small.advance()
        large.advance()


def test_wave_force_from_the_filter_state_is_the_pressure_at_the_wave_s_phase():
    """A filter state on a pure wave, zeta = a cos(theta) and its integral a sin(theta) / omega0,
    gives the Froude-Krylov force of that wave at that phase (the pressure's quadrature on the box)."""
    box = sea.box_of(P, sea.BEAM["cybership2"])
    f = sea.wave_filter(HS, TP)
    k = f.omega0**2 / 9.81
    a, psi, toward = 0.01, 0.3, math.radians(200.0)
    for theta in (0.4, 2.0, -1.1):
        X, Y, N = sea.wave_force(box, f, toward, psi, a * math.sin(theta) / f.omega0, a * math.cos(theta))
        fx, fy, fn = _box_pressure_force(box, k, toward - psi, theta)
        scale = sea.RHO_WATER * 9.81 * box.L * box.B * box.T * k * a
        assert (X, Y, N) == pytest.approx((a * fx, a * fy, a * fn), abs=1e-4 * scale)
