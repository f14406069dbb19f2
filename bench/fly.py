"""``aerolidar bench fly``: fidelity of a MAVLink flight against the in-process env, and its latency.

For each episode (scene seed), the same action sequence is flown twice:

1. in the gymnasium env (``sim/env.py``), starting at the simulator's home, ``mdp.altitude_m`` up;
2. through MAVLink: ``aerolidar sim`` as a subprocess on loopback and the onboard controller
   (:class:`mission.flight.controller.MissionController`) replaying the actions (safety layer off, so both
   fly the same moves).

It prints, per episode, the total reward and the map's point count of both and their relative
difference (the target is ≤ 10 %).

Latency: the scan-to-setpoint latency (kernel arrival of the last packet of a scan → the setpoint that
answers it is sent) is measured on every MAVLink step, and a p99 of a few samples is only their
maximum, so after the fidelity episodes one more flight of ``--latency-steps`` steps (default 100:
the paper's T) flies the controller as it is deployed (safety layer on, ``--latency-policy``, default
greedy, which does not collide, so the flight lasts; a collision ends it early, its samples still
count) to collect enough; the figures are that flight's (without it, the episodes'). It runs in real
time (``--latency-speedup 1``): the receiver then gets a VLP-16's own data rate, 754 packets/s, as on
the drone; at the episodes' ``--speedup 4`` it would get four times that (a stress figure, not the
drone's). Its simulator sends the LIDAR packets every physics step (``--latency-send-period 0.02``; the
config's default batches 0.05 s, 37 packets, to save simulator CPU): latency counts from a scan's last
packet, and a real VLP-16 sends one every 1.33 ms, so a long batch would add the decoding of its own
burst to the figure. It prints p50 / p99 / max (target p99 ≤ 20 ms with a VLP-16) and the median and
p99 of each phase of the split (see :mod:`mission.flight.controller`),
with the ``uptime`` load averages around the run. ``--quick`` is a small run for tests. ``--view`` flies the
latency flight once more, the same way, with the live Rerun view on (:mod:`mission.products.view`, saved to
an ``.rrd``), and prints both flights' figures and their ratio (the view must leave the latency unchanged).

    python -m bench.fly --episodes 2 --steps 8 --latency-steps 100 [--json]
    python -m bench.fly --quick
"""
from __future__ import annotations

import argparse
import json
import pathlib
import tempfile
import time

import numpy as np

from mission.cli.common import command_parser, run_cli


class ReplayPolicy:
    """Plays a fixed action list (the MAVLink half of the fidelity check)."""
    name = "replay"

    def __init__(self, actions: list[int]):
        self.actions, self.i = list(actions), 0

    def reset(self, seed=None) -> None:
        self.i = 0

    def act(self, obs, context=None) -> int:
        a = self.actions[min(self.i, len(self.actions) - 1)]
        self.i += 1
        return int(a)


def _home_world(cfg, seed: int) -> np.ndarray:
    from sim.scene import make_scene
    from sim.sitl import spawn_on_ground
    from sim.world import World
    world = World(make_scene(cfg.scene, seed))
    return spawn_on_ground(world, cfg.vehicle.radius_m, seed)


def env_episode(cfg, seed: int, actions: list[int] | None, steps: int, rng: np.random.Generator):
    """(actions, total reward, map points) of one env episode; draws non-colliding random actions if None."""
    import copy
    from sim.env import LidarMappingEnv
    cfg = copy.deepcopy(cfg)
    home = _home_world(cfg, seed)
    cfg.scene.seed = seed
    cfg.env.new_scene_per_episode = False
    cfg.env.spawn_ned_m = tuple(float(x) for x in home + np.array([0.0, 0.0, -cfg.mdp.altitude_m]))
    env = LidarMappingEnv(cfg)
    try:
        env.reset(seed=seed)
        total, chosen = 0.0, []
        for t in range(steps):
            a = actions[t] if actions is not None else int(rng.integers(0, env.action_space.n))
            _, r, term, trunc, info = env.step(a)
            total += r
            chosen.append(a)
            if term or trunc:
                break
        return chosen, total, int(info["total_points"]), bool(info["collision"])
    finally:
        env.close()


