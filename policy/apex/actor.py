"""An Ape-X actor: its own env and ε, a local copy of the Q-network, n-step transitions with initial priorities.

``collect(k)`` steps the env ``k`` times ε-greedily and returns one batch (:class:`Experience`): the n-step
transitions completed meanwhile (:class:`policy.replay.Transitions`, matrices float16) with their initial
priorities |δ| = |R + γ^k max_a Q(s', a) − Q(s, a)| under the actor's own network, as Ape-X computes
them (double DQN's argmax and the target network live on the learner; with one network the double target
is the max), plus the episodes that ended.

With ``apex.demonstrator`` (a planner: ``nbv``, ``greedy``, ``frontier``), the ladder's first
``apex.demonstrator_envs`` rungs are flown by that planner instead of the network. Their transitions are
packed, prioritised and learned from as any other: DQN's target max_a Q(s', a) does not depend on who chose
a, so a planner's flights show the learner states and returns its own ε-greedy flights would not reach
(Hester et al., 2018, *Deep Q-learning from Demonstrations*, without the margin loss).

Plain Python: :mod:`policy.apex.remote` runs it as a Ray actor; the benchmark also runs it in-process to
measure what distribution costs.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from mission.config import build_config
from policy import networks
from policy.dqn import random_allowed, shielded, shielded_argmax
from policy.networks import QNetwork, spec_from_config
from policy.replay import NStepAccumulator, Transitions


def epsilon_ladder(n: int, epsilon: float = 0.4, alpha: float = 7.0) -> list[float]:
    """Ape-X's per-actor exploration: ε_i = ε^(1 + α·i/(N−1)) for i = 0 … N−1 (one actor: ε)."""
    if n < 1:
        raise ValueError(f"the ε ladder needs at least one actor, got {n}")
    if n == 1:
        return [float(epsilon)]
    return [float(epsilon ** (1.0 + alpha * i / (n - 1))) for i in range(n)]


def actor_rungs(workers: int, envs_per_actor: int, epsilon: float = 0.4, alpha: float = 7.0) -> list[list[float]]:
    """The ladder over all ``workers × envs_per_actor`` envs, dealt out round-robin: actor i steps the envs of
    rungs i, i + N, i + 2N, … so every actor holds explorers and exploiters, and losing one actor loses
    no end of the ladder. (Ape-X's ladder needs many envs; on a few cores they live in a few actors.)"""
    if envs_per_actor < 1:
        raise ValueError(f"an actor needs at least one env, got envs_per_actor={envs_per_actor}")
    ladder = epsilon_ladder(workers * envs_per_actor, epsilon, alpha)
    return [ladder[i::workers] for i in range(workers)]


def demonstrated(actor: int, n_envs: int, workers: int, demonstrator_envs: int) -> list[bool]:
    """Which of actor ``actor``'s ``n_envs`` envs the demonstrator flies: env j holds rung actor + j·workers
    (:func:`actor_rungs`' deal), and rungs 0 … ``demonstrator_envs`` − 1, the most exploratory, are its."""
    workers = max(int(workers), int(actor) + 1)
    return [int(actor) + j * workers < int(demonstrator_envs) for j in range(int(n_envs))]


@dataclass
class Experience:
    """One actor batch. ``transitions`` (K n-step transitions) and ``priority`` (K,) |δ|; ``episodes``: one
    dict per episode that ended (seed, return, length, new_points, total_points, coverage, collision, and
    batch_step: the step of this batch that ended it, 1 … steps);
    ``steps`` env steps taken; ``wall_s`` / ``cpu_s`` spent on them in the actor (CPU: the whole process)."""
    actor: int
    transitions: Transitions
    priority: np.ndarray
    episodes: list[dict]
    steps: int
    wall_s: float
    cpu_s: float
    weights_version: int
    where: dict = field(default_factory=dict)     # node id and pid, filled in by the Ray side


