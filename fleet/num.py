"""Elementary functions that take a Python float or a numpy array.

The guided law and the paths are written once, on components, with these: a single vessel runs
them on plain floats (math: fast, no numpy per-call overhead), the in-process engine and sweeps on
arrays (one row per ship). The transcendental functions of an array are math's, element by element:
numpy's SIMD arctan differs from libm's in the last bit, and that difference, grown over a run,
would make a fleet evaluated together differ from the same vessels evaluated one by one, and
the closed loop grows such a difference from step to step. The arithmetic between them is the same
IEEE operations in numpy and in Python, so a row of the array law is bit for bit that vessel's
float law (tests/test_law.py checks it along whole runs).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

_F = float
Num = float | np.ndarray  # a Python float (one vessel) or a numpy array (one row per vessel)


def _each(f: Callable[[float], float], x: np.ndarray) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    return np.fromiter(map(f, a.ravel().tolist()), float, a.size).reshape(a.shape)


def sin(x: Num) -> Num:
    return math.sin(x) if x.__class__ is _F else _each(math.sin, x)


def cos(x: Num) -> Num:
    return math.cos(x) if x.__class__ is _F else _each(math.cos, x)


def sqrt(x: Num) -> Num:
    return math.sqrt(x) if x.__class__ is _F else np.sqrt(x)  # correctly rounded in both


def arctan(x: Num) -> Num:
    return math.atan(x) if x.__class__ is _F else _each(math.atan, x)


def arctan2(y: Num, x: Num) -> Num:
    if x.__class__ is _F and y.__class__ is _F:
        return math.atan2(y, x)
    yb, xb = np.broadcast_arrays(np.asarray(y, dtype=float), np.asarray(x, dtype=float))
    out = map(math.atan2, yb.ravel().tolist(), xb.ravel().tolist())
    return np.fromiter(out, float, yb.size).reshape(yb.shape)


def zeros_like(x: Num) -> Num:
    return 0.0 if x.__class__ is _F else np.zeros_like(x)


def ones_like(x: Num) -> Num:
    return 1.0 if x.__class__ is _F else np.ones_like(x)


def wrap_pi(a: Num) -> Num:
    """Smallest signed angle, in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi
