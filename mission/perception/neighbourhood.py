"""E_t: the map points within a radius of the vehicle (the whole map O_t, not only the last scan)."""
from __future__ import annotations

import math

import numpy as np

from mission.perception import blocks
from mission.perception.exact import max_d2_at_most
from mission.perception.pointmap import PointMap


def as_position(position: np.ndarray, what: str = "position") -> np.ndarray:
    """A (3,) finite float64 NED position, or ``ValueError`` naming ``what`` is wrong."""
    try:
        pos = np.asarray(position, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what} must be 3 numbers (north, east, down): {e}") from None
    if pos.shape != (3,):
        raise ValueError(f"{what} must have shape (3,) (north, east, down), got {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise ValueError(f"{what} must be finite, got {pos.tolist()}")
    return pos


def check_map(map_: PointMap, what: str) -> None:
    if not isinstance(map_, PointMap):
        raise TypeError(f"{what}: map must be a mission.perception.PointMap, got {type(map_).__name__}")


def candidate_blocks(map_: PointMap, pos: np.ndarray, radius_m: float) -> np.ndarray:
    """(B,) int64 indices of the map's point blocks that may hold points within ``radius_m``."""
    n = len(map_)
    return blocks.near_blocks(map_._boxes, blocks.n_blocks(n), pos[0], pos[1], pos[2], float(radius_m))


def within_indices(map_: PointMap, position: np.ndarray, radius_m: float) -> np.ndarray:
    """(K,) int64 ascending indices into ``map_.points`` of the points with ‖y − x‖ ≤ ``radius_m``.

    ‖y − x‖ is ``np.sqrt(((y - x) ** 2).sum(-1))`` in float64, exactly (see :mod:`.exact`).
    """
    check_map(map_, "points_within")
    pos = as_position(position)
    radius = float(radius_m)
    if not math.isfinite(radius) or radius < 0.0:
        raise ValueError(f"points_within: radius_m must be a finite number ≥ 0, got {radius_m!r}")
    cand = candidate_blocks(map_, pos, radius)
    return blocks.within_indices(map_._pts, len(map_), cand, pos[0], pos[1], pos[2], max_d2_at_most(radius))


def points_within(map_: PointMap, position: np.ndarray, radius_m: float) -> np.ndarray:
    """E_t: (K, 3) float64 points of O_t with ‖y − x‖ ≤ ``radius_m`` of ``position`` (3,), map order."""
    return map_._pts[within_indices(map_, position, radius_m)]


def any_point_below(map_: PointMap, position: np.ndarray, lateral_m: float) -> bool:
    """Whether O_t holds a point y below ``position`` x (3,), NED: y_down > x_down and
    ``np.hypot(y_n − x_n, y_e − x_e) ≤ lateral_m`` (the column the vehicle would descend into).

    Only the blocks whose box reaches below x within ``lateral_m`` of its vertical are read (the box gap is
    compared with ``lateral_m`` inflated by 1e-6 relative, so no block holding a hit is skipped); the test on
    their points is the brute-force one, so the answer is exact.
    """
    check_map(map_, "any_point_below")
    pos = as_position(position)
    n = len(map_)
    if n == 0:
        return False
    boxes = map_._boxes[:blocks.n_blocks(n)]
    gap_n = np.maximum(np.maximum(boxes[:, 0] - pos[0], pos[0] - boxes[:, 3]), 0.0)
    gap_e = np.maximum(np.maximum(boxes[:, 1] - pos[1], pos[1] - boxes[:, 4]), 0.0)
    reach = float(lateral_m) * (1 + 1e-6) + 1e-9
    gap = np.hypot(gap_n, gap_e)
    cand = np.flatnonzero((boxes[:, 5] > pos[2]) & (gap <= reach))
    for b in cand[np.argsort(gap[cand], kind="stable")]:     # the blocks straight below first: most hit
        pts = map_._pts[b * blocks.BLOCK:min((b + 1) * blocks.BLOCK, n)]
        below = pts[:, 2] > pos[2]
        if np.any(np.hypot(pts[below, 0] - pos[0], pts[below, 1] - pos[1]) <= lateral_m):
            return True
    return False
