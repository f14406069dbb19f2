"""The ``aerolidar`` command: a thin dispatcher.

Each package keeps its own commands; this module names them and imports the one asked for only when
it runs, so a companion-computer install without the simulator still runs ``aerolidar fly`` and
``aerolidar sim`` there says which extra to install.
"""
from __future__ import annotations

import importlib
import sys

# command -> (module with main(argv) -> int, extra that provides it, one-line help)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "sim": ("sim.cli_sim", "sim", "run the simulator: world, vehicle, LIDAR and a MAVLink autopilot on UDP"),
    "fly": ("mission.cli.fly", "companion", "fly the onboard controller against an autopilot and a LIDAR"),
    "demo": ("sim.demo", "all", "start the simulator, fly the bundled policy against it, write a run folder"),
    "train": ("policy.cli_train", "train", "train a DQN policy online in the gymnasium env"),
    "train-offline": ("policy.cli_offline", "train", "train a policy from logged flights (DQN or CQL)"),
    "evaluate": ("policy.cli_evaluate", "train", "compare policies on held-out scenes; tables and the paper's figures"),
    "export": ("policy.cli_export", "train", "export a trained policy for the companion computer"),
    "doctor": ("mission.flight.doctor", "companion", "preflight check of the MAVLink link, the LIDAR and the policy"),
    "report": ("mission.products.report", "survey",
               "write the HTML flight report of a run folder (and remake its survey products)"),
    "bench": ("bench_dispatch", "", "benchmarks: perception, sim, link, fly, policy, scenes, companion, ..."),
}

BENCHES: dict[str, tuple[str, str, str]] = {
    "perception": ("bench.perception", "", "Algorithm 1 insertion rate, observe time, bytes per point"),
    "sim": ("bench.sim", "sim", "rays/s of both raycast backends and env steps/s"),
    "link": ("bench.link", "sim", "simulator real-time factor and setpoint latency over MAVLink"),
    "fly": ("bench.fly", "sim", "fidelity of a MAVLink flight vs the env, scan-to-setpoint latency"),
    "policy": ("bench.policy", "train", "decision latency, gradient steps/s, env steps/s"),
    "explorer": ("bench.explorer", "sim", "explorer decision p50/p99 on one core (network, grids), exported file size"),
    "train": ("bench.train", "train", "Ape-X: actor overhead, learner gradient steps/s, --workers 0/1/2 end to end"),
    "lidar": ("bench.lidar", "sim", "simulated LIDAR scan cost (raycast excluded), Velodyne packet encode/decode/assembly"),
    "scenes": ("bench.scenes", "sim", "scene build times, rays/s of both backends, sweep and clearance cost"),
    "companion": ("bench.companion", "", "companion install size, ONNX vs TorchScript decision latency, fly start-up"),
    "faults": ("bench.faults", "sim", "seeded fault/attack campaign: fuzzing, replays, loss, lost LAND, fake LIDAR, kill -9"),
}


def _usage(table: dict, prog: str, what: str) -> str:
    width = max(len(k) for k in table)
    lines = [f"usage: {prog} <{what}> [options]    ({prog} <{what}> --help for its options)", "", f"{what}s:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, _, help_) in table.items()]
    return "\n".join(lines)


def _dispatch(table: dict, argv: list[str], prog: str, what: str, intro: str) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(intro + "\n\n" + _usage(table, prog, what) if intro else _usage(table, prog, what))
        return 0 if argv else 2
    if argv[0] == "--version":
        from importlib.metadata import version
        print(f"aerolidar {version('aerolidar')}")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in table:
        print(f"{prog}: unknown {what} {name!r}\n\n{_usage(table, prog, what)}", file=sys.stderr)
        return 2
    module_name, extra, _ = table[name]
    if module_name == "bench_dispatch":
        return _dispatch(BENCHES, rest, f"{prog} {name}", "benchmark", "")
    try:
        module = importlib.import_module(module_name)
        return int(module.main(rest, prog=f"{prog} {name}") or 0)
    except ModuleNotFoundError as e:   # at import, or a lazy import inside the command
        ours = (e.name or "").split(".")[0] in ("mission", "sim", "policy")
        if ours and e.name == module_name:
            print(f"{prog} {name}: not built yet in this version of aerolidar", file=sys.stderr)
            return 2
        if ours:
            raise
        hint = f' (install it with: pip install "aerolidar[{extra}]")' if extra else ""
        print(f"{prog} {name}: needs the Python package {e.name!r}, which is not installed{hint}",
              file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    intro = ("aerolidar: a drone with an airborne LIDAR maps an unknown area by itself "
             "(DQN policy, MAVLink controller, pybullet simulator).")
    return _dispatch(COMMANDS, argv, "aerolidar", "command", intro)


if __name__ == "__main__":
    sys.exit(main())
