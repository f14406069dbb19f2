"""The explorer observation: egocentric top-down grids of the map and the flown path, and a novelty count.

The paper's state (two Gall-Peters matrices of E_t and the position) has no memory of where the map is
already complete. :class:`ExplorerState` keeps, on a north/east lattice anchored at the mission origin o,
what exploration needs, updated from each step's kept points V_t and the vehicle's position alone (the map
only grows, and every statistic is a count or a maximum, so the result equals a recomputation from O_t
and the whole path, bit for bit; :meth:`ExplorerState.from_history` does that recomputation):

* fine cells of edge ``cell_m`` (C_step by default: the vehicle, moving C_step at a time from o, sits at a
  cell centre); fine cell (i, j) holds north ∈ [(i − ½)·cell_m, (i + ½)·cell_m) from o, east likewise;
* 1 m columns (``column_m``) nested in the fine cells: a column is *mapped* once a map point lies in it;
* voxels of edge ``voxel_m`` on the absolute NED grid (as the coverage metric's cells): the novelty
  reward counts the voxels a step's points occupy for the first time.

:meth:`ExplorerState.grids` returns ``(6, G, G)`` float32, axis 1 north (row G//2 + k is k cells north of
the vehicle), axis 2 east, the vehicle's cell at the centre, at two scales (fine cells, then coarse cells
of ``coarse_factor`` × ``coarse_factor`` fine cells), three channels each:

0. *mapped*: fraction of the cell's columns that hold a map point, in [0, 1];
1. *height*: (highest map point's up − vehicle's up) / ``height_scale_m``, clipped to [−2, 1]; −2 where the
   cell holds no point (an unknown column reads as "no obstacle seen");
2. *visited*: steps that ended in the cell (the start counts) / ``visits_full``, clipped to [0, 1].

Channels 0-2 are the fine scale, 3-5 the coarse one (mapped: the mean, height: the max, visited: the
sum of its fine cells). Beyond ``extent_m`` from o nothing is tracked: cells there read as unknown.
Units: NED metres; "up" is −down.
"""
from __future__ import annotations

import math

import numpy as np

from mission.config import ExplorerConfig

N_CHANNELS = 6
HEIGHT_FLOOR = -2.0
_VOXEL_BIAS = 1 << 20


def voxel_keys(points_ned: np.ndarray, voxel_m: float) -> np.ndarray:
    """(K,) int64 key of each (K, 3) point's voxel on the absolute NED grid (21 bits per axis)."""
    c = np.floor(np.asarray(points_ned, np.float64) / voxel_m).astype(np.int64) + _VOXEL_BIAS
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


