"""Regularly parameterized planar paths p_p(varpi) with analytic p', p'', p''' (assumption A.1).

Every path evaluates on an array of parameters w (shape (n,)) and returns arrays of shape (n, 2)
in NED (x north, y east). `path_angle` turns the derivatives into chi, chi', chi'' of (19).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

Array = np.ndarray


class PathJet(NamedTuple):
    """p_p and its first three derivatives with respect to the path parameter, each (n, 2)."""

    p: Array
    d1: Array
    d2: Array
    d3: Array


class Path(Protocol):
    def jet(self, w: Array) -> PathJet: ...


def _unit(angle: float) -> tuple[float, float]:
    """cos/sin of an angle with round-off at multiples of 90 degrees snapped to exact 0 and 1."""
    c, s = float(np.cos(angle)), float(np.sin(angle))
    return (0.0 if abs(c) < 1e-15 else c), (0.0 if abs(s) < 1e-15 else s)


def _frame(origin: Array, along: tuple[float, float], a: Array, lateral: Array) -> Array:
    """origin + a * t + lateral * n with t = (c, s) the direction of travel and n = (s, -c) to port."""
    c, s = along
    return np.stack([origin[0] + c * a + s * lateral, origin[1] + s * a - c * lateral], axis=-1)


@dataclass(frozen=True)
class StraightLine:
    origin: tuple[float, float]
    heading: float  # direction of travel, rad from north

    def jet(self, w: Array) -> PathJet:
        o = np.asarray(self.origin, dtype=float)
        t = _unit(self.heading)
        z = np.zeros_like(w)
        return PathJet(_frame(o, t, w, z), _frame(np.zeros(2), t, np.ones_like(w), z),
                       _frame(np.zeros(2), t, z, z), _frame(np.zeros(2), t, z, z))


@dataclass(frozen=True)
class Sinusoid:
    """origin + w t + A sin(k w) n: along the heading t, oscillating to port (n) with amplitude A.

    The paper's case study, x = 10 sin(0.1 w), y = w, is amplitude 10, wavenumber 0.1, heading 90 deg.
    """

    origin: tuple[float, float]
    heading: float
    amplitude: float
    wavenumber: float

    def jet(self, w: Array) -> PathJet:
        o, z = np.asarray(self.origin, dtype=float), np.zeros(2)
        t = _unit(self.heading)
        A, k = self.amplitude, self.wavenumber
        s, c = np.sin(k * w), np.cos(k * w)
        one, zero = np.ones_like(w), np.zeros_like(w)
        return PathJet(
            _frame(o, t, w, A * s),
            _frame(z, t, one, A * k * c),
            _frame(z, t, zero, -A * k * k * s),
            _frame(z, t, zero, -A * k * k * k * c),
        )


@dataclass(frozen=True)
class Circle:
    """Circle of `radius` about `center`, parameterized by arc length, starting at angle `start`
    (rad, from north) and running clockwise seen from above (towards east from north) if clockwise."""

    center: tuple[float, float]
    radius: float
    start: float
    clockwise: bool = True

    def jet(self, w: Array) -> PathJet:
        R, d = self.radius, (1.0 if self.clockwise else -1.0)
        a = self.start + d * w / R
        c, s = np.cos(a), np.sin(a)
        cx, cy = self.center
        return PathJet(
            np.stack([cx + R * c, cy + R * s], axis=-1),
            np.stack([-d * s, d * c], axis=-1),
            np.stack([-c / R, -s / R], axis=-1),
            np.stack([d * s / R**2, -d * c / R**2], axis=-1),
        )


class WaypointSpline:
    """Natural cubic (C2) spline through waypoints, parameterized by cumulative chord length.

    Beyond the first and last waypoints the path continues along the end tangents (p'' = p''' = 0),
    so the parameter can run past the ends without |p'| collapsing.
    """

    def __init__(self, waypoints: Array):
        pts = np.asarray(waypoints, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3:
            raise ValueError("a waypoint spline needs at least 3 waypoints [x, y]")
        h = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        if np.any(h <= 0):
            raise ValueError("two consecutive waypoints coincide")
        self.knots = np.concatenate([[0.0], np.cumsum(h)])
        n = len(pts)
        # Natural spline: second derivatives m with m_0 = m_{n-1} = 0; tridiagonal system per axis.
        A = np.zeros((n, n))
        rhs = np.zeros((n, 2))
        A[0, 0] = A[-1, -1] = 1.0
        for i in range(1, n - 1):
            A[i, i - 1], A[i, i], A[i, i + 1] = h[i - 1], 2 * (h[i - 1] + h[i]), h[i]
            rhs[i] = 6 * ((pts[i + 1] - pts[i]) / h[i] - (pts[i] - pts[i - 1]) / h[i - 1])
        m = np.linalg.solve(A, rhs)
        # Per segment: p(w) = a + b d + c d^2 + e d^3 with d = w - knot_i.
        self.a = pts[:-1]
        self.b = (pts[1:] - pts[:-1]) / h[:, None] - h[:, None] * (2 * m[:-1] + m[1:]) / 6
        self.c = m[:-1] / 2
        self.e = (m[1:] - m[:-1]) / (6 * h[:, None])
        self.end_p = pts[-1]
        self.end_d1 = self.b[-1] + 2 * self.c[-1] * h[-1] + 3 * self.e[-1] * h[-1] ** 2
        self.length = float(self.knots[-1])

    def jet(self, w: Array) -> PathJet:
        w = np.asarray(w, dtype=float)
        i = np.clip(np.searchsorted(self.knots, w, side="right") - 1, 0, len(self.a) - 1)
        d = np.clip(w, 0.0, self.length) - self.knots[i]
        d_ = d[..., None]
        a, b, c, e = self.a[i], self.b[i], self.c[i], self.e[i]
        p = a + b * d_ + c * d_**2 + e * d_**3
        d1 = b + 2 * c * d_ + 3 * e * d_**2
        d2 = 2 * c + 6 * e * d_
        d3 = 6 * e
        before, after = (w < 0.0)[..., None], (w > self.length)[..., None]
        p = np.where(before, self.a[0] + self.b[0] * w[..., None], p)
        p = np.where(after, self.end_p + self.end_d1 * (w - self.length)[..., None], p)
        d1 = np.where(before, self.b[0], np.where(after, self.end_d1, d1))
        outside = before | after
        return PathJet(p, d1, np.where(outside, 0.0, d2), np.where(outside, 0.0, d3))


class PathAngle(NamedTuple):
    """chi = atan2(y', x') (19), its w-derivatives, |p'| and d|p'|/dw."""

    chi: Array
    chi1: Array
    chi2: Array
    speed: Array  # |p'|
    speed1: Array  # |p'|'


def path_angle(jet: PathJet) -> PathAngle:
    x1, y1 = jet.d1[..., 0], jet.d1[..., 1]
    x2, y2 = jet.d2[..., 0], jet.d2[..., 1]
    x3, y3 = jet.d3[..., 0], jet.d3[..., 1]
    n2 = x1 * x1 + y1 * y1
    n = np.sqrt(n2)
    cross = x1 * y2 - y1 * x2
    dot = x1 * x2 + y1 * y2
    chi1 = cross / n2
    chi2 = ((x1 * y3 - y1 * x3) * n2 - cross * 2.0 * dot) / (n2 * n2)
    return PathAngle(np.arctan2(y1, x1), chi1, chi2, n, dot / n)
