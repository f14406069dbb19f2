"""``aerolidar demo``: start ``aerolidar sim`` on loopback, fly the bundled policy against it, stop it.

    aerolidar demo                      # ~30 steps of the bundled policy at 4x sim speed

The simulator runs as a subprocess (its own process, as on a real drone the autopilot is its own
computer); ``aerolidar fly`` runs in this process against it over UDP on 127.0.0.1. The bundled policy is
``policy/pretrained/default.json`` (its ONNX model with onnxruntime, else ``default.ts`` with torch) when it
exists, else the built-in ``greedy`` lookahead. The simulator
is always stopped (SIGINT, then SIGKILL after a grace period) before the command returns, even on
Ctrl-C or an error, and the run folder and a short summary are printed.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import time

from mission.cli.common import CommandError, command_parser, new_run_folder, run_cli, stop_on_sigterm
from sim.launcher import SimProcess, SimulatorError

ROOT = pathlib.Path(__file__).resolve().parent.parent
BUNDLED_POLICY = ROOT / "policy" / "pretrained" / "default.json"
API_PORT, LIDAR_PORT = 14540, 2368


def bundled_policy() -> str:
    """Path of the bundled policy's spec (``load_policy`` picks ONNX or TorchScript), or ``"greedy"`` until one ships."""
    models = [BUNDLED_POLICY.with_suffix(sfx) for sfx in (".onnx", ".ts")]
    return str(BUNDLED_POLICY) if BUNDLED_POLICY.is_file() and any(m.is_file() for m in models) else "greedy"


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, "Start the simulator, fly the bundled policy against it, print the run folder.")
    parser.add_argument("--steps", type=int, default=30, help="MDP steps to fly")
    parser.add_argument("--speedup", default="4", help="simulator clock / wall clock ('max' as fast as it goes)")
    parser.add_argument("--personality", choices=("px4", "ardupilot"), default="px4",
                        help="autopilot the simulator behaves like")
    parser.add_argument("--instance", type=int, default=0, help="simulator instance: every port + i")
    parser.add_argument("--policy", default=None, help="policy to fly (default: the bundled one, else greedy)")
    parser.add_argument("--seed", type=int, default=None, help="scene seed (default: scene.seed)")
    parser.add_argument("--out", default=None, help="run folder (default: logs/<time>-demo/)")
    parser.add_argument("--ready-timeout", type=float, default=90.0, help="seconds to wait for the simulator to start")
    parser.add_argument("--view", default=None, metavar="TARGET",
                        help="live 3D view in Rerun: 'spawn', 'connect[:URL]' or FILE.rrd (as aerolidar fly --view)")
    return parser


def simulator_for(args: argparse.Namespace, folder: pathlib.Path) -> SimProcess:
    """The simulator this run flies against: the command's config, overrides and seed; its log in ``folder``."""
    extra = ["--personality", args.personality, "--stats", str(folder / "sim_stats.json")]
    if args.config:
        extra += ["--config", args.config]
    for o in args.overrides:
        extra += ["--set", o]
    if args.seed is not None:
        extra += ["--seed", str(args.seed)]
    return SimProcess(args.instance, args.speedup, extra, log_path=folder / "sim.log")


def _check_ports(instance: int) -> None:
    """Every UDP port the demo's simulator and controller use must be free now, before the simulator starts."""
    import socket
    for port, what in ((14580 + instance, "the simulator's API link"), (18570 + instance, "the simulator's GCS link"),
                       (API_PORT + instance, "the controller's MAVLink port"), (LIDAR_PORT + instance, "the LIDAR port")):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            try:
                sock.bind(("127.0.0.1", port))
            except OSError as e:
                raise CommandError(f"UDP port {port} ({what}) is busy: {e.strerror} (another simulator or controller "
                                   f"on --instance {instance}? pick another --instance)", status=2) from None


def _run(args: argparse.Namespace, cfg) -> int:
    from mission.cli import fly as cli_fly
    from sim.cli_sim import _speedup
    stop_on_sigterm()                   # a kill stops the child simulator too (the flight itself lands first)
    if args.steps < 1:
        raise CommandError(f"--steps must be ≥ 1, got {args.steps}", status=2)
    try:
        _speedup(str(args.speedup))
    except argparse.ArgumentTypeError as e:
        raise CommandError(f"--speedup {e}", status=2) from None
    if not 0 <= args.instance <= 99:
        raise CommandError(f"--instance must be in 0..99, got {args.instance}", status=2)
    _check_ports(args.instance)
    folder = new_run_folder("demo", args.out)
    policy = args.policy or bundled_policy()
    i = args.instance
    t0 = time.monotonic()
    print(f"aerolidar demo: simulator ({args.personality}, instance {i}, speedup {args.speedup}), "
          f"policy {policy}, {args.steps} steps", flush=True)
    with simulator_for(args, folder) as sim:
        try:
            sim.wait_ready(args.ready_timeout)
        except SimulatorError as e:
            raise CommandError(str(e)) from None
        fly_argv = ["--connect", f"udpin:127.0.0.1:{API_PORT + i}", "--lidar", f"udp:127.0.0.1:{LIDAR_PORT + i}",
                    "--policy", policy, "--steps", str(args.steps), "--out", str(folder)]
        if args.config:
            fly_argv += ["--config", args.config]
        for o in args.overrides:
            fly_argv += ["--set", o]
        if args.view:
            fly_argv += ["--view", args.view]
        code = cli_fly.main(fly_argv, prog="aerolidar demo: fly")
    summary_path = folder / "summary.json"
    if summary_path.is_file():
        s = json.loads(summary_path.read_text())
        print(f"\nrun folder: {folder}\n"
              f"  status {s['status']}, {s['steps']} steps, {s['points']} map points, reward {s['reward']:.3f}, "
              f"{s['collisions']} collisions, {s['safety_overrides']} safety overrides, "
              f"{s['distance_m']:.0f} m flown, scan-to-setpoint latency p50 {s.get('latency_ms_p50', float('nan')):.1f} ms"
              f"\n  files: {', '.join(sorted(p.name for p in folder.iterdir()))}"
              + (f"\n  report: {folder / 'report.html'}" if (folder / "report.html").is_file() else "") +
              f"\n  demo took {time.monotonic() - t0:.0f} s", flush=True)
    else:
        print(f"run folder: {folder} (no summary: the flight did not start)", flush=True)
    return code


def main(argv: list[str] | None = None, prog: str = "aerolidar demo") -> int:
    return run_cli(build_parser(prog), argv, _run)


if __name__ == "__main__":
    raise SystemExit(main())
