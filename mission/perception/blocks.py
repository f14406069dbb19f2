"""Per-block bounding boxes of the map, so range queries skip far points without touching them.

Map points arrive scan by scan and are spatially coherent, so every run of ``BLOCK`` consecutive map
points gets an axis-aligned box ``boxes[b] = (min_n, min_e, min_d, max_n, max_e, max_d)`` ((B, 6)
float64). A query tests the boxes first, then only the points of the boxes that can hold a hit.
"""
from __future__ import annotations

import numpy as np

from mission.perception._clib import lib, ptr

BLOCK_SHIFT = 8
BLOCK = 1 << BLOCK_SHIFT  # map points per box (as BLOCK in _kernels.c)


def _check_pts(pts: np.ndarray, n_pts: int) -> None:
    if pts.ndim != 2 or pts.shape[1] != 3 or not 0 <= n_pts <= pts.shape[0]:
        raise ValueError(f"pts must be (K, 3) holding at least {n_pts} points, got {pts.shape}")


def update_boxes(boxes, pts, start, stop):
    """Grow the boxes of points ``pts[start:stop]`` (a block's box starts at its first point)."""
    _check_pts(pts, stop)
    if boxes.ndim != 2 or boxes.shape[1] != 6 or boxes.shape[0] < n_blocks(stop) or not 0 <= start <= stop:
        raise ValueError(f"boxes must be (≥ {n_blocks(stop)}, 6), got {boxes.shape}; start {start}, stop {stop}")
    lib.update_boxes(ptr(boxes, np.float64, True), ptr(pts, np.float64), int(start), int(stop))


def near_blocks(boxes, n_blocks_, x, y, z, radius):
    """Indices (int64) of the blocks whose box comes within ``radius`` of (x, y, z), conservatively.

    The box gap is compared with a radius inflated by 1e-6 relative, far beyond the rounding of the
    few float operations involved, so a block holding a point with computed ``r <= radius`` always passes.
    """
    if boxes.ndim != 2 or boxes.shape[1] != 6 or not 0 <= n_blocks_ <= boxes.shape[0]:
        raise ValueError(f"boxes must be (≥ {n_blocks_}, 6), got {boxes.shape}")
    out = np.empty(n_blocks_, np.int64)
    k = lib.near_blocks(ptr(boxes, np.float64), int(n_blocks_), float(x), float(y), float(z), float(radius),
                        out.ctypes.data)
    return out[:k]


def within_indices(pts, n_pts, blocks, x, y, z, max_d2):
    """Indices (int64, ascending) of map points with ``(dx*dx + dy*dy) + dz*dz <= max_d2``."""
    _check_pts(pts, n_pts)
    blocks = check_blocks(blocks, n_pts)
    out = np.empty(blocks.shape[0] * BLOCK, np.int64)
    k = lib.within_indices(ptr(pts, np.float64), int(n_pts), ptr(blocks, np.int64), blocks.shape[0],
                           float(x), float(y), float(z), float(max_d2), out.ctypes.data)
    return out[:k]


def check_blocks(blocks: np.ndarray, n_pts: int) -> np.ndarray:
    """``blocks`` as C-contiguous int64 block indices, each < ``n_blocks(n_pts)`` (else ``ValueError``)."""
    blocks = np.ascontiguousarray(blocks, dtype=np.int64)
    if blocks.ndim != 1:
        raise ValueError(f"blocks must be a 1-D index array, got shape {blocks.shape}")
    if blocks.size and (blocks.min() < 0 or blocks.max() >= n_blocks(n_pts)):
        raise ValueError(f"block indices must lie in 0..{n_blocks(n_pts) - 1}")
    return blocks


def n_blocks(n_pts: int) -> int:
    """Number of blocks that ``n_pts`` map points fill."""
    return -(-n_pts // BLOCK)
