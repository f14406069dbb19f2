"""Next-best-view with information gain: the strongest classical explorer the learned policy is held to.

Every decision (needs a :class:`DecisionContext`: the onboard map O_t and the pose):

1. **Column grid.** The map points within ``max_range_m + k·C_step`` of the vehicle are binned into
   north/east columns of edge ``cell_m`` (2 m) around it; a column is *known* once it holds a point, and
   its *top* is its highest point (up). Unknown columns are treated as free (optimistic) ground-level space.
2. **Candidates.** Every lattice point reachable in ≤ ``k`` actions (C_step each, holds excluded), through
   moves whose corridor holds no map point (the greedy policy's test: nothing within ``corridor_m`` of the
   segment, up to C_step + 2 m ahead) and within the mission's altitude limits.
3. **Gain.** From each candidate, the LIDAR's own beams (its channel elevations, ``azimuths`` evenly
   spaced azimuths, level mount) are marched through the grid every ``cell_m`` up to ``max_range_m``. A
   ray stops where it meets a known column at or below that column's top (it hits mapped surface) or the
   ground (up ≤ 0). The candidate's gain set is the unknown columns its rays reach before stopping, at up
   ≤ ``max_surface_up_m`` (where a surface could still hide), the ground column where a ray stops included.
4. **Choice.** A path's score is the size of the union of its viewpoints' gain sets (a column seen twice
   counts once). The first move of the best path is taken (ties: the shorter path, then the lower action
   index). When no path gains anything it falls back to the greedy lookahead.

Cost: ~(1 + 6 + 18) candidates × 16 channels × ``azimuths`` rays × (max_range/cell_m) samples, all numpy.
"""
from __future__ import annotations

import math

import numpy as np

from mission.actions import action_names, action_vectors
from mission.config import Config
from mission.decision.interface import DecisionContext
from mission.perception.shield import corridor_blocked


