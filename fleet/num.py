"""Elementary functions that take a Python float or a numpy array.

The guided law and the paths are written once, on components, with these: a single vessel runs
them on plain floats (math, fast, no numpy per-call overhead), a sweep or a 100-ship benchmark on
arrays (numpy, one row per ship). math and numpy's SIMD arctan may differ in the last bit, so a
given run uses one path throughout (vessels: floats; see VesselCore).
"""

from __future__ import annotations

import math

import numpy as np

_F = float
Num = float | np.ndarray  # a Python float (one vessel) or a numpy array (one row per vessel)


def sin(x: Num) -> Num:
    return math.sin(x) if x.__class__ is _F else np.sin(x)


def cos(x: Num) -> Num:
    return math.cos(x) if x.__class__ is _F else np.cos(x)


def sqrt(x: Num) -> Num:
    return math.sqrt(x) if x.__class__ is _F else np.sqrt(x)


def arctan(x: Num) -> Num:
    return math.atan(x) if x.__class__ is _F else np.arctan(x)


def arctan2(y: Num, x: Num) -> Num:
    return math.atan2(y, x) if x.__class__ is _F and y.__class__ is _F else np.arctan2(y, x)


def zeros_like(x: Num) -> Num:
    return 0.0 if x.__class__ is _F else np.zeros_like(x)


def ones_like(x: Num) -> Num:
    return 1.0 if x.__class__ is _F else np.ones_like(x)


def wrap_pi(a: Num) -> Num:
    """Smallest signed angle, in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi
