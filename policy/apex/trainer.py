"""The Ape-X learner loop (the driver): ingest actor batches, learn flat out, publish weights, log, checkpoint.

    aerolidar train --config strong --workers 4                  # a local Ray on this machine
    aerolidar train --config strong --workers 32 --address auto  # join a running Ray cluster
    aerolidar train --resume logs/RUN --workers 8                # continue (after a kill -9 too)

What differs from the single-process loop (:func:`policy.dqn.train`), as in Horgan et al. (2018):
exploration is each actor's fixed rung of the ε ladder (no decay); the learner does not wait for a
schedule (``train_every_steps`` / ``gradient_steps`` are not used; ``apex.max_grad_steps_per_env_step``
caps the replay ratio when wanted); priorities arrive with the transitions. The network, n-step returns,
double DQN, dueling heads, prioritised replay, target updates and β annealing are those of the config.

A checkpoint (atomic, every ``train.checkpoint_every_steps`` env steps) holds the networks, Adam, the
``apex.checkpoint_replay`` most recent transitions with their priorities (a bounded part of the replay)
and the counters. Episodes in progress are not kept: a resumed run's actors start new ones, with seeds
of a new generation. Writes episodes.csv (``env`` = actor × envs_per_actor + its env), train.csv, tb/,
actors.csv, checkpoint.pt, policy.pt + .json, summary.json; no steps.csv.
"""
from __future__ import annotations

import json
import math
import pathlib
import signal
import threading
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from mission.config import Config
from policy.dqn import Learner, TrainResult, linear_schedule
from policy.trainlog import TrainLog


@dataclass
class ApexCounters:
    """The learner's counters (saved in every checkpoint as a plain dict)."""
    step: int = 0                     # env steps received from actors
    episode: int = 0                  # episodes finished by actors
    grad_steps: int = 0
    published: int = 0                # weight versions published
    batches: int = 0                  # actor batches ingested
    lost_batches: int = 0             # calls lost to dead actors (all sessions)
    actors_replaced: int = 0
    episodes_since_target: int = 0
    generation: int = 0               # 0 for the first session, +1 per resume (fresh actor seeds)
    wall_time: float = 0.0            # seconds of training, all sessions
    grad_time: float = 0.0            # seconds in gradient steps
    actor_steps_cpu_s: float = 0.0    # actors' CPU seconds for those env steps


STALL_S = 600.0          # no batch from any actor for this long: something is wrong beyond a dead actor


class _Rates:
    """Env and gradient steps per second over the last ``window_s`` seconds (the progress bar's)."""

    def __init__(self, window_s: float = 10.0):
        self.window_s, self.marks = window_s, []

    def update(self, now: float, steps: int, grads: int) -> tuple[float, float]:
        self.marks.append((now, steps, grads))
        while len(self.marks) > 2 and now - self.marks[0][0] > self.window_s:
            self.marks.pop(0)
        t0, s0, g0 = self.marks[0]
        dt = max(now - t0, 1e-9)
        return (steps - s0) / dt, (grads - g0) / dt


def _weights(q_net: torch.nn.Module) -> dict:
    return {k: v.detach().numpy().copy() for k, v in q_net.state_dict().items()}


