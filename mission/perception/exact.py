"""What "distance ≥ δ" and "distance ≤ R" mean numerically, so the fast kernels equal brute force.

The reference that every result of this package must equal is plain float64 numpy::

    r = np.sqrt(((p - q) ** 2).sum(-1))        # (dx*dx + dy*dy) + dz*dz, then a correctly rounded sqrt

The kernels (C, ``_kernels.c``) compute the same ``d2 = (dx*dx + dy*dy) + dz*dz`` in the same
order; they are compiled with ``-ffp-contract=off -fno-fast-math`` (setup.py), so the compiler neither
reorders nor fuses into FMA (GCC would fuse by default on aarch64). Because IEEE sqrt is correctly rounded it is
monotone, so ``sqrt(d2) >= δ`` holds exactly for ``d2`` in ``[t, inf)`` where ``t`` is the smallest
double with ``sqrt(t) >= δ``; likewise ``sqrt(d2) <= R`` holds exactly for ``d2 <= t'`` with ``t'`` the
largest double with ``sqrt(t') <= R``. Comparing ``d2`` to these thresholds gives the reference's answer
bit for bit, without a square root per candidate.
"""
from __future__ import annotations

import math

import numpy as np


def _check_length(value: float, name: str, allow_zero: bool = False) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0.0 or (value == 0.0 and not allow_zero):
        raise ValueError(f"{name} must be a finite number {'≥' if allow_zero else '>'} 0, got {value}")
    return value


def min_d2_at_least(delta_m: float) -> float:
    """The smallest float64 ``t`` with ``sqrt(t) >= delta_m``: ``sqrt(d2) >= δ`` ⇔ ``d2 >= t``."""
    delta = _check_length(delta_m, "delta_m")
    t = delta * delta
    while t > 0.0 and math.sqrt(np.nextafter(t, 0.0)) >= delta:
        t = float(np.nextafter(t, 0.0))
    while math.sqrt(t) < delta:
        t = float(np.nextafter(t, math.inf))
    return t


def max_d2_at_most(radius_m: float) -> float:
    """The largest float64 ``t`` with ``sqrt(t) <= radius_m``: ``sqrt(d2) <= R`` ⇔ ``d2 <= t``."""
    radius = _check_length(radius_m, "radius_m", allow_zero=True)
    t = radius * radius
    while math.sqrt(np.nextafter(t, math.inf)) <= radius:
        t = float(np.nextafter(t, math.inf))
    while math.sqrt(t) > radius:
        t = float(np.nextafter(t, 0.0))
    return t
