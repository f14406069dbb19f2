"""Next-best-view with information gain: the strongest classical explorer the learned policy is held to.

Every decision (needs a :class:`DecisionContext`: the onboard map O_t and the pose):

1. **Voxel grid.** The map's points and every scan position so far, on the origin-anchored voxel grid of
   :class:`mission.perception.viewgain.ViewGainMap` (``cell_m``, 2 m): occupied voxels and the free space
   the scans looked through.
2. **Candidates.** Every lattice point reachable in ≤ ``k`` actions (C_step each, holds excluded), through
   moves whose corridor holds no map point (the greedy policy's test: nothing within ``corridor_m`` of the
   segment, up to C_step + 2 m ahead) and within the mission's altitude limits.
3. **Gain.** Each candidate's gain set (:meth:`ViewGainMap.gain_sets`): the voxels, neither occupied nor
   observed, that the LIDAR's own beams (``azimuths`` per channel) would reach from there before a map point,
   the ground or the grid's edge stops them, within the map's box and no higher than its top.
4. **Choice.** A path's score is the size of the union of its viewpoints' gain sets (a voxel seen twice
   counts once). The first move of the best path is taken (ties: the shorter path, then the lower action
   index). When no path gains anything it falls back to the greedy lookahead.

Cost: ~(1 + 6 + 18) candidates × 16 channels × ``azimuths`` rays × (max_range/cell_m) samples, all numpy.
"""
from __future__ import annotations

import numpy as np

from mission.actions import action_names, action_vectors
from mission.config import Config
from mission.decision.interface import DecisionContext
from mission.perception.shield import corridor_blocked
from mission.perception.viewgain import ViewGainMap


class NextBestViewPolicy:
    """Receding-horizon next-best-view on a voxel grid of the onboard map (module docstring)."""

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
        self.elevations_rad, self.azimuths = beam_pattern(cfg.lidar).elevations_rad, int(azimuths)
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
            self.grid = ViewGainMap(self.elevations_rad, self.range_m, self._grid_origin, self.cfg.mdp.altitude_m,
                                    self.cell_m, self.azimuths, self.extent_m, self.height_m)
            self._n_done = 0
        self.grid.add_points(points_ned[self._n_done:])
        self._n_done = len(points_ned)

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
        self.grid.mark_observed(pos)                        # what the scan just taken looked through
        near = pts[np.linalg.norm(pts - pos, axis=1) <= c_step + 2.0 + self.corridor_m] if len(pts) else pts
        nodes, paths = self.candidates(near, pos, origin, c_step)
        if not paths:
            return order
        sets = self.grid.gain_sets(nodes)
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