class ApexLearner:
    """The learner's side of a session: the :class:`policy.dqn.Learner`, counters, logs and published weights."""

    def __init__(self, cfg: Config, run_dir: pathlib.Path, resume: bool):
        from policy.checkpoint import load_checkpoint
        self.cfg, self.tc, self.ax = cfg, cfg.train, cfg.apex
        self.run_dir = pathlib.Path(run_dir)
        torch.set_num_threads(self.tc.num_threads)
        torch.manual_seed(self.tc.seed)
        self.learner = Learner(cfg)
        self.c = ApexCounters()
        recent: list[float] = []
        if resume:
            state = load_checkpoint(self.run_dir / "checkpoint.pt")
            if state.get("trainer") != "apex":
                raise ValueError(f"{self.run_dir / 'checkpoint.pt'} was written by the single-process trainer: "
                                 "resume it without --workers (or with --workers 0)")
            self.learner.load_state_dict(state)
            self.c = ApexCounters(**state["counters"])
            self.c.generation += 1
            recent = list(state["recent"])
        torch.manual_seed(self.tc.seed + 7919 * self.c.generation)
        self.log = TrainLog(self.run_dir, self.c.step if resume else None, recent, with_steps=False)
        self.stats: list[dict] = []
        self.box: list = []
        self.last_log = self.last_ckpt = self.c.step

    # ---- the loop's steps ------------------------------------------------------------------------------
    def can_learn(self) -> bool:
        """Past ``learning_starts`` and under the optional replay-ratio cap."""
        c, cap = self.c, self.ax.max_grad_steps_per_env_step
        ready = c.step >= self.tc.learning_starts and len(self.learner.buffer) > 0
        return ready and not (cap > 0 and c.grad_steps >= cap * c.step)

    def ingest(self, exp) -> None:
        """One actor batch into the replay (with its priorities); its finished episodes into the logs
        (episodes.csv ``env``: actor × ``envs_per_actor`` + the actor's env, with that env's ε)."""
        c = self.c
        self.learner.buffer.extend(exp.transitions, exp.priority if self.tc.prioritized else None)
        c.batches += 1
        c.actor_steps_cpu_s += exp.cpu_s
        for ep in exp.episodes:
            c.episode += 1
            c.episodes_since_target += 1
            env = exp.actor * self.ax.envs_per_actor + ep["env"]
            self.log.episode(c.step + ep["batch_step"], c.episode, env, ep, ep, ep["epsilon"])
        c.step += exp.steps
        if not self.tc.target_update_every_steps and c.episodes_since_target >= self.tc.target_update_every_episodes:
            self.learner.sync_target()
            c.episodes_since_target = 0

    def learn(self) -> None:
        """One gradient step; a hard target update every ``target_update_every_steps``; publish every K."""
        c, tc = self.c, self.tc
        t0 = time.perf_counter()
        self.stats.append(self.learner.update(linear_schedule(tc.prioritized_beta_start, 1.0, tc.total_steps, c.step)))
        c.grad_steps += 1
        if tc.target_update_every_steps and c.grad_steps % tc.target_update_every_steps == 0:
            self.learner.sync_target()
        if c.grad_steps % self.ax.publish_every_grad_steps == 0:
            self.publish()
        c.grad_time += time.perf_counter() - t0

    def publish(self) -> list:
        """Put the online network's weights in the object store; actors fetch them by version."""
        import ray
        if self.box:
            self.c.published += 1
        self.box = [ray.put(_weights(self.learner.q_net))]
        return self.box

    def log_row(self) -> None:
        """A train.csv row (means since the last one) every ``log_every_steps`` env steps."""
        c = self.c
        if c.step - self.last_log < self.tc.log_every_steps or not self.stats:
            return
        row = {k: float(np.mean([s[k] for s in self.stats])) for k in ("loss", "q_mean", "td_abs")}
        self.log.train_round({**row, "step": c.step, "gradient_steps": c.grad_steps,
                              "env_steps_per_s": c.step / max(c.wall_time, 1e-9),
                              "gradient_steps_per_s": c.grad_steps / max(c.wall_time, 1e-9),
                              "wall_s": f"{c.wall_time:.3f}"})
        self.stats, self.last_log = [], c.step

    def checkpoint(self, force: bool = False) -> None:
        """Atomically, every ``checkpoint_every_steps`` env steps (or now): networks, Adam, the most
        recent ``apex.checkpoint_replay`` transitions with priorities, counters, recent returns."""
        from policy.checkpoint import save_checkpoint
        every = self.tc.checkpoint_every_steps
        if not force and not (every and self.c.step - self.last_ckpt >= every):
            return
        save_checkpoint(self.run_dir / "checkpoint.pt", {
            **self.learner.state_dict(replay_limit=self.ax.checkpoint_replay), "trainer": "apex",
            "counters": asdict(self.c), "recent": list(self.log.recent), "config": self.cfg.to_dict()})
        self.last_ckpt = self.c.step

    def summary(self) -> dict:
        c = self.c
        return {"trainer": "apex", "workers": self.ax.workers, "steps": c.step, "episodes": c.episode,
                "gradient_steps": c.grad_steps, "wall_time_s": c.wall_time, "gradient_time_s": c.grad_time,
                "env_steps_per_s": c.step / max(c.wall_time, 1e-9),
                "gradient_steps_per_s": c.grad_steps / max(c.wall_time, 1e-9),
                "learner_gradient_steps_per_s": c.grad_steps / max(c.grad_time, 1e-9),
                "actor_env_steps_per_cpu_s": c.step / max(c.actor_steps_cpu_s, 1e-9),
                "weights_published": c.published, "batches": c.batches, "lost_batches": c.lost_batches,
                "actors_replaced": c.actors_replaced, "generation": c.generation,
                "recent_mean_return": float(np.mean(self.log.recent)) if self.log.recent else math.nan}


class _Progress:
    """The progress bar: env steps, and env steps/s, gradient steps/s (last 10 s), lost batches, recent return."""

    def __init__(self, enabled: bool, total: int, initial: int):
        self.bar, self.rates, self.last = None, _Rates(), 0.0
        if enabled:
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True)

    def write(self, text: str) -> None:
        if self.bar is not None:
            self.bar.write(text)

    def update(self, c: ApexCounters, recent: list[float], lost: int) -> None:
        now = time.perf_counter()
        if self.bar is None or now - self.last < 0.5:
            return
        env_rate, grad_rate = self.rates.update(now, c.step, c.grad_steps)
        self.bar.n = min(c.step, self.bar.total)
        post = {"env/s": f"{env_rate:.0f}", "grad/s": f"{grad_rate:.0f}", "lost": lost}
        if recent:
            post["ret"] = f"{np.mean(recent):.2f}"
        self.bar.set_postfix(post, refresh=False)
        self.bar.refresh()
        self.last = now

    def close(self, step: int) -> None:
        if self.bar is not None:
            self.bar.n = min(step, self.bar.total)
            self.bar.close()


