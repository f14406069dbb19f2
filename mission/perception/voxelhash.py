"""Algorithm 1's kernels (C, ``_kernels.c``): a voxel hash over the map with cells of side ``s`` (≥ 2δ).

Layout (all arrays are owned by :class:`mission.perception.PointMap`):

- ``pts``   (cap, 3) float64: the map points, insertion order.
- ``nxt``   (cap,) int32: ``nxt[i]`` is the next point of the same cell as point ``i`` (−1 ends the chain).
- ``table`` (2**b,) int32: open addressing with linear probing; a slot holds the index of the *head*
  point of one cell, or −1. No keys are stored: a slot's cell is recomputed from its head point.
  A cell's first slot keeps neighbours together: its 2×2×2 block of cells hashes to a bucket of 8
  slots (32 bytes) and the cell's corner in the block picks the slot, so the ≤ 8 cells a query
  touches mostly share one or two cache lines. The table doubles before it is half full.

A point's cell is ``clamp(floor(x * inv_s))`` per axis, clamped to ±CELL_LIMIT so that huge
coordinates cannot overflow the integer key (clamping is monotone, so it never hides a neighbour; it
only crowds the outermost cells, i.e. coordinates beyond ±CELL_LIMIT·s get slower, never wrong).
Every candidate within δ of x lies in the cells ``floor((x − δ')·inv_s) .. floor((x + δ')·inv_s)``
per axis, with ``δ' = δ(1 + 1e-6) + 1e-12|x|`` inflated beyond any rounding of the subtraction.
The kernels take C-contiguous arrays (checked here) and float64/int64 scalars; the hashing wraps in
uint64 exactly as the former numba kernels' int64 arithmetic did, so the table layout is unchanged.
"""
from __future__ import annotations

import numpy as np

from mission.perception._clib import lib, ptr

CELL_LIMIT = float(2 ** 30)  # as CELL_LIMIT in _kernels.c


def insert_scan(pts, nxt, table, n_pts, n_cells, max_cells, scan, kept, start, inv_s, delta, min_d2):
    """Algorithm 1 over ``scan[start:]`` (N, 3) in order, appending kept points to ``pts``.

    ``kept`` (N,) bool receives V_t. A point is kept iff ``d2 >= min_d2`` (see :mod:`.exact`) to every
    map point and every point kept before it. Stops before a point that would need a new cell when
    ``n_cells == max_cells``, or a kept point when ``pts`` is full (the caller grows the table or the
    point arrays and calls again from the returned index). Returns ``(stop, n_pts, n_cells, n_nonfinite)``.
    """
    if pts.ndim != 2 or pts.shape[1] != 3 or scan.ndim != 2 or scan.shape[1] != 3:
        raise ValueError("insert_scan: pts and scan must be (K, 3) and (N, 3)")
    if nxt.shape[0] < pts.shape[0] or kept.shape[0] != scan.shape[0] or not 0 <= n_pts <= pts.shape[0]:
        raise ValueError("insert_scan: nxt, kept or n_pts do not fit pts and scan")
    size = table.shape[0]
    if size < 8 or size & (size - 1):
        raise ValueError(f"insert_scan: the table size must be a power of two ≥ 8, got {size}")
    if not 0 <= n_cells <= max_cells < size or not 0 <= start <= scan.shape[0]:
        raise ValueError("insert_scan: need 0 ≤ n_cells ≤ max_cells < table size (a full table never ends a "
                         "probe) and 0 ≤ start ≤ N")
    state = np.array([n_pts, n_cells, 0], np.int64)
    stop = lib.insert_scan(ptr(pts, np.float64, True), pts.shape[0], ptr(nxt, np.int32, True),
                           ptr(table, np.int32, True), size, state.ctypes.data, int(max_cells),
                           ptr(scan, np.float64), scan.shape[0], ptr(kept, np.bool_, True), int(start),
                           float(inv_s), float(delta), float(min_d2))
    return int(stop), int(state[0]), int(state[1]), int(state[2])


def rehash(old, pts, new, inv_s):
    """Move every cell head of table ``old`` into the empty table ``new`` (chains stay as they are)."""
    size = new.shape[0]
    if size < 8 or size & (size - 1) or size < old.shape[0] or pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError("rehash: new must be a power-of-two table at least as large as old; pts (K, 3)")
    lib.rehash(ptr(old, np.int32), old.shape[0], ptr(pts, np.float64), ptr(new, np.int32, True), size,
               float(inv_s))
