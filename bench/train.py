"""``aerolidar bench train``: what distributing training costs and gains (issue 12's targets).

1. **Distribution overhead**: env steps per CPU second of one Ape-X actor's ``collect`` loop (ε-greedy
   acting, n-step, initial priorities) inside a Ray actor -- the actor process's whole CPU time, Ray's
   threads and the batches' serialisation included -- vs the same loop in this process; same seeds, same
   weights, so the same episodes. Target: in-actor ≥ 0.9 × in-process.
2. **Learner**: gradient steps per second (this thread's CPU time and wall) of :meth:`policy.dqn.Learner.update`
   at batch 64 on the strong preset's network, one torch thread, from a filled prioritised replay.
   Target ≥ 300/s.
3. **End to end**: ``--workers 0`` (the single-process loop), ``--workers 1`` and ``--workers 2`` on the
   strong preset (default config: VLP-16), each run for ``--steps`` env steps; rates are medians over
   train.csv's windows after learning has started (Ray and actor start-up excluded). Targets: workers 2
   vs 0 ≥ 1.8× env steps/s and ≥ 2× gradient steps/s; workers 2 ≥ 200 env and ≥ 150 gradient steps/s.

4. **Why, in numbers** (what bounds the targets on this machine): the learner's floating-point operations
   per gradient step (``torch.utils.flop_counter``), this core's sgemm peak (a 512² matmul, one thread) and
   the gradient steps/s they allow at 100 % of that peak; the CPU time of the step's convolutions alone
   (torch's profiler: ``learner_convolution_ms_per_step``, and the steps/s left if nothing else took
   time); and the CPU seconds one env step costs in an
   actor and one gradient step in the learner, hence the cores that 200 env steps/s and 150 gradient
   steps/s together need (``cores_needed_for_e2e_targets``; this machine has ``cpus``).

Medians throughout; ratios come from this one run. On a shared machine the load average is printed with
the figures: read them with it.
"""
from __future__ import annotations

import csv
import json
import os
import pathlib
import statistics
import tempfile
import time

import numpy as np
import torch

from bench.timing import median_time
from mission.cli.common import command_parser
from mission.config import load_config


def _loadavg() -> float:
    return os.getloadavg()[0]


def overhead(cfg, batches: int, steps_per_batch: int) -> dict:
    """Env steps per CPU second of the actor loop in-process vs in a Ray actor (same seeds and weights)."""
    import ray

    from policy.apex.actor import Actor
    from policy.apex.remote import RayActor, connect
    weights = {k: v.numpy().copy() for k, v in Actor(cfg.to_dict(), 0, 0.4, [1, 2]).net.state_dict().items()}
    local = Actor(cfg.to_dict(), 0, 0.4, [3, 4])
    local.set_weights(weights, 0)
    local.collect(steps_per_batch)                                   # warm up (numba, first scene)
    rates = []
    for _ in range(batches):
        c0 = time.process_time()
        exp = local.collect(steps_per_batch)
        rates.append(exp.steps / (time.process_time() - c0))
    local.close()
    in_process = statistics.median(rates)
    info = connect("", 1, 1.0)
    remote = RayActor.options(num_cpus=1).remote(cfg.to_dict(), 0, 0.4, [3, 4], fresh_seed=False)
    box = [ray.put(weights)]
    ray.get(remote.run.remote(steps_per_batch, 0, box))              # warm up the same way
    rates = []
    for _ in range(batches):
        c0 = ray.get(remote.cpu_time.remote())
        exp = ray.get(remote.run.remote(steps_per_batch, 0, box))
        rates.append(exp.steps / (ray.get(remote.cpu_time.remote()) - c0))
    ray.kill(remote)
    if info["started"]:
        ray.shutdown()
    in_actor = statistics.median(rates)
    return {"actor_env_steps_per_cpu_s_in_process": in_process, "actor_env_steps_per_cpu_s_in_ray_actor": in_actor,
            "distribution_overhead": 1.0 - in_actor / in_process, "overhead_target_met": in_actor >= 0.9 * in_process}


