"""The paper's MDP as a gymnasium env: ``aerolidar/LidarMapping-v0`` (docs/design.md, "The MDP, exactly").

One step: the vehicle (:class:`sim.vehicle.Vehicle`) flies C_step metres along the action
(:mod:`mission.actions`) with physics at ``env.physics_hz``, its whole path swept against the world so a
collision cannot be skipped; then the LIDAR completes one full scan hovering at the new position (level,
at the vehicle's heading); the scan goes through Algorithm 1 (:class:`mission.perception.PointMap`),
the reward and the observation at the new position come from the episode's
:class:`mission.perception.Observer` (Eq. 6-8 and the matrices of Eq. 1-4; with ``explorer.enabled`` also
``obs["grids"]`` and the novelty term, :mod:`mission.perception.explorer`): the controller builds the same.

* ``reset``: a new procedural scene per episode (its seed drawn from the reset seed) or the fixed
  ``scene.seed`` (``env.new_scene_per_episode``); the world is rebuilt only when the scene changes.
  ``scene_pool_size`` > 0 (what Ape-X actors use) draws each episode's scene from a pool of built ones
  instead, refreshed every ``scene_pool_refresh_episodes`` episodes (:mod:`sim.scene_pool`). The
  vehicle starts at a free point ``mdp.altitude_m`` above the ground (or at ``env.spawn_ned_m``, or at an
  altitude drawn from ``env.spawn_altitude_range_m``); that start is the origin o. A first scan there makes
  O_0 (it earns no reward).
* A move that would leave ``[mdp.min_altitude_m, mdp.max_altitude_m]`` (above the ground, down = 0) is
  clipped to the limit. A collision ends the episode (terminated) with reward C_col and no scan;
  ``mdp.max_steps`` steps truncate it.
* ``info``: ``new_points`` |V_t|, ``total_points`` |O_t|, ``collision`` (bool), ``collision_point_ned``
  (3,) and ``collision_part`` (None when none), ``coverage``, ``position_ned`` (3,) absolute, ``step``,
  ``scene_seed``.
* **Coverage** is the fraction of ground-truth surface samples (``scene.sample_surface`` at
  ``env.coverage_spacing_m``) whose cubic cell (edge ``env.coverage_cell_m``, on the NED grid) holds at
  least one map point. It is exact for that definition and updated from V_t alone each step (a sorted
  array of the samples' cells; a ``searchsorted`` of the new points' cells).

``env.unwrapped.timings`` accumulates seconds spent in ``physics``, ``raycast``, ``insertion``,
``observation`` and ``coverage`` (what ``aerolidar bench sim`` prints).

Make it with ``gymnasium.make("aerolidar/LidarMapping-v0", config=cfg)`` after ``import sim`` (the package
registers it), or ``gymnasium.make("sim:aerolidar/LidarMapping-v0")`` without the import. ``config`` is a
:class:`~mission.config.Config`, a YAML path or ``None`` (defaults), ``overrides`` a list of ``key=value``.
"""
from __future__ import annotations

import math
import time
from typing import Any, Optional, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from mission.actions import action_count, displacement
from mission.config import Config, load_config
from mission.decision.interface import DecisionContext
from mission.perception import Observer, PointMap
from mission.perception.explorer import HEIGHT_FLOOR, grid_shape
from sim import ENV_ID          # the package registers the env with gymnasium
from sim.render import render_topdown
from sim.scene_pool import PooledScene, ScenePool

_KEY_BIAS = 1 << 20


class SpawnError(ValueError):
    """The configured spawn point is inside or too close to geometry, or outside the altitude limits."""


def _cell_keys(points: np.ndarray, cell_m: float) -> np.ndarray:
    """(N,) int64 key of each (N, 3) point's cubic cell (21 bits per axis, ±1e6 cells)."""
    c = np.floor(points / cell_m).astype(np.int64) + _KEY_BIAS
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


