"""The evaluation episodes flown for real: ``aerolidar sim`` as a child process + the onboard controller.

For each held-out reset seed the in-process env (:class:`sim.env.LidarMappingEnv`) is reset once to learn
that episode's scene seed X and to build its ground truth (the coverage samples). Then:

1. ``aerolidar sim --seed X`` starts (:class:`sim.launcher.SimProcess`) on the same
   config, with ``scene.spawn_clearance_m = 0`` where the config has it, so its scene is the env's scene
   (``speedup`` 2 by default: at ``max`` a loaded machine starves the setpoint stream and PX4's offboard
   failsafe lands the vehicle, as it would a real one);
   the vehicle starts on the ground at the simulator's spawn for X (:func:`sim.sitl.spawn_on_ground`,
   recomputed here to place the flight in the scene's frame) and takes off to ``mdp.altitude_m``;
2. ``aerolidar fly`` (in this process, as ``aerolidar demo`` runs it) flies ``steps`` MDP steps of the
   policy over MAVLink and the VLP-16 packet stream, safety layer on, and writes its run folder;
3. the flight is scored from that folder alone, as a user would: ``map.ply`` (the map O_t in the order
   its points entered it: the first scan, then each step's V_t), ``steps.csv`` (points kept, reward,
   collision per step) and ``trajectory.csv`` (the vehicle's poses). Points and poses (home-relative)
   are moved into the scene's frame by the spawn point, and coverage, stuck steps and path length are
   computed with the same definitions as in process (:class:`policy.evaluate.EpisodeStats`).

The start differs from the in-process episode's (the env starts in the air at a random free point; the
simulator on the ground at its spawn), so the two rows compare policies on the same scenes, not the
same trajectories. The reward is the controller's, Eq. 6-8 from the mission origin (``explorer.novelty_reward``
is 0 in an evaluation config).
"""
from __future__ import annotations

import csv
import json
import os
import pathlib

import numpy as np

from mission.config import Config
from policy.evaluate import EpisodeStats, with_overrides


