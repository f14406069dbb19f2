"""The Ray side of Ape-X: start or join Ray, and a fleet of actors that survives actor deaths.

* :func:`connect` -- ``address`` '' starts a local Ray sized for the actors; 'auto' or HOST:PORT joins a
  cluster started with ``ray start --head`` / ``ray start --address ...`` (every node needs aerolidar
  installed, as the driver has it: actors import ``sim`` and ``policy`` there).
* :class:`Fleet` -- N :class:`RayActor` s spread over the cluster's nodes, each with ``batches_in_flight``
  ``run`` calls queued. Weights travel through the object store: the learner ``ray.put`` s them and passes
  the reference wrapped in a list (so Ray does not fetch it for every call); an actor fetches it only when
  the version number changed. A dead actor is restarted by Ray (``max_restarts``); its lost calls are
  counted and re-queued; an actor that keeps failing is replaced by a new one. Training never waits on it.
"""
from __future__ import annotations

import csv
import math
import os
import pathlib
import time

import ray
from ray.exceptions import GetTimeoutError, RayActorError, RayError

from policy.apex.actor import Actor, Experience


def connect(address: str, workers: int, actor_cpus: float) -> dict:
    """Start a local Ray (``address`` '') or join one; returns {"address", "nodes", "cpus", "started"}."""
    if ray.is_initialized():
        started = False
    elif address:
        ray.init(address=address, logging_level="WARNING", log_to_driver=True)
        started = False
    else:
        cpus = max(os.cpu_count() or 1, math.ceil(workers * actor_cpus))
        ray.init(address="local", num_cpus=cpus, include_dashboard=False, logging_level="WARNING",
                 log_to_driver=True, object_store_memory=256 * 2 ** 20)    # a new one, never someone else's
        started = True
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return {"address": ray.get_runtime_context().gcs_address, "nodes": len(nodes),
            "cpus": ray.cluster_resources().get("CPU", 0.0), "started": started}


def disconnect(started: bool) -> None:
    if ray.is_initialized():
        ray.shutdown()


@ray.remote
class RayActor(Actor):
    """:class:`policy.apex.actor.Actor` as a Ray actor; every incarnation (Ray restarts it after a crash)
    mixes its start time and pid into its seed, so a restarted actor does not replay the same scenes."""

    def __init__(self, config: dict, index: int, epsilon: float | list[float], seed: list[int], fresh_seed: bool = True):
        ctx = ray.get_runtime_context()
        if fresh_seed:                                    # a restarted actor draws new scenes
            seed = list(seed) + [time.time_ns() % 2 ** 32, os.getpid()]
        super().__init__(config, index, epsilon, seed)
        self.where = {"node": ctx.get_node_id(), "pid": os.getpid()}

    def cpu_time(self) -> float:
        """This actor process's CPU seconds so far (all its threads: Ray's own included)."""
        return time.process_time()

    def run(self, steps: int, version: int, weights_box: list) -> Experience:
        """Fetch the weights if ``version`` is new (``weights_box`` = [ObjectRef]), then :meth:`collect`."""
        if version != self.weights_version:
            self.set_weights(ray.get(weights_box[0]), version)
        exp = self.collect(steps)
        exp.where = self.where
        return exp