def learner_rate(cfg, repeats: int = 7, inner: int = 20) -> dict:
    """Gradient steps/s of the learner at the config's batch size on one thread (CPU time and wall)."""
    from policy.dqn import Learner
    from policy.replay import Transitions
    torch.set_num_threads(1)
    torch.manual_seed(0)
    learner = Learner(cfg)
    rng = np.random.default_rng(0)
    n, m, k = cfg.perception.n_rows, cfg.perception.m_cols, min(4096, cfg.train.buffer_size)
    mats = lambda: rng.random((k, 2, n, m), dtype=np.float32).astype(np.float16)   # noqa: E731
    learner.buffer.extend(Transitions(mats(), mats(), rng.normal(size=(k, 3)).astype(np.float32),
                                      rng.normal(size=(k, 3)).astype(np.float32), rng.integers(0, 7, k),
                                      rng.normal(size=k).astype(np.float32), np.full(k, 0.9, np.float32)),
                          rng.random(k))
    t = median_time(lambda: learner.update(0.5), repeats=repeats, inner=inner, warmup=5, thread=True)
    from torch.utils.flop_counter import FlopCounterMode
    with FlopCounterMode(display=False) as flops:
        learner.update(0.5)
    conv_s = convolution_cpu_s(lambda: learner.update(0.5), calls=inner)
    peak = sgemm_peak_flops()
    return {"learner_batch_size": cfg.train.batch_size,
            "learner_parameters": sum(p.numel() for p in learner.q_net.parameters()),
            "learner_gradient_steps_per_cpu_s": 1.0 / t.cpu_s, "learner_gradient_steps_per_wall_s": 1.0 / t.wall_s,
            "learner_target_met": 1.0 / t.cpu_s >= 300,
            "learner_mflop_per_step": flops.get_total_flops() / 1e6, "sgemm_peak_gflop_s": peak / 1e9,
            "learner_steps_per_s_at_sgemm_peak": peak / flops.get_total_flops(),
            "learner_fraction_of_peak": flops.get_total_flops() / t.cpu_s / peak,
            "learner_convolution_ms_per_step": conv_s * 1e3,
            "learner_convolution_gflop_s": _convolution_flops(flops) / conv_s / 1e9,
            "learner_steps_per_s_if_only_convolutions": 1.0 / conv_s}


def _convolution_flops(counter) -> float:
    """The floating-point operations of one step's convolutions (forward and backward) in a FlopCounterMode."""
    return float(sum(n for op, n in counter.get_flop_counts()["Global"].items() if "convolution" in str(op)))


def convolution_cpu_s(fn, calls: int) -> float:
    """CPU seconds per call of ``fn`` spent in convolution kernels (forward and backward), from torch's
    profiler: the self time of every op named like ``*convolution*`` over ``calls`` calls. With it gone
    the rest of a step would still be left, so 1 / this is an upper bound on the steps/s of the network as
    this torch build convolves it."""
    fn()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for _ in range(calls):
            fn()
    conv_us = sum(e.self_cpu_time_total for e in prof.key_averages() if "convolution" in e.key)
    return conv_us / 1e6 / calls


