"""Baselines behind :class:`mission.decision.interface.Policy`, and one factory for every policy name.

* ``random``, ``greedy`` and ``nbv`` (next-best-view, :mod:`mission.decision.nbv`) are runtime policies of
  :mod:`mission.decision.runtimes` (reused as they are).
* ``frontier``: a frontier-based explorer on a top-down lattice of the observed map O_t.

The frontier lattice has one node every C_step metres around the vehicle (the places one horizontal
action sequence can reach at the current altitude). A node is *known* when some map point lies in its
C_step × C_step column (its ground or roof has been seen), *blocked* when a map point in that column
reaches up to flight level (within ``clearance_m`` below the vehicle, or higher). A *frontier* is a known,
free node next to an unknown one: the nearest boundary between observed and unobserved space. The
explorer runs a breadth-first search over free nodes (4-neighbour moves = the ±N, ±E actions) and takes
the first move of a shortest path to the nearest frontier. If no frontier is reachable it climbs (when
the action set has −D) or falls back to the greedy policy.
"""
from __future__ import annotations

import pathlib
from collections import deque

import numpy as np

from mission.actions import action_names
from mission.config import Config
from mission.decision.interface import DecisionContext, Policy

_MOVES = {"+N": (1, 0), "+E": (0, 1), "-N": (-1, 0), "-E": (0, -1)}


class FrontierPolicy:
    """Nearest-frontier explorer on the observed map (needs a :class:`DecisionContext`)."""

    def __init__(self, cfg: Config, radius_nodes: int = 30, clearance_m: float = 3.0):
        self.name, self.cfg = "frontier", cfg
        self.names = action_names(cfg.mdp.planar)
        self.radius, self.clearance_m = int(radius_nodes), float(clearance_m)
        from mission.decision.runtimes import GreedyPolicy
        self.fallback = GreedyPolicy(cfg)

    def reset(self, seed: int | None = None) -> None:
        self.fallback.reset(seed)

    def lattice(self, points_ned: np.ndarray, position_ned: np.ndarray, c_step_m: float) -> tuple[np.ndarray, np.ndarray]:
        """``(known, blocked)`` bool grids (2R+1, 2R+1); node (R, R) is the vehicle, axis 0 north, axis 1 east."""
        size = 2 * self.radius + 1
        known = np.zeros((size, size), bool)
        blocked = np.zeros((size, size), bool)
        if len(points_ned):
            rel = (points_ned[:, :2] - position_ned[:2]) / c_step_m
            ij = np.floor(rel + 0.5).astype(np.int64) + self.radius
            inside = np.all((ij >= 0) & (ij < size), axis=1)
            ij, high = ij[inside], points_ned[inside, 2] <= position_ned[2] + self.clearance_m
            known[ij[:, 0], ij[:, 1]] = True
            blocked[ij[high, 0], ij[high, 1]] = True
        return known, blocked

    def plan(self, known: np.ndarray, blocked: np.ndarray) -> str | None:
        """Name of the first move toward the nearest reachable frontier, or None if there is none."""
        size, r = known.shape[0], self.radius
        free = ~blocked
        first: dict[tuple[int, int], str] = {}
        queue: deque = deque()
        for name, (di, dj) in _MOVES.items():
            node = (r + di, r + dj)
            if free[node]:
                first[node] = name
                queue.append(node)
        while queue:
            i, j = queue.popleft()
            if known[i, j]:
                for di, dj in _MOVES.values():
                    a, b = i + di, j + dj
                    if not (0 <= a < size and 0 <= b < size) or not known[a, b]:
                        return first[(i, j)]
            else:
                return first[(i, j)]          # an unknown free node next to known space is a frontier too
            for di, dj in _MOVES.values():
                nb = (i + di, j + dj)
                if 0 <= nb[0] < size and 0 <= nb[1] < size and free[nb] and nb not in first and nb != (r, r):
                    first[nb] = first[(i, j)]
                    queue.append(nb)
        return None

    def preference(self, obs: dict[str, np.ndarray], context: DecisionContext | None = None) -> list[int]:
        order = self.fallback.preference(obs, context)
        if context is None:
            return order
        pos = np.asarray(context.position_ned, np.float64)
        known, blocked = self.lattice(np.asarray(context.map.points), pos, float(context.c_step_m))
        move = self.plan(known, blocked)
        if move is None and "-D" in self.names and -(pos[2] - context.origin_ned[2]) < self.cfg.mdp.max_altitude_m:
            move = "-D"
        if move is None:
            return order
        best = self.names.index(move)
        return [best] + [a for a in order if a != best]

    def act(self, obs: dict[str, np.ndarray], context: DecisionContext | None = None) -> int:
        return self.preference(obs, context)[0]


def make_policy(name: str, cfg: Config, seed: int | None = 0) -> Policy:
    """``random``, ``greedy``, ``frontier``, ``nbv``, or a trained policy file: ``NAME.pt``/``NAME.ts`` with
    ``NAME.json``, or an exported ``NAME.json``/``NAME.onnx``/stem (run as the controller runs it)."""
    from mission.decision.runtimes import load_policy
    if name == "frontier":
        return FrontierPolicy(cfg)
    if name in ("random", "greedy", "nbv"):
        return load_policy(name, cfg, seed)
    path = pathlib.Path(name)
    if path.suffix in (".pt", ".ts") or path.with_suffix(".pt").is_file():
        from policy.files import DQNPolicy
        return DQNPolicy.load(path if path.suffix in (".pt", ".ts") else path.with_suffix(".pt"), cfg)
    return load_policy(name, cfg, seed)
