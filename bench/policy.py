"""``python -m bench.policy``: decision latency, gradient steps/s and env steps/s of the learning stack.

Prints medians over repeated timings on one torch thread (what the companion computer and the trainer
use): the Q-network's decision time (eager and TorchScript, batch 1), gradient steps/s at the config's
batch size (plain DQN vs the strong preset's double/dueling/prioritised update) and, unless ``--no-env``,
env steps/s of the gymnasium env with random actions.
"""
from __future__ import annotations

import copy
import json
import time

import numpy as np
import torch

from bench.timing import median_time
from mission.cli.common import command_parser
from mission.config import load_config


def _median_s(fn, repeats: int, inner: int) -> float:
    """Median wall seconds per call, after one warm-up call."""
    return median_time(fn, repeats, inner, warmup=1).wall_s


def bench(config: str | None, env_steps: int = 200) -> dict:
    import warnings
    from policy.dqn import gradient_step
    from policy.networks import QNetwork, spec_from_config
    from policy.replay import ReplayBuffer
    torch.set_num_threads(1)
    cfg = load_config(config)
    out: dict = {"config": cfg.source, "torch_threads": 1}
    n, m = cfg.perception.n_rows, cfg.perception.m_cols
    rng = np.random.default_rng(0)
    for preset, dueling, double, prio in (("dqn", False, False, False), ("strong", True, True, True)):
        cfg.train.dueling = dueling
        net = QNetwork(spec_from_config(cfg))
        mat, pos = torch.rand(1, 2, n, m), torch.rand(1, 3)
        with torch.no_grad():
            out[f"{preset}_decision_ms"] = 1e3 * _median_s(lambda net=net, mat=mat, pos=pos: net(mat, pos), 15, 50)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                ts = torch.jit.script(net)
            out[f"{preset}_decision_torchscript_ms"] = 1e3 * _median_s(lambda ts=ts, mat=mat, pos=pos: ts(mat, pos), 15, 50)
        out[f"{preset}_parameters"] = sum(p.numel() for p in net.parameters())
        buf = ReplayBuffer(4096, n, m, n_step=3 if prio else 1, prioritized=prio, seed=0)
        for _ in range(4096):
            o = {"matrices": rng.random((2, n, m), dtype=np.float32), "position": rng.normal(size=3).astype(np.float32)}
            buf.add(o, int(rng.integers(7)), float(rng.normal()), o, False, False)
        target = copy.deepcopy(net)
        opt = torch.optim.Adam(net.parameters(), lr=1e-4)

        def step(buf=buf, net=net, target=target, opt=opt, double=double):
            b = buf.sample(cfg.train.batch_size, beta=0.5)
            s = gradient_step(net, target, opt, b, double=double, max_grad_norm=10.0)
            buf.update_priorities(b.index, s["td"])
        out[f"{preset}_gradient_steps_per_s"] = 1.0 / _median_s(step, 7, 10)
    if env_steps:
        from sim.env import LidarMappingEnv
        env = LidarMappingEnv(cfg)
        env.reset(seed=0)
        t0, k, resets = time.perf_counter(), 0, 0
        while k < env_steps:
            _, _, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
            k += 1
            if term or trunc:
                env.reset(seed=k)
                resets += 1
        out["env_steps_per_s"] = k / (time.perf_counter() - t0)
        out["env_resets"] = resets
        env.close()
    return out


def main(argv: list[str] | None = None, prog: str = "aerolidar bench policy") -> int:
    ap = command_parser(prog, __doc__.splitlines()[0], config=False)
    ap.add_argument("--config", default=None, help="config file or preset name (default: configs/default.yaml)")
    ap.add_argument("--env-steps", type=int, default=200, help="env steps to time (0 = skip the env)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    r = bench(args.config, args.env_steps)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        for k, v in r.items():
            print(f"{k:36s} {v:.3f}" if isinstance(v, float) else f"{k:36s} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