def sgemm_peak_flops(n: int = 512, repeats: int = 5) -> float:
    """FLOP/s of one thread on a 512×512 float32 matmul: what this core's BLAS reaches at its best."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2.0 * n ** 3 / median_time(lambda: a @ b, repeats=repeats, inner=10, warmup=2, thread=True).cpu_s


def _window_rates(train_csv: pathlib.Path) -> tuple[float, float]:
    """Median env and gradient steps per wall second over consecutive train.csv rows once learning runs."""
    with open(train_csv) as f:
        rows = [(int(r["step"]), int(r["gradient_steps"]), float(r["wall_s"])) for r in csv.DictReader(f)]
    rows = rows[1:]                                    # the first row's window holds the start-up
    env = [(s2 - s1) / (w2 - w1) for (s1, _, w1), (s2, _, w2) in zip(rows, rows[1:]) if w2 > w1]
    grad = [(g2 - g1) / (w2 - w1) for (_, g1, w1), (_, g2, w2) in zip(rows, rows[1:]) if w2 > w1]
    return (statistics.median(env) if env else float("nan"), statistics.median(grad) if grad else float("nan"))


def end_to_end(cfg, workers: int, steps: int, folder: pathlib.Path) -> dict:
    """Train ``steps`` env steps with ``workers`` actors (0: the single-process loop); wall rates."""
    from policy.apex.trainer import train_distributed
    from policy.dqn import train
    cfg.train.total_steps, cfg.train.checkpoint_every_steps = steps, 0
    cfg.train.learning_starts = min(cfg.train.learning_starts, steps // 5)
    cfg.train.log_every_steps = max(50, steps // 20)
    cfg.apex.workers = workers
    run = folder / f"workers{workers}"
    run.mkdir(parents=True)
    cfg.dump(run / "config.yaml")
    t0 = time.perf_counter()
    if workers == 0:
        train(cfg, run, progress=False)
    else:
        train_distributed(cfg, run, progress=False)
    env_rate, grad_rate = _window_rates(run / "train.csv")
    return {"env_steps_per_s": env_rate, "gradient_steps_per_s": grad_rate, "wall_s": time.perf_counter() - t0,
            "load_average": _loadavg()}


def bench(config: str | None, steps: int, overhead_batches: int, skip_e2e: bool) -> dict:
    cfg = load_config(config or "strong")
    out: dict = {"config": cfg.source, "cpus": os.cpu_count(), "load_average_start": _loadavg()}
    out.update(learner_rate(load_config(config or "strong")))
    out.update(overhead(load_config(config or "strong"), overhead_batches, 50))
    if not skip_e2e:
        with tempfile.TemporaryDirectory(prefix="aerolidar-bench-train-") as d:
            for w in (0, 1, 2):
                out[f"workers{w}"] = end_to_end(load_config(config or "strong"), w, steps, pathlib.Path(d))
        w0, w2 = out["workers0"], out["workers2"]
        out["workers2_vs_0_env"] = w2["env_steps_per_s"] / w0["env_steps_per_s"]
        out["workers2_vs_0_gradient"] = w2["gradient_steps_per_s"] / w0["gradient_steps_per_s"]
        out["end_to_end_target_met"] = bool(out["workers2_vs_0_env"] >= 1.8 and out["workers2_vs_0_gradient"] >= 2.0
                                            and w2["env_steps_per_s"] >= 200 and w2["gradient_steps_per_s"] >= 150)
    # the CPU that 200 env steps/s and 150 gradient steps/s together take, at the measured costs per step
    out["cores_needed_for_e2e_targets"] = (200.0 / out["actor_env_steps_per_cpu_s_in_ray_actor"]
                                           + 150.0 / out["learner_gradient_steps_per_cpu_s"])
    out["load_average_end"] = _loadavg()
    return out


def main(argv: list[str] | None = None, prog: str = "aerolidar bench train") -> int:
    from policy.apex import ray_environment
    ray_environment("")                              # local Rays only: 127.0.0.1, no usage statistics
    ap = command_parser(prog, __doc__.splitlines()[0], config=False)
    ap.add_argument("--config", default=None, help="config (default: the strong preset)")
    ap.add_argument("--steps", type=int, default=1500, help="env steps of each end-to-end run (3 runs)")
    ap.add_argument("--overhead-batches", type=int, default=11, help="50-step batches timed per side of the overhead")
    ap.add_argument("--no-e2e", action="store_true", help="skip the three end-to-end trainings")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.steps < 200:
        print(f"{prog}: --steps must be >= 200, got {args.steps}")
        return 2
    r = bench(args.config, args.steps, args.overhead_batches, args.no_e2e)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        for k, v in r.items():
            if isinstance(v, dict):
                print(f"{k:44s} " + ", ".join(f"{a} {b:.1f}" for a, b in v.items()))
            else:
                print(f"{k:44s} {v:.3f}" if isinstance(v, float) else f"{k:44s} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