class CoverageTracker:
    """Fraction of surface samples (M, 3) whose cell of edge ``cell_m`` holds a map point; incremental."""

    def __init__(self, samples_ned: np.ndarray, cell_m: float):
        self.cell_m, self.n_samples = float(cell_m), len(samples_ned)
        keys = _cell_keys(np.asarray(samples_ned, np.float64).reshape(-1, 3), self.cell_m)
        self.cells, self.counts = np.unique(keys, return_counts=True)
        ijk = np.stack([(self.cells >> 42) & 0x1FFFFF, (self.cells >> 21) & 0x1FFFFF, self.cells & 0x1FFFFF], 1)
        self.centers = (ijk - _KEY_BIAS + 0.5) * self.cell_m            # (cells, 3) NED centre of each cell
        self.reset()

    def reset(self) -> None:
        self.covered = np.zeros(len(self.cells), bool)
        self.n_covered = 0

    def add(self, points_ned: np.ndarray) -> float:
        """Mark the cells of new map points (K, 3); returns the coverage in [0, 1]."""
        if len(points_ned) and len(self.cells):
            keys = np.unique(_cell_keys(points_ned, self.cell_m))
            idx = np.searchsorted(self.cells, keys)
            ok = idx < len(self.cells)
            idx, keys = idx[ok], keys[ok]
            hit = idx[self.cells[idx] == keys]
            new = hit[~self.covered[hit]]
            self.covered[new] = True
            self.n_covered += int(self.counts[new].sum())
        return self.coverage

    def uncovered_within(self, position_ned: np.ndarray, radius_m: float) -> int:
        """Uncovered surface cells whose centre lies within ``radius_m`` of ``position_ned`` (3,)."""
        d2 = ((self.centers - np.asarray(position_ned, np.float64).reshape(1, 3)) ** 2).sum(1)
        return int(np.count_nonzero(~self.covered & (d2 <= radius_m * radius_m)))

    @property
    def coverage(self) -> float:
        return self.n_covered / self.n_samples if self.n_samples else 0.0


class _ThreadedCaster:
    """The world's ``cast`` with a fixed Embree thread count (what :class:`sim.lidar.LidarSim` calls)."""

    def __init__(self, world, threads: int):
        self.world, self.threads = world, int(threads)

    def cast(self, origins, directions, max_range_m, backend="embree"):
        if backend == "embree":
            return self.world.cast(origins, directions, max_range_m, backend, threads=self.threads)
        return self.world.cast(origins, directions, max_range_m, backend)


def _resolve_config(config: Any, overrides: Sequence[str]) -> Config:
    """A Config from a Config, a YAML path or None (defaults), with ``key=value`` overrides applied."""
    if isinstance(config, Config):
        if not overrides:
            return config
        from mission.config import _apply_override, build_config   # the same parser as --set
        data = config.to_dict()
        for item in overrides:
            _apply_override(data, item)
        return build_config(data, source=f"{config.source} + overrides")
    if config is None or isinstance(config, str) or hasattr(config, "__fspath__"):
        return load_config(config, list(overrides))
    raise TypeError(f"config must be a mission.config.Config, a YAML path or None, got {type(config).__name__}")


