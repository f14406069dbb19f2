"""``aerolidar train``: train a DQN online in the gymnasium env.

    aerolidar train --config configs/paper.yaml              # the paper's Table 1
    aerolidar train --config configs/strong.yaml --steps 30000 --out logs/strong
    aerolidar train --resume logs/strong --steps 60000       # continue bit-for-bit, for longer
    aerolidar train --config strong --workers 4              # Ape-X: 4 actors on a local Ray
    aerolidar train --config strong --workers 64 --address auto   # join a running Ray cluster

A run folder holds config.yaml (resolved), episodes.csv, train.csv, steps.csv, tb/ (TensorBoard),
checkpoint.pt (atomic, resumable), policy.pt + policy.json (the trained policy) and summary.json.
"""
from __future__ import annotations

import json
import pathlib

from mission.cli.common import CommandError, command_parser, new_run_folder, run_cli, stop_on_sigterm
from mission.config import load_config


def main(argv: list[str] | None = None, prog: str = "aerolidar train") -> int:
    parser = command_parser(prog, "Train a DQN policy online in the gymnasium env.")
    parser.add_argument("--steps", type=int, default=None, help="env steps to train for (overrides train.total_steps)")
    parser.add_argument("--out", default=None, help="run folder (default: logs/<time>-train-<preset>)")
    parser.add_argument("--resume", metavar="DIR", default=None,
                        help="continue the run in DIR from its checkpoint (uses DIR/config.yaml; --steps may extend it)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--minutes", type=float, default=None, metavar="M",
                        help="with --workers: stop after M minutes wall (checkpoint, policy, summary), even before --steps")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="Ape-X actors on Ray (sets apex.workers; 0 = the single-process loop)")
    parser.add_argument("--address", default=None, metavar="auto|HOST:PORT",
                        help="join this running Ray cluster instead of starting a local one (sets apex.address)")
    return run_cli(parser, argv, _run)


def _run(args, cfg) -> int:
    from policy.checkpoint import CheckpointError
    from policy.dqn import train
    stop_on_sigterm()       # as Ctrl-C: Ape-X writes its checkpoint and frees the cluster, the single-process
                            # loop keeps its last periodic checkpoint
    if args.steps is not None and args.steps < 1:
        raise CommandError("--steps must be ≥ 1", status=2)
    if args.resume:
        run_dir = pathlib.Path(args.resume)
        if not (run_dir / "config.yaml").is_file():
            raise CommandError(f"--resume {run_dir}: no config.yaml there (not a training run folder)", status=2)
        if args.config or args.overrides:
            raise CommandError("--resume uses the run's own config.yaml; drop --config/--set", status=2)
        cfg = load_config(run_dir / "config.yaml")
        if _where(args, cfg):
            cfg.dump(run_dir / "config.yaml")
    else:
        _where(args, cfg)
        run_dir = new_run_folder(f"train-{cfg.train.preset}", args.out, cfg)
    print(f"{'resuming' if args.resume else 'training'} in {run_dir}")
    try:
        if cfg.apex.workers > 0:
            from policy.apex import ray_environment
            ray_environment(cfg.apex.address)                # before anything imports ray
            from policy.apex.trainer import train_distributed
            result = train_distributed(cfg, run_dir, resume=bool(args.resume), progress=not args.no_progress,
                                       time_limit_s=None if args.minutes is None else 60.0 * args.minutes)
        else:
            result = train(cfg, run_dir, resume=bool(args.resume), progress=not args.no_progress)
    except (CheckpointError, ValueError, RuntimeError) as e:
        raise CommandError(str(e)) from None
    summary = json.loads((run_dir / "summary.json").read_text())
    print(f"{result.steps} steps, {result.episodes} episodes, {result.gradient_steps} gradient steps; "
          f"{result.env_steps_per_s:.1f} env steps/s, {result.gradient_steps_per_s:.1f} gradient steps/s; "
          f"recent mean return {summary['recent_mean_return']:.3f}")
    print(f"policy: {run_dir / 'policy.pt'} (+ .json)")
    return 0


def _where(args, cfg) -> bool:
    """Apply --steps, --workers, --address to ``cfg``; True if any was given."""
    if args.minutes is not None and (args.minutes <= 0 or cfg.apex.workers == 0 and not args.workers):
        raise CommandError(f"--minutes needs --workers N (N >= 1) and a positive value, got {args.minutes}", status=2)
    if args.workers is not None and args.workers < 0:
        raise CommandError(f"--workers must be >= 0, got {args.workers}", status=2)
    if args.steps is not None:
        cfg.train.total_steps = args.steps
    if args.workers is not None:
        cfg.apex.workers = args.workers
    if args.address is not None:
        cfg.apex.address = args.address
    if cfg.apex.demonstrator and cfg.apex.workers == 0:
        raise CommandError(f"apex.demonstrator={cfg.apex.demonstrator} flies Ape-X actors' envs: it needs --workers N "
                           "(N >= 1)", status=2)
    return any(v is not None for v in (args.steps, args.workers, args.address))


if __name__ == "__main__":
    raise SystemExit(main())
