"""DQN: the loss, one gradient step, and the online training loop (CleanRL-style, top to bottom).

The paper's preset (Table 1) trains every 5 episodes and hard-copies the target every 10; the ``strong``
preset adds double DQN, dueling heads, n-step returns and prioritised replay and trains every step.
Both run through :func:`train`, whose loop reads top to bottom: act (:func:`epsilon_greedy`), step the
envs (:class:`EnvSlots`), learn (:func:`training_due`, :func:`learn` on a :class:`Learner`), log and
checkpoint, with its counters in :class:`Counters`. Pure helpers (:func:`linear_schedule`,
:func:`td_loss`) are what the tests check against hand-computed values; :func:`gradient_step` is shared
with offline training (CQL); :class:`Learner` with the distributed trainer (:mod:`policy.apex`).
"""
from __future__ import annotations

import copy
import json
import math
import pathlib
import time
from dataclasses import asdict, dataclass, replace
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from mission.config import Config
from policy.networks import QNetwork, make_network, obs_to_tensors, spec_from_config
from policy.replay import Batch, ReplayBuffer
from policy.trainlog import TrainLog


def linear_schedule(start: float, end: float, duration: int, t: int) -> float:
    """``start`` at t = 0, linearly to ``end`` at t = ``duration``, then ``end``."""
    slope = (end - start) / max(1, duration)
    return max(min(start, end), min(max(start, end), start + slope * t))


