"""The observation matrices M_d, M_c (Eq. 1-4): E_t projected onto equal-area (Gall-Peters) cells.

For each y ∈ E_t, with (x', y', z') = y − x as (north, east, up) (up = −down) and r = ‖y − x‖:
u = atan2(y', x') ∈ [−π, π], v = 2 z'/r ∈ [−2, 2]; row i = ceil((u + π)/(2π/n)), column
j = ceil((v + 2)/(4/m)), clamped to 1..n and 1..m and stored 0-based (i − 1, j − 1).
A point at r = 0 (at the vehicle itself) is taken as u = 0, v = 0 (north, level) and binned by the
same formulas, so nothing divides by zero.
"""
from __future__ import annotations

import math

import numpy as np

from mission.config import c_max
from mission.perception import blocks
from mission.perception._clib import lib, ptr
from mission.perception.exact import max_d2_at_most
from mission.perception.neighbourhood import as_position, candidate_blocks, check_map
from mission.perception.pointmap import PointMap


# The kernels are in C (_kernels.c: fast_atan2, row_of, bin_points); this is what they assume.
# atan on [0, 1] as x·P(x²), |error| ≤ 1e-5 rad (Abramowitz & Stegun 4.4.47); checked in the tests.
_A = (0.9998660, -0.3302995, 0.1801410, -0.0851330, 0.0208351)   # as A0..A4 in _kernels.c
ATAN_ERROR_BOUND = 3e-5  # what the row decision assumes, 3× the polynomial's bound (also in _kernels.c)


def fast_atan2(y: float, x: float) -> float:
    """atan2(y, x) within ATAN_ERROR_BOUND (exact at the origin)."""
    return lib.fast_atan2(float(y), float(x))


def row_of(dn: float, de: float, n: int, w: float, inv_w: float, margin: float) -> int:
    """1-based row ``ceil((atan2(de, dn) + π)/w)`` before clamping, exactly as that formula gives it.

    A fast atan2 decides unless it lies within its error bound of a bin edge; there the exact
    ``atan2`` decides.
    """
    return lib.row_of(float(dn), float(de), int(n), float(w), float(inv_w), float(margin))


def _bin(pts, n_pts, cand, x, y, z, max_d2, n, m, count, min_r):
    """Accumulate count and min r per cell over the candidate blocks' points within range.

    Map points are spatially coherent, so most points share the previous point's row: that is
    certified by two cross products with the row's edge directions (the point must lie inside the
    wedge by more than 1e-9 rad, far beyond the rounding of the reference formula, which needs
    n ≥ 3 so a wedge is under π wide); otherwise :func:`row_of` computes it. Columns are
    ``ceil((v + 2)/(4/m))`` with v = 2·up/r (up = −down), clamped; r = 0 gives u = 0, v = 0.
    """
    if pts.ndim != 2 or pts.shape[1] != 3 or not 0 <= n_pts <= pts.shape[0]:
        raise ValueError(f"_bin: pts must be (K, 3) holding at least {n_pts} points, got {pts.shape}")
    if count.shape != (n, m) or min_r.shape != (n, m):
        raise ValueError(f"_bin: count and min_r must be ({n}, {m})")
    cand = blocks.check_blocks(cand, n_pts)
    lib.bin_points(ptr(pts, np.float64), int(n_pts), ptr(cand, np.int64), cand.shape[0], float(x), float(y),
                   float(z), float(max_d2), int(n), int(m), ptr(count, np.int64, True),
                   ptr(min_r, np.float64, True))


def observe(map_: PointMap, position: np.ndarray, n: int, m: int, c_range_m: float,
            delta_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(density, closeness): two (n, m) float32 matrices of E_t seen from ``position`` (3,) NED.

    density = |M(i,j)| / C_max with C_max = ceil(4π C_range² / (n m δ²)) (:func:`mission.config.c_max`);
    closeness = min r of the cell / C_range, 1.0 for an empty cell. E_t is every map point with
    ‖y − x‖ ≤ ``c_range_m`` (float64 numpy distance, exactly). Rows follow the azimuth
    u = atan2(east, north) from −π (south) through west, north (u = 0), east to +π; columns go from straight
    down (v = −2, column 0) to straight up (v = +2, column m − 1). A map point at the vehicle's
    exact position (r = 0) counts as u = 0, v = 0, i.e. in row ceil(n/2) − 1, column ceil(m/2) − 1
    as the formulas compute them in float64.
    """
    check_map(map_, "observe")
    pos = as_position(position)
    for name, value in (("n", n), ("m", m)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"observe: {name} must be an integer ≥ 1, got {value!r}")
    for name, value in (("c_range_m", c_range_m), ("delta_m", delta_m)):
        try:
            ok = math.isfinite(float(value)) and float(value) > 0.0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"observe: {name} must be a finite number > 0, got {value!r}")
    n, m, c_range = int(n), int(m), float(c_range_m)
    count = np.zeros((n, m), np.int64)
    min_r = np.full((n, m), np.inf)
    cand = candidate_blocks(map_, pos, c_range)
    _bin(map_._pts, len(map_), cand, pos[0], pos[1], pos[2], max_d2_at_most(c_range), n, m, count, min_r)
    density = (count / c_max(c_range, n, m, float(delta_m))).astype(np.float32)
    closeness = np.where(count > 0, min_r / c_range, 1.0).astype(np.float32)
    return density, closeness