def mavlink_episode(cfg, seed: int, actions: list[int] | None, instance: int, sets: list[str],
                    policy=None, steps: int | None = None, speedup: str = "4", view: str | None = None):
    """(total reward, map points, latencies ms, phase splits, summary extra) of ``actions`` (safety layer
    off) or of ``policy`` for ``steps`` steps (safety layer on) flown through ``aerolidar sim``."""
    from mission.actions import action_count
    from mission.flight.controller import MissionController
    from mission.lidar.driver import LidarDriver
    from mission.lidar.models import beam_pattern
    from mission.mavlink.client import MavLink
    from mission.flight.runlog import RunLog
    from sim.launcher import SimProcess
    import copy
    cfg = copy.deepcopy(cfg)
    folder = pathlib.Path(tempfile.mkdtemp(prefix="bench-fly-"))
    replay = policy is None
    overrides = [*sets, "safety.enabled=false"] if replay else list(sets)
    sim_args = ["--personality", "px4", "--stats", str(folder / "sim_stats.json"), "--seed", str(seed),
                *[a for o in overrides for a in ("--set", o)]]
    if replay:
        cfg.safety.enabled = False
        policy, steps = ReplayPolicy(actions), len(actions)
    with SimProcess(instance, speedup, sim_args, log_path=folder / "sim.log") as sim:
        sim.wait_ready(120)
        p = cfg.perception
        runlog = RunLog(folder, (2, p.n_rows, p.m_cols), action_count(cfg.mdp.planar), write_png=False)
        link = MavLink(f"udpin:127.0.0.1:{14540 + instance}", tlog=runlog.tlog, on_pose=runlog.record_pose)
        lidar = LidarDriver.for_link(f"udp:127.0.0.1:{2368 + instance}", beam_pattern(cfg.lidar), cfg.lidar, link)
        live = None
        if view is not None:                              # the live view, as `aerolidar fly --view` has it
            from mission.actions import action_names
            from mission.products.view import LiveView
            live = LiveView(view, action_names(cfg.mdp.planar))
            runlog.observers.append(live)
        ctl = MissionController(cfg, link, lidar, policy, runlog, log=lambda s: None)
        try:
            code = ctl.run(steps)
        finally:
            lidar.close()
            link.close()
            if live is not None:
                live.close()
    crashed = runlog.summary.collisions > 0
    if code != 0 and not (crashed and not replay):      # a crash of the latency flight still counts
        raise RuntimeError(f"MAVLink flight failed (exit {code}); see {folder}/fly.log")
    extra = {"exit_code": code, "collisions": runlog.summary.collisions, "steps": runlog.summary.steps,
             "late_returns": lidar.late_returns, "early_rotations": lidar.early_rotations,
             "map_rebuilds": ctl.feed.rebuilds, "folder": str(folder)}
    if live is not None:
        extra.update(view=view, view_sent=live.sent, view_dropped=live.dropped, view_caller_s=live.caller_s,
                     view_feeder_cpu_s=live.feeder_cpu_s)
    return (runlog.summary.reward, len(ctl.map), list(ctl.timing.latencies_ms), list(ctl.timing.phases_ms),
            extra)


def latency_summary(latencies_ms: list[float], phases_ms: list[dict[str, float]]) -> dict:
    """p50 / p99 / max of the latencies and the median and p99 of each phase (ms)."""
    lat = np.asarray(latencies_ms, dtype=np.float64)
    keys = sorted({k for ph in phases_ms for k in ph}, key=lambda k: [*_PHASES, k].index(k))
    phases = {}
    for k in keys:
        v = np.array([ph[k] for ph in phases_ms if k in ph])
        phases[k] = {"p50": float(np.median(v)), "p99": float(np.percentile(v, 99))}
    out = {"samples": int(len(lat)), "phases_ms": phases}
    for name, q in (("p50", 50), ("p99", 99), ("max", 100)):
        out[f"{name}_ms"] = float(np.percentile(lat, q)) if len(lat) else None
    out["target_p99_met"] = bool(len(lat) and out["p99_ms"] <= 20.0)
    return out


_PHASES = ["rx", "tail", "wake", "register", "insert", "reward", "observe", "decide"]