def td_loss(q_net: QNetwork, target_net: QNetwork, batch: Batch, *, double: bool = False,
            cql_alpha: float = 0.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Importance-weighted Huber TD loss (+ CQL term when ``cql_alpha`` > 0).

    Target: y = R + discount · Q_target(s', a*), a* = argmax Q_target(s') (or argmax Q_online(s') when
    ``double``), the argmax over the moves the shield allows in s' when the batch has ``next_allowed``.
    CQL adds α · mean(logsumexp_a Q(s, a) − Q(s, a_data)). Returns (loss, td_error (B,), Q(s, a) (B,)).
    """
    inputs = [torch.from_numpy(x) for x in batch.inputs()]
    next_inputs = [torch.from_numpy(x) for x in batch.next_inputs()]
    action = torch.from_numpy(batch.action).long()
    q_all = q_net(*inputs)
    q = q_all.gather(1, action[:, None]).squeeze(1)
    with torch.no_grad():
        q_next_target = target_net(*next_inputs)
        allowed = None if batch.next_allowed is None else torch.from_numpy(batch.next_allowed)
        if double:
            a_star = shielded(q_net(*next_inputs), allowed).argmax(dim=1, keepdim=True)
            q_next = q_next_target.gather(1, a_star).squeeze(1)
        else:
            q_next = shielded(q_next_target, allowed).max(dim=1).values
        y = torch.from_numpy(batch.reward) + torch.from_numpy(batch.discount) * q_next
    td = y - q
    loss = (torch.from_numpy(batch.weight) * F.smooth_l1_loss(q, y, reduction="none")).mean()
    if cql_alpha > 0:
        loss = loss + cql_alpha * (torch.logsumexp(q_all, dim=1) - q).mean()
    return loss, td.detach(), q.detach()


def shielded(q: torch.Tensor, allowed: torch.Tensor | None) -> torch.Tensor:
    """Q-values (B, A) with the actions ``allowed`` (B, A) bool marks False set to −inf (None: unchanged)."""
    return q if allowed is None else q.masked_fill(~allowed, float("-inf"))


def gradient_step(q_net: QNetwork, target_net: QNetwork, optimizer: torch.optim.Optimizer, batch: Batch,
                  *, double: bool, max_grad_norm: float, cql_alpha: float = 0.0) -> dict:
    """One Adam step on :func:`td_loss`; returns {"loss", "q_mean", "td_abs"} and the TD errors."""
    loss, td, q = td_loss(q_net, target_net, batch, double=double, cql_alpha=cql_alpha)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(q_net.parameters(), max_grad_norm)
    optimizer.step()
    return {"loss": loss.item(), "q_mean": float(q.mean()), "td_abs": float(td.abs().mean()), "td": td.numpy()}


def make_env(cfg: Config):
    """The in-process gymnasium env of ``sim`` for this config."""
    from sim.env import LidarMappingEnv
    return LidarMappingEnv(cfg)


class Learner:
    """What a DQN learns with: online and target Q-networks, Adam and the replay (both trainers use it).

    Mnih et al. (2015) with the extensions the config switches on: double DQN (van Hasselt et al., 2016),
    dueling heads (Wang et al., 2016), n-step returns and proportional prioritised replay (Schaul et al.,
    2016). :meth:`update` is one gradient step on a sampled batch followed by the priority update.
    """

    def __init__(self, cfg: Config, spec=None):
        tc = cfg.train
        self.tc = tc
        self.spec = spec or spec_from_config(cfg)
        self.q_net = make_network(self.spec)
        if tc.init_policy:
            self._warm_start(tc.init_policy, cfg)
        self.target_net = copy.deepcopy(self.q_net)
        self.optimizer = torch.optim.Adam(self.q_net.parameters(), lr=tc.learning_rate, fused=True)  # one kernel: -0.6 ms/step
        self.buffer = ReplayBuffer(tc.buffer_size, self.spec.n_rows, self.spec.m_cols, n_step=tc.n_step,
                                   gamma=tc.gamma, prioritized=tc.prioritized, alpha=tc.prioritized_alpha,
                                   seed=tc.seed + 2, num_envs=tc.num_envs, grid_shape=self.spec.grid_shape,
                                   shield_actions=self.spec.n_actions if cfg.explorer.shield else 0)

    def _warm_start(self, path: str, cfg: Config) -> None:
        """Load the weights of the saved policy ``path`` (``train.init_policy``) into the online network."""
        from policy.files import PolicyFileError, check_spec, load_q_network
        net, spec = load_q_network(path)
        state = net.state_dict()
        # a policy saved without the view-gain channels, into a config with them: it is checked as the config
        # it was trained in, and the new channels enter through zero weights, so the warm start's Q-values are
        # exactly the saved policy's until training moves them
        widen = 0 < net.spec.grid_channels < self.spec.grid_channels
        check_spec(spec, replace(cfg, explorer=replace(cfg.explorer, view_gain=False)) if widen else cfg, path)
        if widen and replace(net.spec, grid_channels=self.spec.grid_channels) == self.spec:
            w = state["grid_encoder.0.weight"]                                # (out, C_saved, 3, 3)
            added = self.spec.grid_channels - net.spec.grid_channels
            state["grid_encoder.0.weight"] = torch.cat([w, w.new_zeros(w.shape[0], added, *w.shape[2:])], 1)
        elif net.spec != self.spec:
            raise PolicyFileError(f"train.init_policy {path}: its network {net.spec} differs from this "
                                  f"config's {self.spec}")
        self.q_net.load_state_dict(state)

    def update(self, beta: float) -> dict:
        """One gradient step on a batch of ``train.batch_size`` (IS exponent ``beta``); returns its stats."""
        batch = self.buffer.sample(self.tc.batch_size, beta=beta)
        stats = gradient_step(self.q_net, self.target_net, self.optimizer, batch, double=self.tc.double_dqn,
                              max_grad_norm=self.tc.max_grad_norm)
        self.buffer.update_priorities(batch.index, stats["td"])
        return stats

    def sync_target(self) -> None:
        """Hard target update: copy the online network into the target network."""
        self.target_net.load_state_dict(self.q_net.state_dict())

    def state_dict(self, replay_limit: int | None = None) -> dict:
        return {"q_net": self.q_net.state_dict(), "target_net": self.target_net.state_dict(),
                "optimizer": self.optimizer.state_dict(), "replay": self.buffer.state_dict(replay_limit)}

    def load_state_dict(self, state: dict) -> None:
        self.q_net.load_state_dict(state["q_net"])
        self.target_net.load_state_dict(state["target_net"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.buffer.load_state_dict(state["replay"])


@dataclass
class Counters:
    """The single-process loop's counters; a checkpoint stores them as a plain dict (``asdict``)."""
    step: int = 0                     # env steps so far, all envs together
    episode: int = 0                  # finished episodes
    grad_steps: int = 0               # gradient steps so far
    steps_since_train: int = 0        # env steps since the last training round
    episodes_since_train: int = 0     # episodes since the last training round (the paper's schedule)
    episodes_since_target: int = 0    # episodes since the last target update (episode schedule)
    env_time: float = 0.0             # seconds spent stepping the envs
    grad_time: float = 0.0            # seconds spent in gradient steps


@dataclass
class TrainResult:
    run_dir: pathlib.Path
    steps: int
    episodes: int
    gradient_steps: int
    env_steps_per_s: float
    gradient_steps_per_s: float
    q_net: QNetwork


class EnvSlots:
    """The loop's ``num_envs`` envs, each with its current observation and the record of its episode.

    An episode record is {"seed", "actions", "return", "new_points", "length"}: the actions let a resumed
    run rebuild each env exactly where it stood (reset with the seed, replay the actions).
    """

    def __init__(self, cfg: Config, env_fn: Callable[[Config], object], seed_rng: np.random.Generator):
        self.envs = [env_fn(cfg) for _ in range(cfg.train.num_envs)]
        self.obs: list = [None] * len(self.envs)
        self.episodes: list = [None] * len(self.envs)
        self.seed_rng, self.seed_stop = seed_rng, cfg.train.eval_seed_start

    def new_episode(self, i: int) -> None:
        """Reset env ``i`` with a training seed (below the held-out evaluation seeds)."""
        seed = int(self.seed_rng.integers(0, self.seed_stop))
        self.obs[i], _ = self.envs[i].reset(seed=seed)
        self.episodes[i] = {"seed": seed, "actions": [], "return": 0.0, "new_points": 0, "length": 0}

    def restore(self, episodes: list[dict]) -> None:
        """Rebuild every env mid-episode from a checkpoint's records."""
        for i, ep in enumerate(episodes):
            self.obs[i], _ = self.envs[i].reset(seed=ep["seed"])
            for a in ep["actions"]:
                self.obs[i], *_ = self.envs[i].step(a)
            self.episodes[i] = ep

    def step(self, i: int, action: int):
        """Step env ``i``; returns (obs, next_obs, reward, terminated, truncated, info) and records the step."""
        obs = self.obs[i]
        next_obs, reward, terminated, truncated, info = self.envs[i].step(action)
        ep = self.episodes[i]
        ep["actions"].append(action)
        ep["return"] += float(reward)
        ep["length"] += 1
        ep["new_points"] += int(info.get("new_points", 0))
        self.obs[i] = next_obs
        return obs, next_obs, float(reward), bool(terminated), bool(truncated), info

    def close(self) -> None:
        for env in self.envs:
            env.close()


def epsilon_greedy(q_net: QNetwork, observations: list[dict], epsilon: float, rng: np.random.Generator,
                   n_actions: int) -> np.ndarray:
    """(num_envs,) actions: greedy in Q for all envs in one batch, each replaced by a random one w.p. ε.

    With the move shield (``obs["allowed"]``, :mod:`mission.perception.shield`) both the greedy and the
    random action are drawn from the allowed moves only."""
    with torch.no_grad():
        inputs = obs_to_tensors({k: np.stack([o[k] for o in observations]) for k in q_net.spec.input_names})
        greedy = shielded_argmax(q_net(*inputs), observations)
    explore = rng.random(len(observations)) < epsilon
    if "allowed" in observations[0]:
        random_a = np.array([random_allowed(rng, o["allowed"]) for o in observations])
    else:
        random_a = rng.integers(0, n_actions, size=len(observations))
    return np.where(explore, random_a, greedy)


def shielded_argmax(q: torch.Tensor, observations: list[dict]) -> np.ndarray:
    """(B,) argmax of Q (B, A) over the actions each observation's shield allows (all without a shield)."""
    if "allowed" not in observations[0]:
        return q.argmax(dim=1).numpy()
    return shielded(q, torch.as_tensor(np.stack([o["allowed"] for o in observations]) > 0.5)).argmax(dim=1).numpy()


def random_allowed(rng: np.random.Generator, allowed: np.ndarray) -> int:
    """A uniformly random action among those ``allowed`` (A,) marks 1."""
    idx = np.flatnonzero(np.asarray(allowed) > 0.5)
    return int(idx[rng.integers(len(idx))])


def step_envs(envs: EnvSlots, actions: np.ndarray, buffer: ReplayBuffer, c: Counters, log: TrainLog,
              epsilon: float) -> None:
    """Step every env with its action, store the transitions, count and log steps and finished episodes."""
    for i in range(len(envs.envs)):
        obs, next_obs, reward, terminated, truncated, info = envs.step(i, int(actions[i]))
        buffer.add(obs, int(actions[i]), reward, next_obs, terminated, truncated, env_index=i)
        c.step += 1
        c.steps_since_train += 1
        log.step(c.step, reward)
        if terminated or truncated:
            c.episode += 1
            c.episodes_since_train += 1
            c.episodes_since_target += 1
            log.episode(c.step, c.episode, i, envs.episodes[i], info, epsilon)
            envs.new_episode(i)


def training_due(tc, c: Counters) -> bool:
    """A training round is due: every ``train_every_episodes`` episodes (paper) or ``train_every_steps``."""
    due = (c.episodes_since_train >= tc.train_every_episodes if tc.train_every_episodes > 0
           else c.steps_since_train >= tc.train_every_steps)
    return due and c.step >= tc.learning_starts


def learn(learner: Learner, tc, c: Counters) -> list[dict]:
    """One training round: ``gradient_steps`` updates (or one per env step since the last round), with a
    hard target update every ``target_update_every_steps`` gradient steps; returns each update's stats."""
    n_updates = tc.gradient_steps or c.steps_since_train
    stats = []
    for _ in range(n_updates):
        beta = linear_schedule(tc.prioritized_beta_start, 1.0, tc.total_steps, c.step)
        stats.append(learner.update(beta))
        c.grad_steps += 1
        if tc.target_update_every_steps and c.grad_steps % tc.target_update_every_steps == 0:
            learner.sync_target()
    c.steps_since_train, c.episodes_since_train = 0, 0
    return stats


def rates(c: Counters) -> dict:
    """Env steps per second of env time and gradient steps per second of learner time."""
    return {"env_steps_per_s": c.step / max(c.env_time, 1e-9),
            "gradient_steps_per_s": c.grad_steps / max(c.grad_time, 1e-9)}


def train(cfg: Config, run_dir: pathlib.Path, *, resume: bool = False, stop_after_steps: int | None = None,
          env_fn: Callable[[Config], object] = make_env, progress: bool = True) -> TrainResult:
    """Train a DQN online in ``run_dir`` (which holds config.yaml); continue from its checkpoint if ``resume``.

    ``stop_after_steps`` ends early (writing a checkpoint) as an interruption would; resuming from it
    then continues bit-for-bit as if it had never stopped. Writes episodes.csv, train.csv, steps.csv,
    tb/ (TensorBoard), checkpoint.pt, policy.pt + policy.json, policy_early.pt + .json (after the first
    training round, for Fig. 4), summary.json.
    """
    from policy.checkpoint import load_checkpoint, save_checkpoint
    from policy.files import save_policy

    # ---- setup: seeds, learner, envs ------------------------------------------------------------------
    tc = cfg.train
    run_dir = pathlib.Path(run_dir)
    torch.set_num_threads(tc.num_threads)
    torch.manual_seed(tc.seed)
    seed_rng = np.random.default_rng(tc.seed)              # scene seeds of training episodes
    act_rng = np.random.default_rng(tc.seed + 1)           # ε-greedy
    learner = Learner(cfg)
    c = Counters()
    envs = EnvSlots(cfg, env_fn, seed_rng)
    recent: list[float] = []
    if resume:
        state = load_checkpoint(run_dir / "checkpoint.pt")
        learner.load_state_dict(state)
        seed_rng.bit_generator.state, act_rng.bit_generator.state = state["seed_rng"], state["act_rng"]
        c = Counters(**state["counters"])
        envs.restore(state["episodes"])
        torch.set_rng_state(state["torch_rng"])
        recent = list(state["recent"])
    else:
        for i in range(tc.num_envs):
            envs.new_episode(i)
    log = TrainLog(run_dir, c.step if resume else None, recent)
    end = tc.total_steps if stop_after_steps is None else min(tc.total_steps, stop_after_steps)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=tc.total_steps, initial=c.step, unit="step", dynamic_ncols=True)

    def save() -> None:
        save_checkpoint(run_dir / "checkpoint.pt", {
            **learner.state_dict(),
            "seed_rng": seed_rng.bit_generator.state, "act_rng": act_rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(), "counters": asdict(c), "episodes": copy.deepcopy(envs.episodes),
            "recent": list(log.recent), "config": cfg.to_dict()})

    last_ckpt, session_t0 = c.step, time.perf_counter()
    while c.step < end:
        # ---- act: ε-greedy over all envs in one batch -----------------------------------------------
        epsilon = linear_schedule(tc.epsilon_start, tc.epsilon_end, tc.epsilon_decay_steps, c.step)
        actions = epsilon_greedy(learner.q_net, envs.obs, epsilon, act_rng, learner.spec.n_actions)

        # ---- step every env, store transitions ------------------------------------------------------
        t0 = time.perf_counter()
        step_envs(envs, actions, learner.buffer, c, log, epsilon)
        c.env_time += time.perf_counter() - t0

        # ---- learn: every k episodes (paper) or every k steps (strong) -------------------------------
        if training_due(tc, c) and len(learner.buffer) > 0:
            t0 = time.perf_counter()
            stats = learn(learner, tc, c)
            c.grad_time += time.perf_counter() - t0
            if not (run_dir / "policy_early.json").exists():      # Fig. 4: the agent early in learning
                save_policy(run_dir / "policy_early", learner.q_net, cfg)
            row = {k: float(np.mean([s[k] for s in stats])) for k in ("loss", "q_mean", "td_abs")}
            log.train_round({**row, "step": c.step, "gradient_steps": c.grad_steps, **rates(c),
                             "wall_s": f"{time.perf_counter() - session_t0:.3f}"})
        if not tc.target_update_every_steps and c.episodes_since_target >= tc.target_update_every_episodes:
            learner.sync_target()
            c.episodes_since_target = 0

        # ---- log, progress, checkpoint --------------------------------------------------------------
        if c.step % tc.log_every_steps < tc.num_envs:
            log.scalar("explore/epsilon", epsilon, c.step)
        if bar is not None:
            bar.update(tc.num_envs)
            if log.recent:
                bar.set_postfix(ret=f"{np.mean(log.recent):.2f}", eps=f"{epsilon:.2f}", refresh=False)
        if tc.checkpoint_every_steps and c.step - last_ckpt >= tc.checkpoint_every_steps:
            save()
            last_ckpt = c.step

    # ---- finish: checkpoint, policy, summary ------------------------------------------------------------
    save()
    save_policy(run_dir / "policy", learner.q_net, cfg)
    log.close()
    if bar is not None:
        bar.close()
    envs.close()
    r = rates(c)
    summary = {"steps": c.step, "episodes": c.episode, "gradient_steps": c.grad_steps,
               "env_time_s": c.env_time, "gradient_time_s": c.grad_time, **r,
               "recent_mean_return": float(np.mean(log.recent)) if log.recent else math.nan}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return TrainResult(run_dir, c.step, c.episode, c.grad_steps, r["env_steps_per_s"],
                       r["gradient_steps_per_s"], learner.q_net)
