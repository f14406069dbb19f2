"""``aerolidar export``: a trained policy (``NAME.pt`` + ``NAME.json``) as ONNX and TorchScript for the companion.

    aerolidar export logs/strong/policy.pt --out policy/pretrained/default

writes ``default.onnx`` (run by onnxruntime, the companion's default runtime), ``default.ts`` (TorchScript,
for a companion with torch) and the shared ``default.json`` spec. ``aerolidar fly --policy
policy/pretrained/default`` (or ``default.json``) loads the ONNX model when onnxruntime is installed, else the
TorchScript one; ``default.onnx`` / ``default.ts`` pick one. ``--format onnx|torchscript`` writes one only.
The export is checked: each file must give the original's Q-values (to 1e-5) and actions on random
observations, through the controller's own loader, and (with ``--config``) its spec must match that config.
"""
from __future__ import annotations

import pathlib

import numpy as np

from mission.cli.common import CommandError, command_parser, run_cli


def main(argv: list[str] | None = None, prog: str = "aerolidar export") -> int:
    parser = command_parser(prog, "Export a trained policy to ONNX and TorchScript (.onnx, .ts + .json) for the controller.")
    parser.add_argument("policy", help="the trained policy: NAME.pt (with NAME.json beside it) or a run folder "
                                       "(its policy.pt, or its latest checkpoint while it still trains)")
    parser.add_argument("--out", required=True, help="output stem: writes OUT.onnx, OUT.ts and OUT.json")
    parser.add_argument("--format", choices=("both", "onnx", "torchscript"), default="both",
                        help="which model files to write (the JSON names those written)")
    return run_cli(parser, argv, _run)


def _run(args, cfg) -> int:
    from mission.decision.runtimes import PolicyLoadError, example_observation, load_policy
    from policy.files import DQNPolicy, PolicyFileError, check_spec, export_policy, read_spec
    src = pathlib.Path(args.policy)
    if src.is_dir():
        src = src / "policy.pt" if (src / "policy.pt").is_file() or not (src / "checkpoint.pt").is_file() \
            else _from_checkpoint(src)
    try:
        if args.config or args.overrides:
            check_spec(read_spec(src), cfg, str(src))
        files = export_policy(src, args.out, onnx=args.format in ("both", "onnx"),
                              torchscript=args.format in ("both", "torchscript"))
        original = DQNPolicy.load(src)
        run_cfg = _spec_config(original.spec, cfg)
        exported = {kind: load_policy(str(files[kind]), run_cfg) for kind in ("onnx", "torchscript") if kind in files}
    except (PolicyFileError, PolicyLoadError) as e:
        raise CommandError(str(e), status=2) from None
    rng = np.random.default_rng(0)
    for _ in range(100):
        obs = example_observation(run_cfg, rng)              # the policy's own observation (grids for an explorer)
        q = original.q_values(obs)
        tol = 1e-5 * max(1.0, float(np.abs(q).max()))     # float32 rounding grows with the largest Q-value
        for kind, pol in exported.items():
            if not np.allclose(pol.q_values(obs), q, rtol=0.0, atol=tol) or pol.act(obs) != original.act(obs):
                raise CommandError(f"export {files[kind]} does not reproduce {src}'s Q-values")
    for kind in ("onnx", "torchscript"):
        if kind in files:
            print(f"wrote {files[kind]} ({files[kind].stat().st_size / 1024:.0f} KiB)")
    print(f"wrote {files['json']}")
    return 0


def _spec_config(spec: dict, cfg):
    """The config the policy was trained under (from its spec), so the check loads it whatever ``--config`` says."""
    from mission.config import ConfigError, build_config
    for data in (spec.get("config"), {"perception": spec.get("perception"), "mdp": spec.get("mdp")}):
        try:
            return build_config(data, source="the policy's spec")
        except (ConfigError, TypeError, ValueError, AttributeError):
            continue
    return cfg


def _from_checkpoint(run_dir: pathlib.Path) -> pathlib.Path:
    """The latest checkpoint of a (possibly still running) training run as RUN/policy_checkpoint.pt + .json."""
    from mission.config import load_config
    from policy.checkpoint import CheckpointError, load_checkpoint
    from policy.networks import make_network, spec_from_config
    from policy.files import save_policy
    try:
        state = load_checkpoint(run_dir / "checkpoint.pt")
    except CheckpointError as e:
        raise CommandError(str(e), status=2) from None
    cfg = load_config(run_dir / "config.yaml")
    net = make_network(spec_from_config(cfg))
    net.load_state_dict(state["q_net"])
    save_policy(run_dir / "policy_checkpoint", net, cfg)
    print(f"exporting the checkpoint at step {state['counters']['step']} of {run_dir}")
    return run_dir / "policy_checkpoint.pt"


if __name__ == "__main__":
    raise SystemExit(main())