class Fleet:
    """The actors of one training session and their queued ``run`` calls (``actors.csv`` logs where each
    incarnation runs: actor, its envs' ε, node, pid, time). ``epsilons``: one list of rungs per actor."""

    def __init__(self, config: dict, epsilons: list[list[float]], seed: list[int], run_dir: pathlib.Path, *,
                 max_restarts: int, actor_cpus: float, batch_steps: int, in_flight: int,
                 replace_after_s: float = 120.0):
        self.config, self.epsilons, self.seed = config, list(epsilons), list(seed)
        self.max_restarts, self.actor_cpus = int(max_restarts), float(actor_cpus)
        self.batch_steps, self.in_flight = int(batch_steps), int(in_flight)
        self.handles = [self._spawn(i, 0) for i in range(len(epsilons))]
        self.generation = [0] * len(epsilons)
        self.pending: dict = {}                       # ObjectRef -> actor index
        self.down_since: list = [None] * len(epsilons)  # monotonic time of the first of a run of failures
        self.retry_at = [0.0] * len(epsilons)
        self.replace_after_s = float(replace_after_s)
        self.lost_calls = self.replaced = 0
        self.last_error = ""
        self.where: dict[int, dict] = {}
        self._log_path = pathlib.Path(run_dir) / "actors.csv"
        new = not self._log_path.exists()
        self._log = self._log_path.open("a", newline="")
        self._csv = csv.writer(self._log)
        if new:
            self._csv.writerow(["time", "actor", "epsilon", "node", "pid"])
            self._log.flush()

    def _spawn(self, i: int, generation: int):
        return RayActor.options(num_cpus=self.actor_cpus, max_restarts=self.max_restarts, max_task_retries=0,
                                scheduling_strategy="SPREAD").remote(
            self.config, i, self.epsilons[i], self.seed + [i, generation])

    def start(self, version: int, weights_box: list, ready_timeout_s: float = 180.0) -> int:
        """Wait (up to ``ready_timeout_s``) until every actor is built, so they start together; then queue
        their calls. Returns how many were ready (the others join when they are)."""
        probes = [h.__ray_ready__.remote() for h in self.handles]
        ready, _ = ray.wait(probes, num_returns=len(self.handles), timeout=ready_timeout_s)
        for ref in ready:                                 # an actor that cannot even be built: say why, now
            try:
                ray.get(ref)
            except RayError as e:
                cause = ([ln for ln in str(e).strip().splitlines() if ln.strip()] or [type(e).__name__])[-1]
                raise RuntimeError(f"Ape-X actor {probes.index(ref)} failed to start: {cause.strip()}") from None
        self.top_up(version, weights_box)
        return len(ready)

    def submit(self, i: int, version: int, weights_box: list) -> None:
        ref = self.handles[i].run.remote(self.batch_steps, version, weights_box)
        self.pending[ref] = i

    def poll(self, timeout_s: float, version: int, weights_box: list) -> list[Experience]:
        """The batches ready within ``timeout_s``; each actor is then topped up with calls (latest weights)."""
        if not self.pending:
            self.top_up(version, weights_box)
            return []
        ready, _ = ray.wait(list(self.pending), num_returns=len(self.pending), timeout=timeout_s)
        out = []
        for ref in ready:
            i = self.pending.pop(ref, None)
            if i is None:                               # dropped with a replaced actor
                continue
            try:
                exp = ray.get(ref, timeout=0)
            except (RayActorError, GetTimeoutError, RayError) as e:
                self._failed(i, e)
            else:
                self.down_since[i] = None
                if self.where.get(i) != exp.where:
                    self.where[i] = exp.where
                    self._csv.writerow([f"{time.time():.3f}", i, " ".join(f"{e:.6g}" for e in self.epsilons[i]),
                                        exp.where.get("node", ""), exp.where.get("pid", "")])
                    self._log.flush()
                out.append(exp)
        self.top_up(version, weights_box)
        return out

    def top_up(self, version: int, weights_box: list) -> None:
        """Queue calls until every actor has ``in_flight`` of them (not to one that failed under a second ago)."""
        queued = [0] * len(self.handles)
        for i in self.pending.values():
            queued[i] += 1
        now = time.monotonic()
        for i, k in enumerate(queued):
            if now < self.retry_at[i]:
                continue
            for _ in range(self.in_flight - k):
                self.submit(i, version, weights_box)

    def _failed(self, i: int, error: Exception) -> None:
        """A lost call (its actor died): Ray restarts the actor and its next calls wait for it. An actor
        that has failed every call for ``replace_after_s`` (restarts used up, its node gone) is replaced."""
        now = time.monotonic()
        self.lost_calls += 1
        first_line = (str(error).strip().splitlines() or [""])[0][:300]
        self.last_error = f"actor {i}: {type(error).__name__}: {first_line}"
        if self.down_since[i] is None:
            self.down_since[i] = now
        self.retry_at[i] = now + 1.0
        if now - self.down_since[i] > self.replace_after_s:
            try:
                ray.kill(self.handles[i], no_restart=True)
            except RayError:
                pass
            for ref in [r for r, j in self.pending.items() if j == i]:
                del self.pending[ref]
            self.generation[i] += 1
            self.handles[i] = self._spawn(i, self.generation[i])
            self.down_since[i] = None
            self.replaced += 1

    def shutdown(self) -> None:
        for h in self.handles:
            try:
                ray.kill(h, no_restart=True)
            except RayError:
                pass
        self.pending.clear()
        self._log.close()
