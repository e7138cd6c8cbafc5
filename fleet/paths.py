"""Regularly parameterized planar paths p_p(varpi) with analytic p', p'', p''' (assumption A.1).

A path evaluates at a parameter w that is a float (one vessel) or an array (one row per vessel)
and returns components in NED (x north, y east). `path_angle` turns the derivatives into chi,
chi', chi'' of eq. (19) and |p'|, |p'|'.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

from fleet import num

Array = np.ndarray


class PathJet(NamedTuple):
    """p_p and its first three derivatives with respect to the path parameter, by component."""

    x: object
    y: object
    x1: object
    y1: object
    x2: object
    y2: object
    x3: object
    y3: object

    @property
    def p(self) -> Array:
        return np.stack([np.asarray(self.x), np.asarray(self.y)], axis=-1)


class Path(Protocol):
    def jet(self, w: num.Num) -> PathJet: ...


def _unit(angle: float) -> tuple[float, float]:
    """cos/sin of an angle with round-off at multiples of 90 degrees snapped to exact 0 and 1."""
    c, s = math.cos(angle), math.sin(angle)
    return (0.0 if abs(c) < 1e-15 else c), (0.0 if abs(s) < 1e-15 else s)


@dataclass(frozen=True)
class StraightLine:
    origin: tuple[float, float]
    heading: float  # direction of travel, rad from north

    def __post_init__(self) -> None:
        object.__setattr__(self, "_t", _unit(self.heading))

    def jet(self, w: num.Num) -> PathJet:
        c, s = self._t
        z, one = num.zeros_like(w), num.ones_like(w)
        return PathJet(self.origin[0] + c * w, self.origin[1] + s * w, c * one, s * one, z, z, z, z)


@dataclass(frozen=True)
class Sinusoid:
    """origin + w t + A sin(k w) n: along the heading t = (c, s), oscillating to port n = (s, -c).

    The paper's case study, x = 10 sin(0.1 w), y = w, is amplitude 10, wavenumber 0.1, heading 90 deg.
    """

    origin: tuple[float, float]
    heading: float
    amplitude: float
    wavenumber: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "_t", _unit(self.heading))

    def jet(self, w: num.Num) -> PathJet:
        c, s = self._t
        A, k = self.amplitude, self.wavenumber
        sk, ck = num.sin(k * w), num.cos(k * w)
        l0, l1, l2, l3 = A * sk, A * k * ck, -A * k * k * sk, -A * k * k * k * ck  # lateral and derivatives
        x0, y0 = self.origin
        return PathJet(x0 + c * w + s * l0, y0 + s * w - c * l0, c + s * l1, s - c * l1,
                       s * l2, -c * l2, s * l3, -c * l3)


@dataclass(frozen=True)
class Circle:
    """Circle of `radius` about `center`, parameterized by arc length, starting at angle `start`
    (rad, from north), clockwise seen from above (north towards east) if `clockwise`."""

    center: tuple[float, float]
    radius: float
    start: float
    clockwise: bool = True

    def jet(self, w: num.Num) -> PathJet:
        R, d = self.radius, (1.0 if self.clockwise else -1.0)
        a = self.start + d * w / R
        c, s = num.cos(a), num.sin(a)
        return PathJet(self.center[0] + R * c, self.center[1] + R * s, -d * s, d * c, -c / R, -s / R,
                       d * s / (R * R), -d * c / (R * R))


class WaypointSpline:
    """Natural cubic (C2) spline through waypoints, parameterized by cumulative chord length.

    Beyond the first and last waypoints the path continues along the end tangents (p'' = p''' = 0;
    C2 there too, since a natural spline has p'' = 0 at its ends)."""

    def __init__(self, waypoints: Array):
        pts = np.asarray(waypoints, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3:
            raise ValueError("a waypoint spline needs at least 3 waypoints [x, y]")
        h = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        if np.any(h <= 0):
            raise ValueError("two consecutive waypoints coincide")
        self.knots = np.concatenate([[0.0], np.cumsum(h)])
        n = len(pts)
        A = np.zeros((n, n))
        rhs = np.zeros((n, 2))
        A[0, 0] = A[-1, -1] = 1.0
        for i in range(1, n - 1):
            A[i, i - 1], A[i, i], A[i, i + 1] = h[i - 1], 2 * (h[i - 1] + h[i]), h[i]
            rhs[i] = 6 * ((pts[i + 1] - pts[i]) / h[i] - (pts[i] - pts[i - 1]) / h[i - 1])
        m = np.linalg.solve(A, rhs)
        # Per segment i: p(w) = a + b d + c d^2 + e d^3 with d = w - knot_i.
        self.a = pts[:-1]
        self.b = (pts[1:] - pts[:-1]) / h[:, None] - h[:, None] * (2 * m[:-1] + m[1:]) / 6
        self.c = m[:-1] / 2
        self.e = (m[1:] - m[:-1]) / (6 * h[:, None])
        self.length = float(self.knots[-1])
        hl = h[-1]
        self.end_p = pts[-1]
        self.end_d1 = self.b[-1] + 2 * self.c[-1] * hl + 3 * self.e[-1] * hl * hl
        self._knots = self.knots.tolist()
        self._coef = [tuple(map(tuple, q)) for q in zip(self.a.tolist(), self.b.tolist(), self.c.tolist(),
                                                         self.e.tolist(), strict=True)]

    def jet(self, w: num.Num) -> PathJet:
        if w.__class__ is float:
            return self._jet_scalar(w)
        return self._jet_array(np.asarray(w, dtype=float))

    def _jet_scalar(self, w: float) -> PathJet:
        if w < 0.0 or w > self.length:
            (px, py), (dx, dy), base = ((self.a[0], self.b[0], 0.0) if w < 0.0
                                        else (self.end_p, self.end_d1, self.length))
            px, py, dx, dy = float(px), float(py), float(dx), float(dy)
            d = w - base
            return PathJet(px + dx * d, py + dy * d, dx, dy, 0.0, 0.0, 0.0, 0.0)
        i = min(max(bisect.bisect_right(self._knots, w) - 1, 0), len(self._coef) - 1)
        (ax, ay), (bx, by), (cx, cy), (ex, ey) = self._coef[i]
        d = w - self._knots[i]
        return PathJet(ax + bx * d + cx * d * d + ex * d * d * d, ay + by * d + cy * d * d + ey * d * d * d,
                       bx + 2 * cx * d + 3 * ex * d * d, by + 2 * cy * d + 3 * ey * d * d,
                       2 * cx + 6 * ex * d, 2 * cy + 6 * ey * d, 6 * ex, 6 * ey)

    def _jet_array(self, w: Array) -> PathJet:
        i = np.clip(np.searchsorted(self.knots, w, side="right") - 1, 0, len(self.a) - 1)
        d = (np.clip(w, 0.0, self.length) - self.knots[i])[..., None]
        a, b, c, e = self.a[i], self.b[i], self.c[i], self.e[i]
        p = a + b * d + c * d * d + e * d * d * d
        d1 = b + 2 * c * d + 3 * e * d * d
        d2 = 2 * c + 6 * e * d
        d3 = 6 * e
        before, after = (w < 0.0)[..., None], (w > self.length)[..., None]
        p = np.where(before, self.a[0] + self.b[0] * w[..., None], p)
        p = np.where(after, self.end_p + self.end_d1 * (w - self.length)[..., None], p)
        d1 = np.where(before, self.b[0], np.where(after, self.end_d1, d1))
        out = before | after
        d2, d3 = np.where(out, 0.0, d2), np.where(out, 0.0, d3)
        return PathJet(p[..., 0], p[..., 1], d1[..., 0], d1[..., 1], d2[..., 0], d2[..., 1], d3[..., 0], d3[..., 1])


class PathAngle(NamedTuple):
    """chi = atan2(y', x'), eq. (19), its w-derivatives, |p'| and d|p'|/dw."""

    chi: object
    chi1: object
    chi2: object
    speed: object  # |p'|
    speed1: object  # |p'|'


def path_speed(j: PathJet) -> num.Num:
    """|p'|, as path_angle gives it (the same operations, the same bits), without the angle."""
    return num.sqrt(j.x1 * j.x1 + j.y1 * j.y1)


def path_angle(j: PathJet) -> PathAngle:
    x1, y1, x2, y2 = j.x1, j.y1, j.x2, j.y2
    n2 = x1 * x1 + y1 * y1
    n = num.sqrt(n2)
    cross = x1 * y2 - y1 * x2
    dot = x1 * x2 + y1 * y2
    chi1 = cross / n2
    chi2 = ((x1 * j.y3 - y1 * j.x3) * n2 - cross * 2.0 * dot) / (n2 * n2)
    return PathAngle(num.arctan2(y1, x1), chi1, chi2, n, dot / n)
