"""View gain: which space the LIDAR has looked through, and how much unknown space a scan from elsewhere would see.

The onboard map O_t holds only hits; where the map is complete also needs the free space each scan looked
through. :class:`ViewGainMap` keeps both on one voxel grid anchored at the mission origin o (edge ``cell_m``,
2 m by default; north/east within ``extent_m`` of o, height above the ground from 0 to ``height_m``; the ground
is ``altitude_m`` below o, where every mission starts):

* **occupied**: a voxel holding a map point (:meth:`add_points`, with each step's kept points V_t);
* **observed**: a voxel some scan's rays crossed or stopped in (:meth:`mark_observed`, at each scan position).

Rays are the LIDAR's own beams (its channel elevations, ``azimuths`` evenly spaced azimuths, level mount),
marched every 1.25 ``cell_m`` up to the sensor's ``range_m``. A ray stops in the first occupied voxel, below
the ground (up < 0) or at the grid's edge. A viewpoint's *gain set* (:meth:`gain_sets`) is the voxels its rays
reach that are neither occupied nor observed, inside the box the map spans so far and no higher than its
highest point (where a surface could still hide): what a scan from there would see for the first time,
given the map.

The next-best-view planner (:mod:`mission.decision.nbv`) scores its paths by these sets; the explorer
observation's view-gain channels (:func:`view_gain_grids`) report their sizes around the vehicle. Both the
env and the controller update the grid in the same order (a step's points, then its scan position), so they
compute the same gains. Units: NED metres.
"""
from __future__ import annotations

import math

import numpy as np

from mission.actions import action_names, action_vectors

GAIN_FULL = 2000                 # a view gain of this many voxels reads 1.0 in the view-gain channels
N_GAIN_CHANNELS = 3


class ViewGainMap:
    """Occupied and observed voxels of one mission, and view gains (module docstring)."""

    def __init__(self, elevations_rad, range_m: float, origin_ned: np.ndarray, altitude_m: float,
                 cell_m: float = 2.0, azimuths: int = 16, extent_m: float = 300.0, height_m: float = 100.0):
        self.cell_m, self.range_m = float(cell_m), float(range_m)
        el = np.asarray(elevations_rad, np.float64)
        az = np.arange(int(azimuths)) * (2 * math.pi / int(azimuths))
        e, a = np.meshgrid(el, az, indexing="ij")
        self.dirs_ned = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), -np.sin(e)], -1).reshape(-1, 3)
        dt = 1.25 * self.cell_m
        self.t = np.arange(1, int(self.range_m / dt) + 1) * dt              # (S,) metres along a ray
        dv = self.dirs_ned * np.array([1.0, 1.0, -1.0]) / self.cell_m          # (R, 3) voxels per metre
        self._steps = (dv[:, None, :] * self.t[None, :, None]).astype(np.float32)   # (R, S, 3) voxels
        self.origin_ned = np.asarray(origin_ned, np.float64).reshape(3).copy()
        self.ground_down = self.origin_ned[2] + float(altitude_m)
        self.half = int(math.ceil(float(extent_m) / self.cell_m))
        self.shape = (2 * self.half + 1, 2 * self.half + 1, int(math.ceil(float(height_m) / self.cell_m)))
        self.occupied = np.zeros(self.shape, bool)
        self.observed = np.zeros(self.shape, bool)
        self.box_lo = self.box_hi = None                                      # the map's NED bounding box

    def add_points(self, points_ned: np.ndarray) -> None:
        """Mark the voxels of (K, 3) NED points occupied and grow the map's box."""
        new = np.asarray(points_ned, np.float64).reshape(-1, 3)
        new = new[np.all(np.isfinite(new), axis=1)]
        if not len(new):
            return
        lo, hi = new.min(0), new.max(0)
        self.box_lo = np.minimum(self.box_lo, lo) if self.box_lo is not None else lo
        self.box_hi = np.maximum(self.box_hi, hi) if self.box_hi is not None else hi
        ijk = self.voxels(new)
        ok = np.all((ijk >= 0) & (ijk < self.shape), axis=1)
        self.occupied[tuple(ijk[ok].T)] = True

    def voxels(self, points_ned: np.ndarray) -> np.ndarray:
        """Integer voxel indices (..., 3) of absolute NED points (..., 3): north, east, height above ground."""
        ne = np.floor((points_ned[..., :2] - self.origin_ned[:2]) / self.cell_m + 0.5).astype(np.int64) + self.half
        k = np.floor((self.ground_down - points_ned[..., 2]) / self.cell_m).astype(np.int64)
        return np.concatenate([ne, k[..., None]], -1)

    def _rays(self, nodes: np.ndarray):
        """March the beams from each node (C, 3) NED: ``(ijk (C, R, S, 3), flat ids, reach mask (C, R, S))``,
        reach = the samples up to and including where each ray stops. Works in voxel units."""
        v0 = np.empty_like(nodes)                                                # nodes in voxel units
        v0[:, :2] = (nodes[:, :2] - self.origin_ned[:2]) / self.cell_m + 0.5 + self.half
        v0[:, 2] = (self.ground_down - nodes[:, 2]) / self.cell_m
        v = v0[:, None, None, :].astype(np.float32) + self._steps[None]         # (C, R, S, 3) float32
        ijk = np.floor(v).astype(np.int32)
        shape = np.array(self.shape, np.int32)
        inside = ((ijk[..., 0] >= 0) & (ijk[..., 0] < shape[0]) & (ijk[..., 1] >= 0) & (ijk[..., 1] < shape[1])
                  & (ijk[..., 2] >= 0) & (ijk[..., 2] < shape[2]))
        ground = v[..., 2] < 0.0                                                 # below the ground plane
        ijk = np.minimum(np.maximum(ijk, 0), shape - 1)
        flat = (ijk[..., 0] * shape[1] + ijk[..., 1]) * shape[2] + ijk[..., 2]
        hit = self.occupied.ravel()[flat] & inside
        stop = hit | ground | ~inside
        first = np.where(stop.any(-1), stop.argmax(-1), stop.shape[-1])          # (C, R) first stopping sample
        reach = (np.arange(stop.shape[-1])[None, None, :] <= first[..., None]) & inside
        return ijk, flat, reach

    def mark_observed(self, position_ned: np.ndarray) -> None:
        """The voxels the scan at ``position_ned`` (3,) looked through are observed (free or mapped)."""
        _, flat, reach = self._rays(np.asarray(position_ned, np.float64).reshape(1, 3))
        self.observed.ravel()[flat[reach]] = True

    def gain_sets(self, nodes: np.ndarray) -> list[np.ndarray]:
        """Per node (C, 3) NED: the sorted flat ids of the voxels in its gain set (module docstring)."""
        nodes = np.asarray(nodes, np.float64).reshape(-1, 3)
        if self.box_lo is None:
            return [np.zeros(0, np.int64) for _ in range(len(nodes))]
        ijk, flat, reach = self._rays(nodes)
        lo, hi = self.voxels(self.box_lo[None])[0], self.voxels(self.box_hi[None])[0]
        i, j, k = ijk[..., 0], ijk[..., 1], ijk[..., 2]
        keep = (reach & ~self.occupied.ravel()[flat] & ~self.observed.ravel()[flat] & (i >= lo[0]) & (i <= hi[0])
                & (j >= lo[1]) & (j <= hi[1]) & (k <= lo[2]))       # lo holds the smallest down: the top
        return [np.unique(flat[c][keep[c]]) for c in range(len(nodes))]


