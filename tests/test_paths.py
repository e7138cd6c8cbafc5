"""Paths: analytic p', p'', p''' and chi', chi'' against central differences, for every path type."""

import numpy as np
import pytest

from fleet.paths import Circle, PathJet, Sinusoid, StraightLine, WaypointSpline, path_angle, path_speed

pytestmark = pytest.mark.timeout(60)  # no processes: seconds, even under load

PATHS = {
    "line": StraightLine((1.0, -2.0), 0.7),
    "sinusoid": Sinusoid((0.0, 0.0), np.pi / 2, 10.0, 0.1),
    "sinusoid-tilted": Sinusoid((3.0, 1.0), 0.3, 4.0, 0.25),
    "circle": Circle((5.0, 5.0), 20.0, 0.4, True),
    "circle-ccw": Circle((0.0, 0.0), 15.0, 2.0, False),
    "waypoints": WaypointSpline(np.array([[0, 0], [10, 5], [20, 0], [25, -10], [40, -12.0]])),
}


def _w(name):
    if name == "waypoints":  # stay inside one segment for the finite differences of p'''
        return np.array([1.0, 3.3, 7.0, 13.0, 20.0, 28.0, 31.5])
    return np.linspace(-20, 40, 13)


@pytest.mark.parametrize("name", PATHS)
def test_path_derivatives_match_central_differences(name):
    path, w, h = PATHS[name], _w(name), 1e-5
    j, jp, jm = path.jet(w), path.jet(w + h), path.jet(w - h)
    for lo, hi in ((0, 2), (2, 4), (4, 6)):  # (x, y) -> (x', y') -> (x'', y'') -> (x''', y''')
        for c in (0, 1):
            fd = (jp[lo + c] - jm[lo + c]) / (2 * h)
            assert np.allclose(fd, j[hi + c], atol=1e-6, rtol=1e-6), (name, lo, c)
    # one vessel evaluates on floats: the same values
    for i, wi in enumerate(w.tolist()):
        one = path.jet(wi)
        assert all(isinstance(v, float) for v in one)
        assert np.allclose(one, [comp[i] for comp in j], rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("name", PATHS)
def test_chi_derivatives_match_central_differences(name):
    path, w, h = PATHS[name], _w(name), 1e-5
    a, ap, am = path_angle(path.jet(w)), path_angle(path.jet(w + h)), path_angle(path.jet(w - h))
    dchi = np.angle(np.exp(1j * (ap.chi - am.chi))) / (2 * h)
    assert np.allclose(dchi, a.chi1, atol=1e-6)
    assert np.allclose((ap.chi1 - am.chi1) / (2 * h), a.chi2, atol=1e-6)
    assert np.allclose((ap.speed - am.speed) / (2 * h), a.speed1, atol=1e-6)


def test_paper_sinusoid_is_x_10_sin_01w_y_w():
    w = np.linspace(-30, 30, 61)
    j = PATHS["sinusoid"].jet(w)
    assert np.array_equal(j.x, 10 * np.sin(0.1 * w))
    assert np.array_equal(j.y, w)


def test_spline_passes_through_waypoints_and_is_c2():
    wp = np.array([[0, 0], [10, 5], [20, 0], [25, -10], [40, -12.0]])
    s = WaypointSpline(wp)
    assert np.allclose(s.jet(s.knots).p, wp, atol=1e-12)
    eps = 1e-9
    for k in s.knots[1:-1]:
        a, b = s.jet(np.array([k - eps])), s.jet(np.array([k + eps]))
        for i in range(6):  # p, p', p'' continuous
            assert np.allclose(a[i], b[i], atol=1e-6)
    # beyond the ends: straight continuation along the end tangent, still regular
    far = s.jet(np.array([-5.0, s.length + 5.0]))
    assert isinstance(far, PathJet) and np.all(np.hypot(far.x1, far.y1) > 0.5)


def test_line_and_circle_geometry():
    """Where the paths are, not only that their derivatives agree: a line through its origin along
    its heading, a circle of its radius about its centre, both by arc length (|p'| = 1)."""
    w = np.linspace(-30, 30, 25)
    line = StraightLine((1.0, -2.0), 0.7)  # built here, not at import, so a mutation of it is seen
    j = line.jet(w)
    assert np.allclose(j.x, 1.0 + np.cos(0.7) * w, atol=1e-12) and np.allclose(j.y, -2.0 + np.sin(0.7) * w, atol=1e-12)
    assert np.allclose(path_angle(j).chi, 0.7, atol=1e-12) and np.allclose(path_speed(j), 1.0, atol=1e-12)
    for c, d in ((Circle((3.0, -4.0), 20.0, 0.4, True), 1.0), (Circle((-1.0, 2.5), 15.0, 2.0, False), -1.0)):
        j = c.jet(w)
        assert np.allclose(np.hypot(j.x - c.center[0], j.y - c.center[1]), c.radius, atol=1e-12)
        j0 = c.jet(0.0)
        assert np.allclose((j0.x, j0.y), (c.center[0] + c.radius * np.cos(c.start),
                                          c.center[1] + c.radius * np.sin(c.start)), atol=1e-12)
        a = path_angle(j)
        assert np.allclose(a.speed, 1.0, atol=1e-12)
        assert np.allclose(a.chi1, d / c.radius, atol=1e-12)  # clockwise (north to east): chi grows
    # Headings at multiples of 90 degrees give exact zeros, not round-off, and no others do.
    east, north = StraightLine((0.0, 0.0), np.pi / 2).jet(2.0), StraightLine((0.0, 0.0), 0.0).jet(2.0)
    assert (east.x, east.y, east.x1, east.y1) == (0.0, 2.0, 0.0, 1.0)
    assert (north.x, north.y, north.x1, north.y1) == (2.0, 0.0, 1.0, 0.0)
    tilted = StraightLine((0.0, 0.0), 1e-14).jet(1.0)
    assert tilted.y1 == np.sin(1e-14) and tilted.x1 == 1.0  # only round-off below 1e-15 is snapped


def test_spline_is_natural_and_continues_straight_with_c1_ends():
    wp = np.array([[0, 0], [10, 5], [20, 0], [25, -10], [40, -12]])  # integers: taken as floats
    s = WaypointSpline(wp)
    ends = s.jet(np.array([0.0, s.length]))
    assert np.allclose(ends.x2, 0.0, atol=1e-12) and np.allclose(ends.y2, 0.0, atol=1e-12)  # natural: p'' = 0
    eps = 1e-9
    for k in (0.0, s.length):  # C1 across the ends into the straight continuations
        a, b = s.jet(np.array([k - eps])), s.jet(np.array([k + eps]))
        for i in range(4):
            assert np.allclose(a[i], b[i], atol=1e-6), (k, i)
    for w in (-7.5, -0.5, 0.0, 3.3, float(s.knots[2]), s.length, s.length + 4.0):  # floats and arrays agree
        one, arr = s.jet(w), s.jet(np.array([w]))
        assert np.allclose(one, [c[0] for c in arr], rtol=1e-13, atol=1e-13), w
    # the knots are the cumulative chord lengths
    assert np.allclose(s.knots, np.concatenate([[0], np.cumsum(np.hypot(*np.diff(wp, axis=0).T))]), atol=1e-12)


def test_spline_of_three_close_waypoints_and_the_rules():
    s = WaypointSpline(np.array([[0.0, 0.0], [0.3, 0.4], [0.6, 0.2]]))  # the fewest, under 1 m apart
    assert np.allclose(s.jet(s.knots).p, [[0, 0], [0.3, 0.4], [0.6, 0.2]], atol=1e-12)
    assert np.allclose(s.jet(s.knots[1] - 1e-9).x1, s.jet(s.knots[1] + 1e-9).x1, atol=1e-6)
    for w in (s.length + 0.05, s.length, -0.05):  # beyond a short path's end too
        assert np.allclose(s.jet(w), [c[0] for c in s.jet(np.array([w]))], rtol=1e-13, atol=1e-13), w
    few = r"^a waypoint spline needs at least 3 waypoints \[x, y\]$"
    with pytest.raises(ValueError, match=few):
        WaypointSpline(np.array([[0.0, 0.0], [1.0, 1.0]]))
    with pytest.raises(ValueError, match=few):
        WaypointSpline(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [2.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="^two consecutive waypoints coincide$"):
        WaypointSpline(np.array([[0.0, 0.0], [1.0, 1.0], [1.0, 1.0], [2.0, 0.0]]))


def test_path_speed_is_the_norm_of_p_prime():
    for name, path in PATHS.items():
        j = path.jet(_w(name))
        assert np.allclose(path_speed(j), np.hypot(j.x1, j.y1), rtol=1e-15, atol=0), name
        assert np.array_equal(path_speed(j), path_angle(j).speed), name


def _natural_spline_by_its_conditions(wp):
    """The natural cubic spline through wp by chord length, from its defining conditions alone: per
    segment i, p(d) = a + b d + c d^2 + e d^3 on [0, h_i], passing through both waypoints, p' and p''
    continuous at the interior waypoints, p'' = 0 at both ends: one 4(n-1) linear system, solved
    whole (not the tridiagonal system in the second derivatives the code solves)."""
    h = np.hypot(*np.diff(wp, axis=0).T)
    n = len(h)
    A, rhs, r = np.zeros((4 * n, 4 * n)), np.zeros((4 * n, 2)), 0
    for i in range(n):
        A[r, 4 * i], rhs[r] = 1.0, wp[i]
        A[r + 1, 4 * i:4 * i + 4], rhs[r + 1] = [1.0, h[i], h[i] ** 2, h[i] ** 3], wp[i + 1]
        r += 2
    for i in range(n - 1):
        A[r, 4 * i:4 * i + 4], A[r, 4 * i + 5] = [0.0, 1.0, 2 * h[i], 3 * h[i] ** 2], -1.0
        A[r + 1, 4 * i:4 * i + 4], A[r + 1, 4 * i + 6] = [0.0, 0.0, 2.0, 6 * h[i]], -2.0
        r += 2
    A[r, 2] = 2.0
    A[r + 1, 4 * n - 4:] = [0.0, 0.0, 2.0, 6 * h[-1]]
    return np.linalg.solve(A, rhs).reshape(n, 4, 2), np.concatenate([[0.0], np.cumsum(h)])


def test_spline_with_unevenly_spaced_waypoints_is_the_natural_spline():
    """Chords from 1.4 m to 16.5 m: every interior row of the tridiagonal system weighs its two
    neighbouring chords differently, so a chord taken from the wrong segment shows."""
    wp = np.array([[0.0, 0.0], [2.0, 1.0], [12.0, 4.0], [14.0, -1.0], [30.0, 3.0], [31.0, 2.0]])
    coef, knots = _natural_spline_by_its_conditions(wp)
    s = WaypointSpline(wp)
    assert np.allclose(s.knots, knots, atol=1e-12)
    for i in range(len(coef)):
        d = np.linspace(0.0, knots[i + 1] - knots[i], 7)[1:-1]  # inside segment i
        a, b, c, e = (coef[i, k][None, :] for k in range(4))
        dd = d[:, None]
        want = (a + b * dd + c * dd**2 + e * dd**3, b + 2 * c * dd + 3 * e * dd**2, 2 * c + 6 * e * dd,
                np.broadcast_to(6 * e, (len(d), 2)))
        arr = s.jet(knots[i] + d)
        for k, w in enumerate(want):
            assert np.allclose(arr[2 * k], w[:, 0], atol=1e-9), (i, k, "x")
            assert np.allclose(arr[2 * k + 1], w[:, 1], atol=1e-9), (i, k, "y")
    # One vessel on floats and a fleet on arrays give the same bits (the in-process fleet and the
    # vessel processes must send the same bytes), inside, on the waypoints and beyond both ends.
    w = np.concatenate([[-6.0, -0.25], knots, np.linspace(0.1, s.length - 0.1, 23), s.length + np.array([0.25, 8.0])])
    arr = s.jet(w)
    for j, wj in enumerate(w.tolist()):
        assert tuple(s.jet(wj)) == tuple(float(comp[j]) for comp in arr), wj


def test_line_heading_south_has_exact_zero_east_component():
    """Heading 180 degrees: sin(pi) is 1.2e-16 in floats, not 0; travel due south has no east
    component at all, so the line stays on its origin's meridian exactly."""
    south = StraightLine((3.0, -1.5), np.pi)
    one, arr = south.jet(2.0), south.jet(np.array([-4.0, 2.0, 1e6]))
    assert (one.x, one.y, one.x1, one.y1) == (1.0, -1.5, -1.0, 0.0)
    assert np.array_equal(arr.y, [-1.5, -1.5, -1.5]) and np.array_equal(arr.y1, [0.0, 0.0, 0.0])
    assert np.array_equal(arr.x, 3.0 - np.array([-4.0, 2.0, 1e6]))
    wave = Sinusoid((0.0, 0.0), np.pi, 2.0, 0.5).jet(0.0)  # heading south, port is east
    assert (wave.x1, wave.y1) == (-1.0, 1.0)  # p' = t + A k n, t = (-1, 0), n = (0, 1), A k = 1
