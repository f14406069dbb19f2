"""Replay memory: uniform or prioritised sampling, with n-step returns folded in at insertion.

A stored transition is ``(obs, action, R, next_obs, discount)`` where, for an n-step return started at t
with k = min(n, steps left in the episode) rewards,

    R        = Σ_{i<k} γ^i r_{t+i}
    next_obs = s_{t+k}
    discount = γ^k, or 0 when the episode *terminated* within those k steps (a truncation bootstraps)

so the TD target is always ``R + discount · max_a Q_target(next_obs, a)``; with the move shield the max runs
over the actions ``next_obs["allowed"]`` allows (stored as ``next_allowed``), the only ones the policy takes.

Matrices are kept as float16 (their values lie in [0, a few]; 2^-11 relative error) to keep a 10⁵ buffer
in a few hundred MB. Sampling uses the buffer's own numpy Generator, which is part of its state.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass
class Batch:
    """A sampled mini-batch. Shapes: matrices (B,2,n,m), position (B,3), others (B,)."""
    matrices: np.ndarray
    position: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_matrices: np.ndarray
    next_position: np.ndarray
    discount: np.ndarray
    weight: np.ndarray        # importance-sampling weights (all 1 for uniform sampling)
    index: np.ndarray         # slots, for update_priorities
    grids: np.ndarray | None = None        # (B, C, G, G) with the explorer observation, else None
    next_grids: np.ndarray | None = None
    next_allowed: np.ndarray | None = None  # (B, A) bool: the moves the shield allows in s' (explorer.shield)

    def inputs(self) -> tuple[np.ndarray, ...]:
        """The network's inputs for s: (matrices, position[, grids])."""
        return (self.matrices, self.position) + (() if self.grids is None else (self.grids,))

    def next_inputs(self) -> tuple[np.ndarray, ...]:
        """The network's inputs for s' (the n-step successor)."""
        return (self.next_matrices, self.next_position) + (() if self.next_grids is None else (self.next_grids,))


@dataclass
class Transitions:
    """K n-step transitions as arrays: matrices (K,2,n,m) float16, position (K,3) float32, action (K,)
    int64, reward (K,) float32 (the n-step return R), next_matrices, next_position, discount (K,) float32."""
    matrices: np.ndarray
    next_matrices: np.ndarray
    position: np.ndarray
    next_position: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    discount: np.ndarray
    grids: np.ndarray | None = None          # (K, C, G, G) float16 with the explorer observation, else None
    next_grids: np.ndarray | None = None
    next_allowed: np.ndarray | None = None   # (K, A) bool with the move shield, else None

    def __len__(self) -> int:
        return len(self.action)


class SumTree:
    """Binary sum tree over ``capacity`` non-negative priorities: O(log N) update and prefix search."""

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        size = 1
        while size < self.capacity:
            size *= 2
        self.size = size
        self.levels = size.bit_length() - 1                 # depth of the leaves below the root
        self.tree = np.zeros(2 * size, dtype=np.float64)

    def set(self, index: np.ndarray, value: np.ndarray) -> None:
        """Set leaves ``index`` (K,) to ``value`` (K,) (a repeated index keeps its last value) and
        recompute their ancestors level by level: the tree is a function of its leaves alone."""
        index = np.atleast_1d(np.asarray(index, np.int64))
        value = np.atleast_1d(np.asarray(value, np.float64))
        if len(index) > 1:                                   # the last occurrence of each index wins
            order = np.argsort(index, kind="stable")
            last = np.append(index[order][1:] != index[order][:-1], True)
            index, value = index[order][last], value[order][last]
        j = index + self.size
        self.tree[j] = value
        for _ in range(self.levels):
            j >>= 1
            self.tree[j] = self.tree[2 * j] + self.tree[2 * j + 1]

    def get(self, index: np.ndarray) -> np.ndarray:
        return self.tree[np.asarray(index) + self.size]

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def find(self, mass: np.ndarray) -> np.ndarray:
        """For each ``mass`` (K,) in [0, total): the first index whose prefix sum exceeds it (K,) int64.

        One descent for all K at once: at each level go right, subtracting the left child's sum, iff the
        mass is not below it and the right subtree is not empty; else go left."""
        m = np.array(mass, np.float64).reshape(-1)
        j = np.ones(len(m), np.int64)
        tree = self.tree
        for _ in range(self.levels):
            j <<= 1
            left = tree[j]
            right = (m >= left) & (tree[j + 1] > 0.0)
            m -= left * right
            j += right
        return np.minimum(j - self.size, self.capacity - 1)


