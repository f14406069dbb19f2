"""``aerolidar train-offline``: learn a policy from logged flights (plain DQN or conservative CQL).

    aerolidar train-offline --dataset logs/ --algo cql --steps 20000     # every flight under logs/
    aerolidar train-offline --dataset logs/20261213-0101-fly --dataset aerolidar/fly-v0 --algo dqn

Writes into the run folder: config.yaml, train.csv, tb/, policy.pt + policy.json, summary.json.
Evaluate the result with ``aerolidar evaluate --policy RUN/policy.pt``.
"""
from __future__ import annotations

from mission.cli.common import CommandError, command_parser, new_run_folder, run_cli


def main(argv: list[str] | None = None, prog: str = "aerolidar train-offline") -> int:
    parser = command_parser(prog, "Train a policy from logged flights (DQN or CQL).")
    parser.add_argument("--dataset", action="append", required=True, metavar="DIR|ID",
                        help="a fly run folder, a folder of run folders, a Minari folder or id (repeatable: merged)")
    parser.add_argument("--algo", choices=("dqn", "cql"), default=None,
                        help="the offline algorithm (default: train.offline_algo)")
    parser.add_argument("--steps", type=int, default=None, help="gradient steps (default: train.offline_gradient_steps)")
    parser.add_argument("--out", default=None, help="run folder (default logs/<time>-offline-<algo>)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return run_cli(parser, argv, _run)


def _run(args, cfg) -> int:
    from policy.offline import DatasetError, train_offline
    if args.steps is not None and args.steps < 1:
        raise CommandError("--steps must be ≥ 1", status=2)
    algo = args.algo or cfg.train.offline_algo
    run_dir = new_run_folder(f"offline-{algo}", args.out, cfg)
    try:
        r = train_offline(cfg, args.dataset, run_dir, algo=algo, steps=args.steps, progress=not args.no_progress)
    except DatasetError as e:
        raise CommandError(str(e), status=2) from None
    print(f"{algo}: {r.data['transitions']} transitions from {r.data['episodes']} episodes; "
          f"{r.gradient_steps} gradient steps at {r.gradient_steps_per_s:.0f}/s; policy {run_dir / 'policy.pt'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