def move_gains(gains: ViewGainMap, position_ned: np.ndarray, c_step_m: float, planar: bool,
               min_altitude_m: float, max_altitude_m: float) -> np.ndarray:
    """(A,) int64, in :mod:`mission.actions` order: |gain set| of the point each move ends at, C_step away;
    −1 for hold and for a move whose target altitude leaves [``min_altitude_m``, ``max_altitude_m``]
    (altitude above home = −down, as the env clips)."""
    pos = np.asarray(position_ned, np.float64).reshape(3)
    names, vectors = action_names(planar), action_vectors(planar)
    to = pos + c_step_m * vectors
    ok = np.array([n != "hold" and min_altitude_m - 1e-6 <= -q[2] <= max_altitude_m + 1e-6 for n, q in zip(names, to)])
    out = np.full(len(names), -1, np.int64)
    out[ok] = [len(s) for s in gains.gain_sets(to[ok])]
    return out


def view_gain_grids(gains: ViewGainMap, position_ned: np.ndarray, grid_cells: int, c_step_m: float, planar: bool,
                    min_altitude_m: float, max_altitude_m: float) -> np.ndarray:
    """(3, G, G) float32: the view gains of the viewpoints one C_step move away, on the explorer's fine grid (row
    G//2 + k is k C_step north of the vehicle, column G//2 + k east; the vehicle at the centre), each as
    log(1 + |gain set|) / log(1 + ``GAIN_FULL``), clipped to 1 (a log: late in a mission a few dozen voxels
    is what is left to find):

    0. *level*: in the four cells next to the centre, that of the point one horizontal move away; 0 elsewhere;
    1. *above*: at the centre, that of the point one C_step up; 0 elsewhere, where it leaves
       [``min_altitude_m``, ``max_altitude_m``] (altitude above home = −down) and when ``planar``;
    2. *below*: likewise, one C_step down.
    """
    c = int(grid_cells) // 2
    cell = {"+N": (0, c + 1, c), "+E": (0, c, c + 1), "-N": (0, c - 1, c), "-E": (0, c, c - 1),
            "-D": (1, c, c), "+D": (2, c, c)}
    out = np.zeros((N_GAIN_CHANNELS, int(grid_cells), int(grid_cells)), np.float32)
    counts = move_gains(gains, position_ned, c_step_m, planar, min_altitude_m, max_altitude_m)
    for name, n in zip(action_names(planar), counts):
        if n >= 0:
            out[cell[name]] = min(math.log1p(n) / math.log1p(GAIN_FULL), 1.0)
    return out