class ExplorerState:
    """What the explorer observation remembers of one mission (see the module docstring)."""

    def __init__(self, cfg: ExplorerConfig, origin_ned: np.ndarray):
        self.cfg = cfg
        self.origin_ned = np.asarray(origin_ned, np.float64).reshape(3).copy()
        self.k = int(round(cfg.cell_m / cfg.column_m))               # columns per cell side
        self.g, self.f = int(cfg.grid_cells), int(cfg.coarse_factor)
        self.r = int(math.ceil(cfg.extent_m / cfg.cell_m))           # cells from o to the edge of the area
        self.pad = (self.g * self.f) // 2 + 1                        # crops never leave the arrays
        side = 2 * (self.r + self.pad) + 1
        self.mapped_columns = np.zeros((side * self.k, side * self.k), bool)
        self.mapped = np.zeros((side, side), np.int32)               # mapped columns per cell
        self.max_up = np.full((side, side), -np.inf)
        self.visits = np.zeros((side, side), np.int32)
        self.voxels: set[int] = set()

    # ------------------------------------------------------------------ updates
    def _cells(self, north_east_rel: np.ndarray) -> np.ndarray:
        """(K, 2) fine-cell array indices of (K, 2) north/east offsets from o (may lie outside the area)."""
        return np.floor(north_east_rel / self.cfg.cell_m + 0.5).astype(np.int64) + (self.r + self.pad)

    def add_points(self, points_ned: np.ndarray) -> int:
        """Account for a step's kept points V_t (K, 3); returns how many voxels they occupy for the first time."""
        pts = np.asarray(points_ned, np.float64).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts) == 0:
            return 0
        before = len(self.voxels)
        self.voxels.update(voxel_keys(pts, self.cfg.voxel_m).tolist())
        n_new = len(self.voxels) - before
        rel = pts[:, :2] - self.origin_ned[:2]
        lo, hi = self.pad, self.pad + 2 * self.r                     # tracked cells: [lo, hi]
        cells = self._cells(rel)
        inside = np.all((cells >= lo) & (cells <= hi), axis=1)
        if inside.any():
            rel, cells, up = rel[inside], cells[inside], -pts[inside, 2]
            np.maximum.at(self.max_up, (cells[:, 0], cells[:, 1]), up)
            col = np.floor((rel / self.cfg.cell_m + 0.5 + (self.r + self.pad)) * self.k).astype(np.int64)
            col = np.clip(col, cells * self.k, cells * self.k + self.k - 1)      # the cell decides at an edge
            flat = col[:, 0] * self.mapped_columns.shape[1] + col[:, 1]
            fresh = np.unique(flat[~self.mapped_columns.ravel()[flat]])
            self.mapped_columns.ravel()[fresh] = True
            ci, cj = np.divmod(fresh, self.mapped_columns.shape[1])
            np.add.at(self.mapped, (ci // self.k, cj // self.k), 1)
        return n_new

    def add_position(self, position_ned: np.ndarray) -> None:
        """Count the step that ended at ``position_ned`` (3,) in its cell (ignored outside the area)."""
        i, j = self._cells((np.asarray(position_ned, np.float64)[:2] - self.origin_ned[:2])[None])[0]
        if self.pad <= i <= self.pad + 2 * self.r and self.pad <= j <= self.pad + 2 * self.r:
            self.visits[i, j] += 1

    @classmethod
    def from_history(cls, cfg: ExplorerConfig, origin_ned: np.ndarray, points_ned: np.ndarray,
                     path_ned: np.ndarray) -> "ExplorerState":
        """The state recomputed from the whole map O_t (K, 3) and the path (S, 3) at once."""
        s = cls(cfg, origin_ned)
        s.add_points(points_ned)
        for p in np.asarray(path_ned, np.float64).reshape(-1, 3):
            s.add_position(p)
        return s

    # ------------------------------------------------------------------ the observation
    def grids(self, position_ned: np.ndarray) -> np.ndarray:
        """(6, G, G) float32 grids around ``position_ned`` (3,) (channels in the module docstring)."""
        pos = np.asarray(position_ned, np.float64).reshape(3)
        lo, hi = self.pad, self.pad + 2 * self.r
        ci, cj = np.clip(self._cells((pos[:2] - self.origin_ned[:2])[None])[0], lo, hi)
        up = -pos[2]
        g, f, cols = self.g, self.f, float(self.k * self.k)
        out = np.empty((N_CHANNELS, g, g), np.float32)
        for scale, (half, agg) in enumerate(((g // 2, 1), ((g * f) // 2, f))):
            sl = (slice(ci - half, ci + half + 1), slice(cj - half, cj + half + 1))
            mapped, top, visits = self.mapped[sl] / cols, self.max_up[sl], self.visits[sl]
            if agg > 1:
                mapped = mapped.reshape(g, agg, g, agg).mean(axis=(1, 3))
                top = top.reshape(g, agg, g, agg).max(axis=(1, 3))
                visits = visits.reshape(g, agg, g, agg).sum(axis=(1, 3))
            with np.errstate(invalid="ignore"):
                height = np.where(np.isfinite(top), (top - up) / self.cfg.height_scale_m, HEIGHT_FLOOR)
            out[3 * scale] = mapped
            out[3 * scale + 1] = np.clip(height, HEIGHT_FLOOR, 1.0)
            out[3 * scale + 2] = np.minimum(visits / self.cfg.visits_full, 1.0)
        return out


def grid_shape(cfg: ExplorerConfig) -> tuple[int, int, int]:
    """(C, G, G): the shape of ``obs["grids"]``, C = 6, or 9 with ``view_gain`` (:mod:`.viewgain`'s channels last)."""
    from mission.perception.viewgain import N_GAIN_CHANNELS
    return (N_CHANNELS + (N_GAIN_CHANNELS if cfg.view_gain else 0), int(cfg.grid_cells), int(cfg.grid_cells))