def _load() -> list[float]:
    try:
        return [float(x) for x in pathlib.Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        return []


def _run(args: argparse.Namespace, cfg) -> int:
    if args.quick:
        args.episodes, args.steps = min(args.episodes, 1), min(args.steps, 4)
        args.latency_steps = min(args.latency_steps, 10)
    rng = np.random.default_rng(args.seed)
    rows, lat, phases = [], [], []
    load_before = _load()
    cpu0 = time.process_time()
    for e in range(args.episodes):
        seed = args.seed + e
        actions, env_r, env_n, collided = None, 0.0, 0, True
        for _ in range(20):                               # a sequence that does not crash in the env
            actions, env_r, env_n, collided = env_episode(cfg, seed, None, args.steps, rng)
            if not collided:
                break
        t0 = time.monotonic()
        mav_r, mav_n, lats, phs, _ = mavlink_episode(cfg, seed, actions, args.instance, args.overrides)
        lat += lats
        phases += phs
        row = {"episode": e, "scene_seed": seed, "steps": len(actions), "actions": actions,
               "env_reward": env_r, "mavlink_reward": mav_r, "reward_rel_diff": abs(mav_r - env_r) / max(abs(env_r), 1e-9),
               "env_points": env_n, "mavlink_points": mav_n, "points_rel_diff": abs(mav_n - env_n) / max(env_n, 1),
               "mavlink_wall_s": time.monotonic() - t0}
        rows.append(row)
        if not args.json:
            print(f"episode {e} (scene {seed}, {len(actions)} steps): reward env {env_r:.3f} mavlink {mav_r:.3f} "
                  f"({100 * row['reward_rel_diff']:.1f} %), points env {env_n} mavlink {mav_n} "
                  f"({100 * row['points_rel_diff']:.1f} %)", flush=True)
    flight = None
    if args.latency_steps > 0:
        from mission.decision.runtimes import load_policy
        policy = load_policy(args.latency_policy, cfg, seed=args.seed)
        t0 = time.monotonic()
        # a real VLP-16 sends a packet every 1.33 ms; the simulator sends what fired since its last batch
        # (autopilot.lidar_send_period_s), and latency counts from a batch's last packet, so a long batch
        # adds its own decoding to the figure: this flight batches once per physics step (15 packets)
        period = [f"autopilot.lidar_send_period_s={args.latency_send_period}"] if args.latency_send_period > 0 else []
        _, n, lats, phs, extra = mavlink_episode(cfg, args.seed, None, args.instance, [*args.overrides, *period],
                                                 policy=policy, steps=args.latency_steps,
                                                 speedup=args.latency_speedup)
        lat, phases = lats, phs                           # the figure is this flight's alone
        flight = {"policy": args.latency_policy, "scene_seed": args.seed, "map_points": n,
                  "speedup": args.latency_speedup,
                  "lidar_send_period_s": args.latency_send_period or cfg.autopilot.lidar_send_period_s,
                  "wall_s": time.monotonic() - t0, **extra}
        if not args.json:
            print(f"latency flight ({pathlib.Path(args.latency_policy).name}, safety on, simulator at --speedup "
                  f"{args.latency_speedup}): {extra['steps']} steps, "
                  f"{n} map points, "
                  f"{extra['collisions']} collisions, {extra['early_rotations']} rotations complete on their last "
                  f"firing, {extra['late_returns']} late returns, {extra['map_rebuilds']} map restores", flush=True)
    view = None
    if args.view and args.latency_steps > 0:              # the same flight again, the live view on
        rrd = pathlib.Path(tempfile.mkdtemp(prefix="bench-fly-view-")) / "view.rrd"
        _, n_v, lats_v, phs_v, extra_v = mavlink_episode(cfg, args.seed, None, args.instance,
                                                         [*args.overrides, *period], policy=policy,
                                                         steps=args.latency_steps, view=str(rrd),
                                                         speedup=args.latency_speedup)
        on, off = latency_summary(lats_v, phs_v), latency_summary(lat, phases)
        view = {"view_off": {k: off[k] for k in ("samples", "p50_ms", "p99_ms", "max_ms")},
                "view_on": {k: on[k] for k in ("samples", "p50_ms", "p99_ms", "max_ms")},
                "p50_ratio_on_off": on["p50_ms"] / off["p50_ms"] if off["samples"] and on["samples"] else None,
                "p99_ratio_on_off": on["p99_ms"] / off["p99_ms"] if off["samples"] and on["samples"] else None,
                "rrd": str(rrd), "rrd_bytes": rrd.stat().st_size if rrd.exists() else 0,
                "sent": extra_v["view_sent"], "dropped": extra_v["view_dropped"], "map_points": n_v,
                "caller_us_per_step": 1e6 * extra_v["view_caller_s"] / max(extra_v["steps"], 1),
                "feeder_cpu_us_per_step": 1e6 * extra_v["view_feeder_cpu_s"] / max(extra_v["steps"], 1)}
        if not args.json:
            print(f"live view (Rerun, .rrd): latency p50 {off['p50_ms']:.1f} → {on['p50_ms']:.1f} ms, p99 "
                  f"{off['p99_ms']:.1f} → {on['p99_ms']:.1f} ms (off → on; ratio p50 {view['p50_ratio_on_off']:.2f}, "
                  f"p99 {view['p99_ratio_on_off']:.2f}); {view['sent']} view messages, {view['dropped']} dropped; in the "
                  f"flight's process per step: {view['caller_us_per_step']:.0f} µs in the callers, "
                  f"{view['feeder_cpu_us_per_step']:.0f} µs CPU in the feeder thread", flush=True)
    latency = latency_summary(lat, phases)
    latency["load_avg_before"], latency["load_avg_after"] = load_before, _load()
    latency["bench_cpu_s"] = time.process_time() - cpu0
    result = {"episodes": rows, "latency_flight": flight,
              "within_10_percent": all(r["reward_rel_diff"] <= 0.1 and r["points_rel_diff"] <= 0.1 for r in rows),
              "latency_ms_p50": latency["p50_ms"], "latency_ms_p99": latency["p99_ms"],
              "latency_samples": latency["samples"], "latency": latency, "view": view}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"all episodes within 10 %: {result['within_10_percent']}")
        if latency["samples"]:
            print(f"scan-to-setpoint latency over {latency['samples']} steps: p50 {latency['p50_ms']:.1f} ms, "
                  f"p99 {latency['p99_ms']:.1f} ms, max {latency['max_ms']:.1f} ms (target p99 ≤ 20 ms: "
                  f"{'met' if latency['target_p99_met'] else 'NOT met'}); load average "
                  f"{' '.join(f'{x:.2f}' for x in latency['load_avg_before'])} before, "
                  f"{' '.join(f'{x:.2f}' for x in latency['load_avg_after'])} after")
            print("  phase medians (p99), ms: " + ", ".join(f"{k} {v['p50']:.2f} ({v['p99']:.1f})"
                                                          for k, v in latency["phases_ms"].items()))
    return 0 if result["within_10_percent"] else 1