def pack(items: list[tuple], grids: bool = False, allowed: bool = False) -> Transitions:
    """n-step tuples (obs, action, R, next_obs, discount) as arrays (matrices float16, as the replay keeps
    them); ``grids``: the observations also carry the explorer's ``grids`` (stored float16 too); ``allowed``:
    they carry the move shield's ``allowed``, kept for s' as bool (the shielded TD target)."""
    if not items:
        return Transitions(*(np.zeros((0,)) for _ in range(7)))
    extra = {}
    if grids:
        extra = {"grids": np.stack([t[0]["grids"] for t in items]).astype(np.float16),
                 "next_grids": np.stack([t[3]["grids"] for t in items]).astype(np.float16)}
    if allowed:
        extra["next_allowed"] = np.stack([t[3]["allowed"] for t in items]) > 0.5
    return Transitions(**extra,
        matrices=np.stack([t[0]["matrices"] for t in items]).astype(np.float16),
        next_matrices=np.stack([t[3]["matrices"] for t in items]).astype(np.float16),
        position=np.stack([t[0]["position"] for t in items]).astype(np.float32),
        next_position=np.stack([t[3]["position"] for t in items]).astype(np.float32),
        action=np.array([t[1] for t in items], np.int64),
        reward=np.array([t[2] for t in items], np.float32),
        discount=np.array([t[4] for t in items], np.float32))


