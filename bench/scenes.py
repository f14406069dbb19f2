"""Figures for scenes and the World: build times, rays/s of both backends, sweep and clearance cost.

    aerolidar bench scenes [--buildings 200] [--repeats 5] [--json]

Medians over ``repeats`` runs, all measured in the same process (compare ratios, not absolute
numbers, on a shared machine); the ``*_cpu_*`` figures use this process's CPU time. The raycast uses a
VLP-16-like fan (16 channels, ±15°, 0.2°) from a free point 30 m above the street, one thread for each backend.
"""
from __future__ import annotations

import json

import numpy as np

from bench.timing import median_time
from mission.cli.common import command_parser


def vlp16_directions(azimuth_step_deg: float = 0.2) -> np.ndarray:
    """(16·360/step, 3) unit directions, NED, of a level VLP-16 fan."""
    el = np.deg2rad(np.linspace(-15.0, 15.0, 16))
    az = np.deg2rad(np.arange(0.0, 360.0, azimuth_step_deg))
    a, e = np.meshgrid(az, el, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), -np.sin(e)], axis=-1).reshape(-1, 3)


def _median_s(fn, repeats: int, cpu: bool = False) -> float:
    """Median seconds of ``fn()``: wall clock, or this process's CPU time (``cpu``)."""
    t = median_time(fn, repeats)
    return t.cpu_s if cpu else t.wall_s


def measure(n_buildings: int = 200, repeats: int = 5, seed: int = 0) -> dict:
    """Run the measurements and return a flat dict of figures (units in the keys)."""
    from mission.config import SceneConfig
    from sim.scene import downtown, downtown_config_for_buildings
    from sim.world import World

    cfg = downtown_config_for_buildings(n_buildings) if n_buildings else SceneConfig()
    scene = downtown(cfg, seed)
    out = {"buildings": scene.counts["buildings"], "triangles": scene.n_triangles, "size_m": cfg.size_m}
    out["scene_build_ms"] = 1e3 * _median_s(lambda: downtown(cfg, seed), repeats)
    out["world_build_ms"] = 1e3 * _median_s(lambda: World(scene).close(), repeats)       # pybullet is lazy

    def with_pybullet():
        w = World(scene)
        assert w.pybullet_client is not None       # built lazily: this builds it
        w.close()
    out["world_build_with_pybullet_ms"] = 1e3 * _median_s(with_pybullet, repeats)
    world = World(scene)
    try:
        rng = np.random.default_rng(seed)
        origin = world.sample_spawn(rng, 1.0, (30.0, 30.0))
        d = vlp16_directions()
        o = np.tile(origin, (len(d), 1))
        world.cast(o, d, 100.0, threads=1)
        t_e = _median_s(lambda: world.cast(o, d, 100.0, backend="embree", threads=1), repeats)
        t_p = _median_s(lambda: world.cast(o, d, 100.0, backend="pybullet"), max(1, repeats // 2))
        c_e = _median_s(lambda: world.cast(o, d, 100.0, backend="embree", threads=1), repeats, cpu=True)
        c_p = _median_s(lambda: world.cast(o, d, 100.0, backend="pybullet"), max(1, repeats // 2), cpu=True)
        out.update(rays_per_scan=len(d), embree_rays_per_s=len(d) / t_e, pybullet_rays_per_s=len(d) / t_p,
                   embree_over_pybullet=t_p / t_e, embree_rays_per_cpu_s=len(d) / c_e,
                   pybullet_rays_per_cpu_s=len(d) / c_p, embree_over_pybullet_cpu=c_p / c_e)
        p0 = origin
        world.sphere_sweep(p0, p0 + [0.1, 0, 0], 0.5)
        n_sw = 2000
        steps = rng.normal(size=(n_sw, 3)) * 0.1
        t_s = _median_s(lambda: [world.sphere_sweep(p0, p0 + s, 0.5) for s in steps], repeats)
        out["sphere_sweep_us"] = 1e6 * t_s / n_sw
        pts = origin + rng.normal(size=(10000, 3)) * 10
        out["clearance_us_per_point"] = 1e6 * _median_s(lambda: world.clearance(pts), repeats) / len(pts)
        out["spawn_ms"] = 1e3 * _median_s(lambda: world.sample_spawn(rng, 0.5, (5.0, 40.0)), repeats)
        out["sample_surface_1m_ms"] = 1e3 * _median_s(lambda: scene.sample_surface(1.0), max(1, repeats // 2))
    finally:
        world.close()
    return out


def main(argv: list[str] | None = None, prog: str = "aerolidar bench scenes") -> int:
    parser = command_parser(prog, __doc__.splitlines()[0], config=False)
    parser.add_argument("--buildings", type=int, default=200, help="about this many buildings (0: default scene)")
    parser.add_argument("--repeats", type=int, default=5, help="timed builds per figure (median)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    fig = measure(args.buildings, args.repeats)
    if args.json:
        print(json.dumps(fig))
    else:
        for k, v in fig.items():
            print(f"{k:>24}: {v:,.3f}" if isinstance(v, float) else f"{k:>24}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