def main(argv: list[str] | None = None, prog: str = "aerolidar bench fly") -> int:
    parser = command_parser(prog, "Fidelity (MAVLink flight vs in-process env) and scan-to-setpoint latency.")
    parser.add_argument("--episodes", type=int, default=2,
                        help="fidelity episodes: scene seeds flown in the env and over MAVLink")
    parser.add_argument("--steps", type=int, default=8, help="actions per fidelity episode")
    parser.add_argument("--seed", type=int, default=0, help="scene seed of the first episode")
    parser.add_argument("--latency-steps", type=int, default=100,
                        help="steps of the extra latency flight (0: none, the episodes' samples are the figure)")
    parser.add_argument("--latency-policy", default="greedy",
                        help="policy of the latency flight: greedy (no collision in the evaluation, so the flight "
                             "lasts), random, or a policy file such as policy/pretrained/default.json")
    parser.add_argument("--latency-send-period", type=float, default=0.02,
                        help="the latency flight's simulator sends LIDAR packets every this many sim s (0: the "
                             "config's autopilot.lidar_send_period_s) (default: 0.02, every physics step)")
    parser.add_argument("--latency-speedup", default="1",
                        help="the latency flight's simulator pace (default 1: real time, the sensor's own packet "
                             "rate, as on the drone; 4 feeds the receiver four times a VLP-16's data rate)")
    parser.add_argument("--quick", action="store_true", help="1 episode of 4 steps and a 10-step latency flight")
    parser.add_argument("--view", action="store_true",
                        help="fly the latency flight again with the live Rerun view on (an .rrd) and compare the latency")
    parser.add_argument("--instance", type=int, default=77, help="simulator instance: every port + i")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    return run_cli(parser, argv, _run)


if __name__ == "__main__":
    raise SystemExit(main())