class Actor:
    """One actor. ``config``: a :meth:`mission.config.Config.to_dict`; ``seed``: entropy of its RNG (scene
    seeds below ``train.eval_seed_start``, exploration); ``epsilon``: its rung of :func:`epsilon_ladder`, or
    one rung per env it steps (a list: see :func:`actor_rungs`). Its envs take turns, one step each, with
    one batched forward pass for all of them."""

    def __init__(self, config: dict, index: int, epsilon: float | list[float], seed: list[int]):
        torch.set_num_threads(1)
        from sim.env import LidarMappingEnv
        self.cfg = build_config(config, source="apex learner")
        self.index = int(index)
        self.epsilons = [float(e) for e in (epsilon if isinstance(epsilon, (list, tuple)) else [epsilon])]
        if not self.epsilons:
            raise ValueError("an actor needs at least one ε (one env)")
        tc, ax = self.cfg.train, self.cfg.apex
        self.spec = spec_from_config(self.cfg)
        self.inputs = tuple(getattr(self.spec, "input_names", ("matrices", "position")))
        self.net = getattr(networks, "make_network", QNetwork)(self.spec).eval()
        self.envs = [LidarMappingEnv(self.cfg, scene_pool_size=ax.scene_pool_size,
                                     scene_pool_refresh_episodes=ax.scene_pool_refresh_episodes)
                     for _ in self.epsilons]
        self.rng = np.random.default_rng(np.random.SeedSequence([int(s) for s in seed]))
        self.windows = [NStepAccumulator(tc.n_step, tc.gamma) for _ in self.epsilons]
        self.planners = [None] * len(self.envs)                           # the demonstrator, per env it flies
        if ax.demonstrator:
            from policy.baselines import make_policy
            flags = demonstrated(self.index, len(self.envs), ax.workers, ax.demonstrator_envs)
            self.planners = [make_policy(ax.demonstrator, self.cfg, seed=None) if f else None for f in flags]
        self.weights_version = -1
        self._turn = 0                                                   # the env whose step comes next
        self.obs: list[dict] = [{} for _ in self.epsilons]
        self.episodes: list[dict] = [{} for _ in self.epsilons]
        for j in range(len(self.envs)):
            self._new_episode(j)

    def set_weights(self, state: dict, version: int) -> None:
        """Load the learner's published weights ({name: array}) as version ``version``."""
        self.net.load_state_dict({k: torch.tensor(np.asarray(v)) for k, v in state.items()})
        self.weights_version = int(version)

    def collect(self, steps: int) -> Experience:
        """Take ``steps`` env steps in all (the envs in turn, ε-greedily); return the completed n-step
        transitions and the episodes that ended (each with its env's ``epsilon`` and ``env`` index)."""
        t0, c0 = time.perf_counter(), time.process_time()
        done_items: list[tuple] = []
        episodes: list[dict] = []
        taken, n_envs = 0, len(self.envs)
        while taken < int(steps):
            active = [(self._turn + k) % n_envs for k in range(min(n_envs, int(steps) - taken))]
            self._turn = (self._turn + len(active)) % n_envs            # a short round goes on where it stopped
            for j, a in zip(active, self._act(active)):
                taken += 1
                next_obs, reward, terminated, truncated, info = self.envs[j].step(a)
                done_items += self.windows[j].push(self.obs[j], a, float(reward), next_obs, terminated, truncated)
                ep = self.episodes[j]
                ep["return"] += float(reward)
                ep["length"] += 1
                ep["new_points"] += int(info.get("new_points", 0))
                if terminated or truncated:
                    episodes.append({**ep, "batch_step": taken, "total_points": int(info.get("total_points", 0)),
                                     "coverage": float(info.get("coverage", float("nan"))),
                                     "collision": bool(info.get("collision", False))})
                    self._new_episode(j)
                else:
                    self.obs[j] = next_obs
        transitions = pack(done_items, grids="grids" in self.inputs, allowed=self.cfg.explorer.shield)
        priority = self.priorities(transitions)
        return Experience(self.index, transitions, priority, episodes, taken,
                          time.perf_counter() - t0, time.process_time() - c0, self.weights_version)

    def priorities(self, t: Transitions) -> np.ndarray:
        """(K,) |R + discount · max_a Q(s', a) − Q(s, a)| under this actor's network (the max over the moves
        the shield allows in s', when it is on)."""
        if len(t) == 0:
            return np.zeros(0)
        now = {"matrices": t.matrices, "position": t.position, "grids": t.grids}
        nxt = {"matrices": t.next_matrices, "position": t.next_position, "grids": t.next_grids}
        with torch.inference_mode():
            q = self.net(*(torch.from_numpy(now[k].astype(np.float32)) for k in self.inputs))
            q_sa = q.gather(1, torch.from_numpy(t.action)[:, None]).squeeze(1)
            q_next = self.net(*(torch.from_numpy(nxt[k].astype(np.float32)) for k in self.inputs))
            q_next = shielded(q_next, None if t.next_allowed is None else torch.from_numpy(t.next_allowed))
            q_next = q_next.max(dim=1).values
            td = torch.from_numpy(t.reward) + torch.from_numpy(t.discount) * q_next - q_sa
        return td.abs().numpy().astype(np.float64)

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def _act(self, envs: list[int]) -> list[int]:
        """The actions of these envs: a demonstrator's move where one flies the env, else ε-greedy, with one
        forward pass for those that act greedily (with the move shield, both greedy and random actions are
        allowed moves)."""
        observations = [self.obs[j] for j in envs]
        explore = [self.planners[j] is None and self.rng.random() < self.epsilons[j] for j in envs]
        shield = "allowed" in observations[0]
        actions = [(random_allowed(self.rng, o["allowed"]) if shield else int(self.rng.integers(self.spec.n_actions)))
                   if x else -1 for o, x in zip(observations, explore)]
        for i, j in enumerate(envs):
            if self.planners[j] is not None:
                actions[i] = int(self.planners[j].act(observations[i], self.envs[j].decision_context()))
        greedy = [i for i, x in enumerate(explore) if not x and actions[i] < 0]
        if greedy:
            with torch.inference_mode():
                q = self.net(*(torch.as_tensor(np.stack([observations[i][k] for i in greedy]), dtype=torch.float32)
                               for k in self.inputs))
            for i, a in zip(greedy, shielded_argmax(q, [observations[i] for i in greedy]).tolist()):
                actions[i] = int(a)
        return actions

    def _new_episode(self, j: int) -> None:
        seed = int(self.rng.integers(0, self.cfg.train.eval_seed_start))   # never a held-out evaluation seed
        self.obs[j], _ = self.envs[j].reset(seed=seed)
        self.windows[j].reset()
        planner = self.planners[j]
        if planner is not None:
            planner.reset(seed)
        self.episodes[j] = {"seed": seed, "return": 0.0, "length": 0, "new_points": 0, "env": j,
                            "epsilon": self.epsilons[j] if planner is None else 0.0,   # a planner takes no random move
                            "policy": planner.name if planner is not None else "network"}