def train_distributed(cfg: Config, run_dir: pathlib.Path, *, resume: bool = False, progress: bool = True,
                      stop_after_steps: int | None = None, time_limit_s: float | None = None,
                      stop_event=None) -> TrainResult:
    """Ape-X training with ``cfg.apex.workers`` actors on Ray at ``cfg.apex.address`` ('' = local).

    Ends at ``train.total_steps`` env steps, or earlier at ``stop_after_steps``, after ``time_limit_s``
    seconds of this session, or once ``stop_event`` (a ``threading.Event``) is set; then writes the
    checkpoint, the policy and summary.json. Ctrl-C writes the checkpoint and re-raises."""
    from policy.apex import ray_environment
    from policy.apex.actor import actor_rungs, demonstrated
    ray_environment(cfg.apex.address)               # effective if nothing imported ray yet
    from policy.apex.remote import Fleet, connect, disconnect
    from policy.files import save_policy

    # ---- setup: learner, Ray, actors -----------------------------------------------------------------
    tc, ax = cfg.train, cfg.apex
    if ax.workers < 1:
        raise ValueError(f"apex.workers must be >= 1 for distributed training, got {ax.workers}")
    me = ApexLearner(cfg, run_dir, resume)
    c = me.c
    end = tc.total_steps if stop_after_steps is None else min(tc.total_steps, stop_after_steps)
    epsilons = actor_rungs(ax.workers, ax.envs_per_actor, ax.epsilon, ax.epsilon_alpha)   # per actor, per env
    on_term = signal.getsignal(signal.SIGTERM)
    info = connect(ax.address, ax.workers, ax.actor_cpus)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_term)      # Ray's driver put in its own, which exits without a checkpoint
    fleet = Fleet(cfg.to_dict(), epsilons, [tc.seed, c.generation], me.run_dir, max_restarts=ax.actor_max_restarts,
                  actor_cpus=ax.actor_cpus, batch_steps=ax.batch_steps, in_flight=ax.batches_in_flight)
    try:
        ready = fleet.start(c.published, me.publish())
    except BaseException:
        fleet.shutdown()
        disconnect(info["started"])
        me.log.close()
        raise
    bar = _Progress(progress, tc.total_steps, c.step)
    flown = [demonstrated(i, len(rungs), ax.workers, ax.demonstrator_envs if ax.demonstrator else 0)
             for i, rungs in enumerate(epsilons)]
    ladder = " | ".join(", ".join(ax.demonstrator if d else f"{e:.3g}" for e, d in zip(rungs, flags))
                        for rungs, flags in zip(epsilons, flown))
    bar.write(f"Ape-X: {ready} of {ax.workers} actors ready on {info['nodes']} Ray node(s) ({info['cpus']:.0f} CPUs) at "
              f"{info['address']}; ε {ladder}")
    lost0, replaced0 = c.lost_batches, c.actors_replaced
    session_t0, wall0 = time.perf_counter(), c.wall_time
    interrupted = False
    try:
        deadline = math.inf if time_limit_s is None else session_t0 + float(time_limit_s)
        last_batch = session_t0
        while c.step < end and time.perf_counter() < deadline and not (stop_event and stop_event.is_set()):
            # ---- ingest every ready batch (wait only while the learner cannot learn) ---------------------
            learn = me.can_learn()
            for exp in fleet.poll(0.0 if learn else 0.05, c.published, me.box):
                me.ingest(exp)
                last_batch = time.perf_counter()
            if time.perf_counter() - last_batch > STALL_S:
                raise RuntimeError(f"no actor batch for {STALL_S:.0f} s ({fleet.lost_calls} calls lost); "
                                   f"last actor error: {fleet.last_error or 'none'}")
            # ---- learn: one gradient step, target update, publish every K ------------------------------
            if learn:
                me.learn()
            # ---- log, progress, checkpoint ----------------------------------------------------------
            c.wall_time = wall0 + time.perf_counter() - session_t0
            c.lost_batches, c.actors_replaced = lost0 + fleet.lost_calls, replaced0 + fleet.replaced
            me.log_row()
            bar.update(c, me.log.recent, c.lost_batches)
            me.checkpoint()
    except KeyboardInterrupt:
        interrupted = True
    except BaseException:                           # a stall or a bug: free the cluster, keep the last checkpoint
        fleet.shutdown()
        disconnect(info["started"])
        me.log.close()
        bar.close(c.step)
        raise

    # ---- finish: checkpoint, policy, summary ------------------------------------------------------------
    c.wall_time = wall0 + time.perf_counter() - session_t0
    me.checkpoint(force=True)
    fleet.shutdown()
    disconnect(info["started"])
    me.log.close()
    bar.close(c.step)
    if interrupted:
        raise KeyboardInterrupt
    save_policy(me.run_dir / "policy", me.learner.q_net, cfg)
    summary = me.summary()
    (me.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return TrainResult(me.run_dir, c.step, c.episode, c.grad_steps, summary["env_steps_per_s"],
                       summary["gradient_steps_per_s"], me.learner.q_net)