def _read_csv(path: pathlib.Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _status(folder: pathlib.Path) -> str:
    """The run's ``summary.json`` status (``completed``, ``interrupted``, …; ``""`` without one)."""
    try:
        return str(json.loads((folder / "summary.json").read_text()).get("status", ""))
    except (OSError, ValueError):
        return ""


def _map_points_ned(folder: pathlib.Path) -> np.ndarray:
    """(K, 3) local NED points of the run's ``map.ply`` (stored x = east, y = north, z = up)."""
    import open3d as o3d
    pc = o3d.io.read_point_cloud(str(folder / "map.ply"))
    xyz = np.asarray(pc.points, np.float64)
    return np.stack([xyz[:, 1], xyz[:, 0], -xyz[:, 2]], 1) if len(xyz) else np.zeros((0, 3))


def score_flight(folder: pathlib.Path, policy: str, seed: int, tracker, spawn_ned: np.ndarray, reach_m: float,
                 mission_steps: int) -> EpisodeStats:
    """The :class:`EpisodeStats` of a flight's run folder against the ground truth ``tracker`` (a
    :class:`sim.env.CoverageTracker` of the scene); ``spawn_ned`` (3,) is home in the scene's frame."""
    rows = [r for r in _read_csv(folder / "steps.csv") if int(r["step"]) >= 1]    # step 0: the first scan
    traj = _read_csv(folder / "trajectory.csv")
    pts = _map_points_ned(folder) + spawn_ned
    kept = np.array([int(r["points_kept"]) for r in rows], np.int64)
    first = len(pts) - int(kept.sum())
    if first < 0:
        raise ValueError(f"{folder}: map.ply holds {len(pts)} points, fewer than steps.csv's {int(kept.sum())}")
    t_pose = np.array([float(r["time_s"]) for r in traj])
    ned = np.array([[float(r["north_m"]), float(r["east_m"]), float(r["down_m"])] for r in traj]) + spawn_ned

    def pose_at(t: float) -> np.ndarray:
        return ned[min(int(np.searchsorted(t_pose, t)), len(ned) - 1)]

    tracker.reset()
    curve = [tracker.add(pts[:first])]
    path = [pose_at(float(rows[0]["time_s"])) if rows else ned[-1]]
    stuck, collided_at, edge = 0, None, first
    for k, r in enumerate(rows, start=1):
        curve.append(tracker.add(pts[edge:edge + kept[k - 1]]))
        edge += kept[k - 1]
        path.append(pose_at(float(r["time_s"])))
        if int(r["collided"]):
            collided_at = k
        elif k <= mission_steps and kept[k - 1] == 0 and tracker.uncovered_within(path[-1], reach_m) > 0:
            stuck += 1
    path[0] = path[1] if len(path) > 1 and np.linalg.norm(path[0] - path[1]) < 1e-9 else path[0]
    steps = len(rows)
    k = min(steps, mission_steps)
    seg = np.linalg.norm(np.diff(np.array(path), axis=0), axis=1)
    rewards = [float(r["reward"]) for r in rows]
    return EpisodeStats(policy, int(seed), float(sum(rewards[:k])), int(kept[:k].sum()), float(curve[k]),
                        int(collided_at is not None and collided_at <= mission_steps), float(seg[:k].sum()), k,
                        coverage_3t=float(curve[-1]), collision_3t=int(collided_at is not None),
                        stuck_steps=stuck, stuck_fraction=stuck / max(k, 1), mode="mavlink",
                        coverage_curve=np.array(curve))


def fly_episodes(policy_spec: str, cfg: Config, env, seeds: list[int], label: str, *, steps: int,
                 mission_steps: int, instance: int, folder: pathlib.Path, ready_timeout_s: float = 120.0,
                 speedup: str = "2") -> list[EpisodeStats]:
    """Fly ``policy_spec`` (a name or policy file ``aerolidar fly --policy`` takes) once per held-out seed;
    ``env`` is the in-process env of ``cfg`` (used for the scene seeds and the ground truth)."""
    from mission.cli import fly as cli_fly
    from sim.launcher import SimProcess
    from sim.sitl import spawn_on_ground

    sets = ["scene.spawn_clearance_m=0"] if hasattr(cfg.scene, "spawn_clearance_m") else []
    fcfg = with_overrides(cfg, sets)
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cfg_path = fcfg.dump(folder / "flight_config.yaml")
    out = []
    for seed in seeds:
        env.reset(seed=seed)
        base = env.unwrapped
        scene_seed = int(base._scene_seed)
        spawn = np.asarray(spawn_on_ground(base.world, fcfg.vehicle.radius_m, scene_seed), np.float64)
        run = folder / f"{label.replace(' ', '_').replace('/', '_')}-{seed}"
        sim_log = folder / f"sim-{label.replace(' ', '_').replace('/', '_')}-{seed}.log"
        with SimProcess(instance=instance, speedup=speedup, log_path=sim_log,
                        args=("--seed", str(scene_seed), "--config", str(cfg_path))) as sim:
            sim.wait_ready(ready_timeout_s)
            code = cli_fly.main(["--connect", sim.api_address, "--lidar", sim.lidar_address, "--policy", policy_spec,
                                 "--steps", str(steps), "--out", str(run), "--config", str(cfg_path)],
                                prog="aerolidar evaluate: fly")
        if not (run / "steps.csv").is_file():
            raise RuntimeError(f"{label} seed {seed}: the flight left no steps.csv (exit status {code}, see {run})")
        if _status(run) == "interrupted":          # Ctrl-C or SIGTERM reached the controller: it landed
            raise KeyboardInterrupt                # stop here; a cut-short flight is not an episode
        e = score_flight(run, label, seed, base.coverage_tracker, spawn, float(fcfg.lidar.max_range_m), mission_steps)
        print(f"{label} (mavlink) seed {seed}: exit {code}, {e.steps} steps, coverage {e.coverage:.3f}, "
              f"reward {e.reward:.2f}, collision {e.collision}", flush=True)
        out.append(e)
    return out


def report_links(folder: pathlib.Path, relative_to: pathlib.Path) -> list[str]:
    """Markdown links to the flight report (``report.html``, :mod:`mission.products.report`) of every MAVLink
    flight under ``folder``, relative to ``relative_to``; a flight without one gets a note instead."""
    lines = []
    for run in sorted(p for p in pathlib.Path(folder).iterdir() if p.is_dir() and (p / "steps.csv").is_file()):
        report = run / "report.html"
        rel = os.path.relpath(report if report.is_file() else run, relative_to)
        lines.append(f"- [{run.name}]({rel})" if report.is_file() else f"- {run.name}: no report ({rel})")
    return lines