class NextBestViewPolicy:
    """Receding-horizon next-best-view on a column grid of the onboard map (module docstring)."""

    def __init__(self, cfg: Config, k: int = 2, cell_m: float = 2.0, azimuths: int = 16,
                 extent_m: float = 300.0, height_m: float = 100.0, corridor_m: float = 2.0):
        from mission.lidar.models import beam_pattern
        from mission.decision.runtimes import GreedyPolicy
        self.name, self.cfg = "nbv", cfg
        self.k, self.cell_m, self.corridor_m = int(k), float(cell_m), float(corridor_m)
        self.names = action_names(cfg.mdp.planar)
        self.vectors = action_vectors(cfg.mdp.planar)
        self.hold = self.names.index("hold")
        self.range_m = float(cfg.lidar.max_range_m)
        el = np.asarray(beam_pattern(cfg.lidar).elevations_rad, np.float64)
        az = np.arange(int(azimuths)) * (2 * math.pi / int(azimuths))
        e, a = np.meshgrid(el, az, indexing="ij")
        self.dirs_ned = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), -np.sin(e)], -1).reshape(-1, 3)
        dt = 1.25 * self.cell_m
        self.t = np.arange(1, int(self.range_m / dt) + 1) * dt              # (S,) metres along a ray
        self.fallback = GreedyPolicy(cfg)
        self.extent_m, self.height_m = float(extent_m), float(height_m)
        self.last_gain = 0
        self._grid_origin, self._n_done = None, 0

    def reset(self, seed: int | None = None) -> None:
        self.fallback.reset(seed)
        self._grid_origin = None

    # ------------------------------------------------------------------ pieces
    def _update_grid(self, points_ned: np.ndarray, origin_ned: np.ndarray) -> None:
        """Bring the origin-anchored voxel grid up to date with the map (new points are appended at its end)."""
        if self._grid_origin is None or not np.array_equal(self._grid_origin, origin_ned) or len(points_ned) < self._n_done:
            self._grid_origin = np.asarray(origin_ned, np.float64).copy()
            self._ground_down = self._grid_origin[2] + self.cfg.mdp.altitude_m      # the start is altitude_m up
            self.half = int(math.ceil(self.extent_m / self.cell_m))
            self.shape = (2 * self.half + 1, 2 * self.half + 1, int(math.ceil(self.height_m / self.cell_m)))
            self.occupied = np.zeros(self.shape, bool)
            self.observed = np.zeros(self.shape, bool)
            self._n_done = 0
            self._box_lo = self._box_hi = None
        new = np.asarray(points_ned[self._n_done:], np.float64)
        self._n_done = len(points_ned)
        if len(new):
            lo, hi = new.min(0), new.max(0)
            self._box_lo = np.minimum(self._box_lo, lo) if self._box_lo is not None else lo
            self._box_hi = np.maximum(self._box_hi, hi) if self._box_hi is not None else hi
            ijk = self._voxels(new)
            ok = np.all((ijk >= 0) & (ijk < self.shape), axis=1)
            self.occupied[tuple(ijk[ok].T)] = True

    def _voxels(self, points_ned: np.ndarray) -> np.ndarray:
        """Integer voxel indices (..., 3) of absolute NED points (..., 3): north, east, height above ground."""
        ne = np.floor((points_ned[..., :2] - self._grid_origin[:2]) / self.cell_m + 0.5).astype(np.int64) + self.half
        k = np.floor((self._ground_down - points_ned[..., 2]) / self.cell_m).astype(np.int64)
        return np.concatenate([ne, k[..., None]], -1)

    def candidates(self, near: np.ndarray, pos: np.ndarray, origin: np.ndarray, c_step: float):
        """``(nodes (C, 3) NED, paths)``: lattice points within k free moves; each path is (first move, node ids)."""
        up_lo, up_hi = self.cfg.mdp.min_altitude_m, self.cfg.mdp.max_altitude_m
        nodes, index = [pos.copy()], {(0, 0, 0): 0}
        paths: list[tuple[int, tuple[int, ...]]] = []
        frontier = [((0, 0, 0), pos.copy(), None, ())]
        for _ in range(self.k):
            nxt = []
            for key, p, first, ids in frontier:
                for a, vec in enumerate(self.vectors):
                    if a == self.hold:
                        continue
                    q = p + vec * c_step
                    alt = -q[2]                                   # above home (down = 0), as the env clips
                    if not up_lo - 1e-6 <= alt <= up_hi + 1e-6:
                        continue
                    if corridor_blocked(near, p, vec, c_step, self.corridor_m):
                        continue
                    k2 = tuple(int(round(x)) for x in np.add(key, vec))
                    if k2 not in index:
                        index[k2] = len(nodes)
                        nodes.append(q)
                    f = a if first is None else first
                    path = ids + (index[k2],)
                    paths.append((f, path))
                    nxt.append((k2, q, f, path))
            frontier = nxt
        return np.array(nodes), paths

    def _rays(self, nodes: np.ndarray):
        """March the beams from each node (C, 3) NED: ``(ijk (C, R, S, 3), flat ids, reach mask (C, R, S))``,
        reach = the samples up to and including where each ray stops (step 3). Works in voxel units."""
        v0 = np.empty_like(nodes)                                                # nodes in voxel units
        v0[:, :2] = (nodes[:, :2] - self._grid_origin[:2]) / self.cell_m + 0.5 + self.half
        v0[:, 2] = (self._ground_down - nodes[:, 2]) / self.cell_m
        dv = self.dirs_ned * np.array([1.0, 1.0, -1.0]) / self.cell_m            # (R, 3) per metre
        v = v0[:, None, None, :].astype(np.float32) + (dv[None, :, None, :] * self.t[None, None, :, None]).astype(np.float32)
        ijk = np.floor(v).astype(np.int32)                                       # (C, R, S, 3)
        shape = np.array(self.shape, np.int32)
        inside = np.all((ijk >= 0) & (ijk < shape), axis=-1)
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
        _, flat, reach = self._rays(np.asarray(position_ned, np.float64)[None])
        self.observed.ravel()[flat[reach]] = True

    def gain_sets(self, nodes: np.ndarray) -> list[np.ndarray]:
        """Per node (C, 3) NED: the sorted ids of the unknown voxels in the mapped area its rays would see."""
        ijk, flat, reach = self._rays(nodes)
        lo, hi = self._voxels(self._box_lo[None])[0], self._voxels(self._box_hi[None])[0]
        i, j, k = ijk[..., 0], ijk[..., 1], ijk[..., 2]
        keep = (reach & ~self.occupied.ravel()[flat] & ~self.observed.ravel()[flat] & (i >= lo[0]) & (i <= hi[0])
                & (j >= lo[1]) & (j <= hi[1]) & (k <= lo[2]))       # lo holds the smallest down: the top
        return [np.unique(flat[c][keep[c]]) for c in range(len(nodes))]

    # ------------------------------------------------------------------ the decision
    def preference(self, obs: dict[str, np.ndarray], context: DecisionContext | None = None) -> list[int]:
        order = self.fallback.preference(obs, context)
        if context is None:
            return order
        pos = np.asarray(context.position_ned, np.float64)
        origin = np.asarray(context.origin_ned, np.float64)
        c_step = float(context.c_step_m)
        pts = np.asarray(context.map.points)
        self._update_grid(pts, origin)
        if len(pts) == 0:
            return order
        self.mark_observed(pos)                             # what the scan just taken looked through
        near = pts[np.linalg.norm(pts - pos, axis=1) <= c_step + 2.0 + self.corridor_m] if len(pts) else pts
        nodes, paths = self.candidates(near, pos, origin, c_step)
        if not paths:
            return order
        sets = self.gain_sets(nodes)
        best, best_key = None, None
        for first, ids in paths:
            seen = sets[ids[0]]
            for n in ids[1:]:
                seen = np.union1d(seen, sets[n])
            key = (-len(seen), len(ids), first)
            if best_key is None or key < best_key:
                best, best_key = first, key
        self.last_gain = -best_key[0]
        if self.last_gain == 0:
            return order
        return [best] + [a for a in order if a != best]

    def act(self, obs: dict[str, np.ndarray], context: DecisionContext | None = None) -> int:
        return self.preference(obs, context)[0]