class LidarMappingEnv(gym.Env):
    """The LIDAR mapping MDP. Observation ``{"matrices": (2, n, m) float32, "position": (3,) float32}``
    (density, closeness; position relative to the origin o, NED metres); ``Discrete(7)`` (5 if planar)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, config: Config | str | None = None, render_mode: Optional[str] = None,
                 overrides: Sequence[str] = (), scene_pool_size: int = 0, scene_pool_refresh_episodes: int = 10):
        self.cfg = _resolve_config(config, overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        p, mdp = self.cfg.perception, self.cfg.mdp
        self.action_space = spaces.Discrete(action_count(mdp.planar))
        # True bounds: δ-separated points in a ball of radius C_range number at most (2 C_range/δ + 1)³
        # (disjoint δ/2-balls), and T moves of C_step reach at most T·C_step (+ tolerance) per axis.
        max_density = (2.0 * p.c_range_m / p.delta_ob_m + 1.0) ** 3 / p.c_max
        high = np.stack([np.full((p.n_rows, p.m_cols), max_density, np.float32),
                         np.ones((p.n_rows, p.m_cols), np.float32)])
        reach = mdp.max_steps * mdp.c_step_m + self.cfg.vehicle.arrive_tolerance_m + 1.0
        self.observation_space = spaces.Dict({
            "matrices": spaces.Box(0.0, high, dtype=np.float32),
            "position": spaces.Box(-reach, reach, shape=(3,), dtype=np.float32),
        })
        if self.cfg.explorer.enabled:          # the explorer preset's grids (mission/perception/explorer.py)
            self.observation_space["grids"] = spaces.Box(HEIGHT_FLOOR, 1.0, shape=grid_shape(self.cfg.explorer),
                                                         dtype=np.float32)
        if self.cfg.explorer.shield:           # the moves the shield allows (mission/perception/shield.py)
            self.observation_space["allowed"] = spaces.Box(0.0, 1.0, shape=(action_count(mdp.planar),), dtype=np.float32)
        self.timings = {k: 0.0 for k in ("physics", "raycast", "insertion", "observation", "coverage")}
        self._scene = self._world = self._lidar = self._coverage_index = None
        self._scene_seed: Optional[int] = None
        pooled = scene_pool_size > 0 and self.cfg.env.new_scene_per_episode and self.cfg.scene.kind != "mesh"
        self._pool = ScenePool(scene_pool_size, scene_pool_refresh_episodes, self._make_scene) if pooled else None
        self._vehicle = self._map = None
        self._done = True
        self._path: list[np.ndarray] = []

    # ------------------------------------------------------------------ episode
    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        from sim.vehicle import Vehicle
        cfg = self.cfg
        scene_seed = int(self.np_random.integers(2 ** 31))       # drawn always, so the streams below match
        if not cfg.env.new_scene_per_episode or cfg.scene.kind == "mesh":
            scene_seed = cfg.scene.seed                              # a mesh file is one scene whatever the seed
        if self._pool is not None:                                   # cheap resets: a pooled scene
            self._scene_seed, self._scene, self._world, self._coverage_index = self._pool.draw(scene_seed, self.np_random)
        elif self._world is None or scene_seed != self._scene_seed:
            self._build_world(scene_seed)
        self._lidar = self._make_lidar(int(self.np_random.integers(2 ** 31)))
        start = self._spawn()
        self._vehicle = Vehicle(cfg.vehicle, self._world, start)
        self.origin_ned = start.copy()
        self._map = PointMap(cfg.perception.delta_ob_m)
        self._observer = Observer(cfg, start)
        self._coverage_index.reset()
        self._path = [start.copy()]
        self._t, self._done = 0, False
        kept = self._scan()
        self._observer.first_scan(kept, start)
        return self._obs(), self._info(len(kept), None)

    def step(self, action):
        if self._done:
            raise RuntimeError("LidarMappingEnv.step called on a finished episode: call reset() first")
        cfg = self.cfg
        move = displacement(action, cfg.mdp.c_step_m, cfg.mdp.planar)
        self._t += 1
        collision = None
        t0 = time.perf_counter()
        veh = self._vehicle
        if np.any(move):
            target = veh.position_ned + move
            target[2] = min(max(target[2], -cfg.mdp.max_altitude_m), -cfg.mdp.min_altitude_m)
            timeout = 4.0 * cfg.mdp.c_step_m / min(cfg.vehicle.max_speed_xy_m_s, cfg.vehicle.max_speed_down_m_s,
                                                   cfg.vehicle.max_speed_up_m_s) + 10.0
            collision = veh.fly_to(target, timeout, dt_s=1.0 / cfg.env.physics_hz).collision
        if collision is None and cfg.env.settle_s > 0:
            collision = veh.hover(cfg.env.settle_s, dt_s=1.0 / cfg.env.physics_hz)
        self.timings["physics"] += time.perf_counter() - t0
        self._path.append(veh.position_ned)
        if collision is None:
            kept = self._scan()
        else:
            kept = np.zeros((0, 3))
        reward = self._observer.step(kept, veh.position_ned, collision is not None)
        terminated = collision is not None
        truncated = not terminated and self._t >= cfg.mdp.max_steps
        self._done = terminated or truncated
        return self._obs(), float(reward), terminated, truncated, self._info(len(kept), collision)

    def render(self):
        """``render_mode="rgb_array"``: the top-down picture (:meth:`render_topdown`); otherwise None."""
        if self.render_mode != "rgb_array":
            return None
        return self.render_topdown()

    def render_topdown(self, size_px: int = 512) -> np.ndarray:
        """(size_px, size_px, 3) uint8: the map seen from above, coloured by height, and the path so far."""
        pts = self._map.points if self._map is not None else np.zeros((0, 3))
        path = np.array(self._path) if self._path else None
        return render_topdown(pts, path, size_px=size_px)

    def close(self):
        if self._pool is not None:
            self._pool.close()
        elif self._world is not None and hasattr(self._world, "close"):
            self._world.close()
        self._world = None
        self._scene_seed = None

    # ------------------------------------------------------------------ pieces
    @property
    def world(self):
        return self._world

    @property
    def vehicle(self):
        return self._vehicle

    @property
    def point_map(self) -> PointMap:
        return self._map

    def decision_context(self) -> DecisionContext:
        """What a planner deciding the next step sees: the onboard map O_t, the vehicle's position, the mission
        origin o (both absolute NED) and the number of steps taken (evaluation and Ape-X demonstrators)."""
        mdp = self.cfg.mdp
        return DecisionContext(map=self._map, position_ned=self._vehicle.position_ned, origin_ned=self.origin_ned,
                               c_step_m=mdp.c_step_m, planar=mdp.planar, step=self._t)

    @property
    def coverage_tracker(self) -> CoverageTracker:
        """The ground-truth coverage of this episode (what ``info["coverage"]`` reads)."""
        return self._coverage_index

    def _build_world(self, scene_seed: int) -> None:
        self.close()
        self._scene_seed, self._scene, self._world, self._coverage_index = self._make_scene(scene_seed)

    def _make_scene(self, scene_seed: int) -> PooledScene:
        """Build scene ``scene_seed``: the scene, its world (raycasts, spawn checks) and coverage index."""
        from sim.scene import make_scene
        from sim.world import World
        scene = make_scene(self.cfg.scene, scene_seed, clear_spawn=False)      # training scenes keep their centre
        world = World(scene, query_threads=self.cfg.env.raycast_threads)
        samples = scene.sample_surface(self.cfg.env.coverage_spacing_m, seed=scene_seed)
        return PooledScene(scene_seed, scene, world, CoverageTracker(samples, self.cfg.env.coverage_cell_m))

    def _make_lidar(self, seed: int):
        from sim.lidar import LidarSim
        return LidarSim(self.cfg.lidar, _ThreadedCaster(self._world, self.cfg.env.raycast_threads), seed)

    def _spawn(self) -> np.ndarray:
        cfg = self.cfg
        r = cfg.vehicle.radius_m
        if cfg.env.spawn_ned_m is not None:
            p = np.array(cfg.env.spawn_ned_m, dtype=np.float64)
            up = -p[2]
            if not cfg.mdp.min_altitude_m <= up <= cfg.mdp.max_altitude_m:
                raise SpawnError(f"env.spawn_ned_m {tuple(p)}: altitude {up} m is outside "
                                 f"[mdp.min_altitude_m, mdp.max_altitude_m] = [{cfg.mdp.min_altitude_m}, "
                                 f"{cfg.mdp.max_altitude_m}]")
            from sim.scene import SceneError
            try:
                self._world.check_spawn(p, r)
            except SceneError as e:
                raise SpawnError(f"env.spawn_ned_m: {e} (scene {self._scene.name!r})") from None
            return p
        alts = (cfg.mdp.altitude_m, cfg.mdp.altitude_m)
        if cfg.env.spawn_altitude_range_m is not None:
            alts = tuple(float(a) for a in cfg.env.spawn_altitude_range_m)
            if not cfg.mdp.min_altitude_m <= alts[0] <= alts[1] <= cfg.mdp.max_altitude_m:
                raise SpawnError(f"env.spawn_altitude_range_m {alts}: want low ≤ high within [mdp.min_altitude_m, "
                                 f"mdp.max_altitude_m] = [{cfg.mdp.min_altitude_m}, {cfg.mdp.max_altitude_m}]")
        return np.asarray(self._world.sample_spawn(self.np_random, r, altitude_m=alts), np.float64)

    def _scan(self) -> np.ndarray:
        """One full scan hovering at the vehicle's pose; insert it; returns V_t (K, 3)."""
        from sim.lidar import static_pose
        veh = self._vehicle
        yaw = veh.state.yaw_rad
        c, s = math.cos(yaw), math.sin(yaw)
        pose_at = static_pose(veh.position_ned, np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))
        t0 = time.perf_counter()
        points = np.asarray(self._lidar.scan(pose_at, veh.time_s).points(), np.float64)
        t1 = time.perf_counter()
        kept = points[self._map.insert(points)]
        t2 = time.perf_counter()
        self._coverage_index.add(kept)
        self.timings["raycast"] += t1 - t0
        self.timings["insertion"] += t2 - t1
        self.timings["coverage"] += time.perf_counter() - t2
        return kept

    def _obs(self) -> dict[str, np.ndarray]:
        t0 = time.perf_counter()
        obs = self._observer.observe(self._map, self._vehicle.position_ned)
        self.timings["observation"] += time.perf_counter() - t0
        return obs

    def _info(self, new_points: int, collision) -> dict[str, Any]:
        return {"new_points": int(new_points), "total_points": len(self._map),
                "collision": collision is not None,
                "collision_point_ned": None if collision is None else np.asarray(collision.point_ned, float),
                "collision_part": None if collision is None else collision.part,
                "coverage": float(self._coverage_index.coverage), "new_voxels": int(self._observer.new_voxels),
                "position_ned": self._vehicle.position_ned, "step": self._t, "scene_seed": self._scene_seed}


def make_env(config: Config | str | None = None, render_mode: Optional[str] = None,
             overrides: Sequence[str] = ()) -> gym.Env:
    """``gymnasium.make(ENV_ID, ...)``, importable by reference: ``functools.partial(make_env, cfg)`` is a
    pickle-safe ``env_fn`` for ``AsyncVectorEnv`` under any start method (a spawned worker imports this
    module, which registers the env)."""
    return gym.make(ENV_ID, config=config, render_mode=render_mode, overrides=overrides)