class NStepAccumulator:
    """Turns one env's stream of 1-step transitions into n-step ones (see the module docstring)."""

    def __init__(self, n: int, gamma: float):
        if n < 1:
            raise ValueError(f"n_step must be ≥ 1, got {n}")
        self.n, self.gamma = int(n), float(gamma)
        self.pending: deque = deque()

    def push(self, obs: dict, action: int, reward: float, next_obs: dict, terminated: bool,
             truncated: bool) -> list[tuple]:
        """Add one step; returns the n-step transitions that are now complete."""
        self.pending.append((obs, int(action), float(reward)))
        out = []
        if len(self.pending) == self.n:
            out.append(self._emit(next_obs, terminated))
            self.pending.popleft()
        if terminated or truncated:
            while self.pending:
                out.append(self._emit(next_obs, terminated))
                self.pending.popleft()
        return out

    def _emit(self, next_obs: dict, terminated: bool) -> tuple:
        ret, g = 0.0, 1.0
        for _, _, r in self.pending:
            ret += g * r
            g *= self.gamma
        obs, action, _ = self.pending[0]
        return obs, action, ret, next_obs, 0.0 if terminated else g

    def reset(self) -> None:
        self.pending.clear()


class ReplayBuffer:
    """Ring buffer of n-step transitions; ``prioritized`` switches to proportional prioritised replay.

    ``add`` takes one env step of env ``env_index`` (so each of several envs keeps its own n-step window).
    ``grid_shape`` (C, G, G) also stores the explorer observation's ``grids`` (float16); ``shield_actions``
    A > 0 also stores ``next_obs["allowed"]`` (A,) as bool, for the shielded TD target.
    """

    def __init__(self, capacity: int, n_rows: int, m_cols: int, *, n_step: int = 1, gamma: float = 0.99,
                 prioritized: bool = False, alpha: float = 0.6, seed: int = 0, num_envs: int = 1,
                 eps: float = 1e-6, grid_shape: tuple[int, int, int] | None = None, shield_actions: int = 0):
        if capacity < 1:
            raise ValueError(f"replay capacity must be ≥ 1, got {capacity}")
        self.capacity, self.n_step, self.gamma = int(capacity), int(n_step), float(gamma)
        self.prioritized, self.alpha, self.eps = bool(prioritized), float(alpha), float(eps)
        shape = (self.capacity, 2, n_rows, m_cols)
        self.matrices = np.zeros(shape, np.float16)
        self.next_matrices = np.zeros(shape, np.float16)
        self.position = np.zeros((self.capacity, 3), np.float32)
        self.next_position = np.zeros((self.capacity, 3), np.float32)
        gshape = (self.capacity, *grid_shape) if grid_shape else (0, 0, 0, 0)
        self.grids = np.zeros(gshape, np.float16)           # the explorer grids (values in [-2, 1])
        self.next_grids = np.zeros(gshape, np.float16)
        self.next_allowed = np.ones((self.capacity if shield_actions else 0, max(int(shield_actions), 1)), bool)
        self.arrays = _ARRAYS + (("grids", "next_grids") if grid_shape else ()) + (("next_allowed",) if shield_actions else ())
        self.action = np.zeros(self.capacity, np.int64)
        self.reward = np.zeros(self.capacity, np.float32)
        self.discount = np.zeros(self.capacity, np.float32)
        self.pos, self.full = 0, False
        self.tree = SumTree(self.capacity) if self.prioritized else None
        self.max_priority = 1.0
        self.rng = np.random.default_rng(seed)
        self.windows = [NStepAccumulator(self.n_step, self.gamma) for _ in range(num_envs)]

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def add(self, obs: dict, action: int, reward: float, next_obs: dict, terminated: bool,
            truncated: bool, env_index: int = 0) -> int:
        """Record one env step; returns how many n-step transitions were stored."""
        done = self.windows[env_index].push(obs, action, reward, next_obs, terminated, truncated)
        for t in done:
            self._store(*t)
        return len(done)

    def _store(self, obs: dict, action: int, ret: float, next_obs: dict, discount: float) -> None:
        i = self.pos
        self.matrices[i] = obs["matrices"]
        self.position[i] = obs["position"]
        self.action[i] = action
        self.reward[i] = ret
        self.next_matrices[i] = next_obs["matrices"]
        self.next_position[i] = next_obs["position"]
        self.discount[i] = discount
        if len(self.grids):
            self.grids[i] = obs["grids"]
            self.next_grids[i] = next_obs["grids"]
        if len(self.next_allowed):
            self.next_allowed[i] = np.asarray(next_obs["allowed"]) > 0.5
        if self.tree is not None:
            self.tree.set(np.array([i]), np.array([self.max_priority ** self.alpha]))
        self.pos = (i + 1) % self.capacity
        self.full = self.full or self.pos == 0

    def extend(self, t: "Transitions", priority: np.ndarray | None = None) -> np.ndarray:
        """Store K ready-made n-step transitions at once (what an Ape-X actor sends); returns their slots (K,).

        ``priority`` (K,): initial priorities |δ| computed by the actor (stored as (|δ| + eps)^α); None
        gives each the largest priority so far, as :meth:`add` does. The n-step windows are not touched.
        """
        k = len(t.action)
        slots = (self.pos + np.arange(k)) % self.capacity
        new_pos, fills = int((self.pos + k) % self.capacity), self.pos + k >= self.capacity
        if k > self.capacity:                                # only the last `capacity` survive anyway
            keep = np.arange(k - self.capacity, k)
            t = Transitions(*(None if getattr(t, f) is None else getattr(t, f)[keep]
                              for f in _ARRAYS + ("grids", "next_grids", "next_allowed")))
            slots, k = slots[keep], self.capacity
        for name in _ARRAYS:
            getattr(self, name)[slots] = getattr(t, name)
        if t.grids is not None and len(getattr(self, "grids", ())):   # a buffer with the explorer grids
            self.grids[slots] = t.grids
            self.next_grids[slots] = t.next_grids
        if t.next_allowed is not None and len(self.next_allowed):
            self.next_allowed[slots] = t.next_allowed
        if self.tree is not None:
            if priority is None:
                p = np.full(k, self.max_priority)
            else:
                p = np.abs(np.asarray(priority, np.float64))[-k:] + self.eps
                self.max_priority = max(self.max_priority, float(p.max()))
            self.tree.set(slots, p ** self.alpha)
        self.full = self.full or fills
        self.pos = new_pos
        return slots

    def probabilities(self) -> np.ndarray:
        """(len,) sampling probability of each stored slot: uniform, or p_i^α / Σ p^α."""
        n = len(self)
        if self.tree is None:
            return np.full(n, 1.0 / n)
        p = self.tree.get(np.arange(n))
        return p / p.sum()

    def sample(self, batch_size: int, beta: float = 1.0) -> Batch:
        """A batch of ``batch_size`` transitions (with replacement); β is the IS exponent (prioritised)."""
        n = len(self)
        if n == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        if self.tree is None:
            idx = self.rng.integers(0, n, size=batch_size)
            weight = np.ones(batch_size, np.float32)
        else:
            total = self.tree.total
            edges = np.linspace(0.0, total, batch_size + 1)
            mass = self.rng.uniform(edges[:-1], edges[1:])
            idx = self.tree.find(np.minimum(mass, np.nextafter(total, 0.0)))
            prob = self.tree.get(idx) / total
            w = (n * prob) ** (-beta)
            weight = (w / w.max()).astype(np.float32)
        grids = ((self.grids[idx].astype(np.float32), self.next_grids[idx].astype(np.float32)) if len(self.grids)
                 else (None, None))
        return Batch(self.matrices[idx].astype(np.float32), self.position[idx], self.action[idx],
                     self.reward[idx], self.next_matrices[idx].astype(np.float32), self.next_position[idx],
                     self.discount[idx], weight, idx, *grids,
                     self.next_allowed[idx] if len(self.next_allowed) else None)

    def update_priorities(self, index: np.ndarray, td_error: np.ndarray) -> None:
        """Set the priorities of sampled slots to |δ| + eps (no-op for uniform replay)."""
        if self.tree is None:
            return
        p = np.abs(np.asarray(td_error, np.float64)) + self.eps
        self.max_priority = max(self.max_priority, float(p.max()))
        self.tree.set(index, p ** self.alpha)

    # ---- checkpointing ------------------------------------------------------------------------------
    def state_dict(self, limit: int | None = None) -> dict:
        """Everything needed to continue bit-for-bit (arrays, cursor, priorities, RNG, n-step windows).

        ``limit``: keep only the ``limit`` most recent transitions (and their priorities), re-laid from
        slot 0 in insertion order; loading such a state gives a smaller but consistent buffer.
        """
        n = len(self)
        if limit is not None and limit < n:
            order = (self.pos - limit + np.arange(limit)) % self.capacity
            tree = None
            if self.tree is not None:
                small = SumTree(self.capacity)
                small.set(np.arange(limit), self.tree.get(order))
                tree = small.tree
            return {"arrays": {k: getattr(self, k)[order].copy() for k in self.arrays},
                    "pos": limit % self.capacity, "full": limit == self.capacity,
                    "max_priority": self.max_priority, "tree": tree, "rng": self.rng.bit_generator.state,
                    "windows": [list(w.pending) for w in self.windows]}
        return {"arrays": {k: getattr(self, k)[:n].copy() for k in self.arrays},
                "pos": self.pos, "full": self.full, "max_priority": self.max_priority,
                "tree": None if self.tree is None else self.tree.tree.copy(),
                "rng": self.rng.bit_generator.state,
                "windows": [list(w.pending) for w in self.windows]}

    def load_state_dict(self, state: dict) -> None:
        for k in self.arrays:
            a = state["arrays"][k]
            getattr(self, k)[:len(a)] = a
        self.pos, self.full, self.max_priority = int(state["pos"]), bool(state["full"]), float(state["max_priority"])
        if self.tree is not None:
            self.tree.tree[:] = state["tree"]
        self.rng.bit_generator.state = state["rng"]
        for w, pending in zip(self.windows, state["windows"]):
            w.pending = deque(pending)


_ARRAYS = ("matrices", "next_matrices", "position", "next_position", "action", "reward", "discount")
