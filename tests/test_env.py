"""The gymnasium env of the MDP, on small real scenes (pybullet + open3d, no mocks)."""
import functools

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from mission.actions import displacement
from mission.config import load_config
from mission.perception import observe, step_reward
from sim.env import ENV_ID, LidarMappingEnv, SpawnError, _cell_keys, make_env

SMALL = ["scene.size_m=60", "lidar.azimuth_resolution_deg=2.0", "mdp.max_steps=6",
         "env.new_scene_per_episode=false", "env.coverage_spacing_m=2.0"]


def make(*extra, **kw):
    return LidarMappingEnv(overrides=SMALL + list(extra), **kw)


def test_spaces_follow_the_config():
    env = make()
    assert env.action_space == gym.spaces.Discrete(7)
    assert env.observation_space["matrices"].shape == (2, 32, 16)
    assert env.observation_space["matrices"].dtype == np.float32
    assert env.observation_space["position"].shape == (3,)
    assert make("mdp.planar=true", "perception.n_rows=8", "perception.m_cols=4").observation_space[
        "matrices"].shape == (2, 8, 4)
    assert make("mdp.planar=true").action_space == gym.spaces.Discrete(5)


def test_check_env_passes():
    env = gym.make(ENV_ID, overrides=SMALL, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    env.close()


def test_registered_and_made_by_id():
    env = gym.make(ENV_ID, overrides=SMALL)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    env.close()


def _rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    out = [(obs, info["position_ned"])]
    rewards = []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        rewards.append(r)
        out.append((obs, info["position_ned"]))
        if term or trunc:
            break
    return rewards, out


@pytest.mark.parametrize("new_scene", ["true", "false"])
def test_same_seed_same_actions_same_rewards(new_scene):
    actions = [0, 1, 3, 6, 4, 2]
    a = make(f"env.new_scene_per_episode={new_scene}", "lidar.range_noise_m=0.02", "lidar.dropout=0.1")
    b = make(f"env.new_scene_per_episode={new_scene}", "lidar.range_noise_m=0.02", "lidar.dropout=0.1")
    ra, oa = _rollout(a, 11, actions)
    _rollout(b, 5, actions)                      # a different episode first: must not matter
    rb, ob = _rollout(b, 11, actions)
    assert ra == rb and len(ra) > 0
    for (x, pa), (y, pb) in zip(oa, ob):
        assert np.array_equal(x["matrices"], y["matrices"]) and np.array_equal(pa, pb)
    assert any(r != 0 for r in ra)


def test_new_scene_per_episode_changes_the_scene_and_fixed_keeps_it():
    env = make("env.new_scene_per_episode=true")
    seeds = {env.reset(seed=s)[1]["scene_seed"] for s in range(3)}
    assert len(seeds) == 3
    fixed = make("scene.seed=4")
    world = None
    for s in range(3):
        info = fixed.reset(seed=s)[1]
        assert info["scene_seed"] == 4
        world = world or fixed.world
        assert fixed.world is world                 # not rebuilt


def test_reward_is_step_reward_of_the_kept_points_and_obs_is_observe():
    env = make()
    cfg = env.cfg
    obs, info = env.reset(seed=2)
    origin = env.origin_ned.copy()
    assert np.array_equal(obs["position"], np.zeros(3, np.float32))
    assert info["new_points"] == info["total_points"] == len(env.point_map) > 0
    for a in [0, 1, 0, 4]:
        before = len(env.point_map)
        start = env.vehicle.position_ned
        obs, r, term, trunc, info = env.step(a)
        if term:
            break
        kept = np.array(env.point_map.points[before:])          # V_t: appended in scan order
        assert info["new_points"] == len(kept) and info["total_points"] == len(env.point_map)
        assert r == step_reward(kept, origin, False, cfg.reward)
        pos = env.vehicle.position_ned
        assert np.linalg.norm(pos - (start + displacement(a, cfg.mdp.c_step_m))) <= cfg.vehicle.arrive_tolerance_m
        assert np.allclose(obs["position"], (pos - origin).astype(np.float32))
        p = cfg.perception
        d, c = observe(env.point_map, pos, p.n_rows, p.m_cols, p.c_range_m, p.delta_ob_m)
        assert np.array_equal(obs["matrices"], np.stack([d, c]))


def _building_face(env):
    """A free spawn 2.5 m south of a building's south wall, below its roof; and that wall's north coordinate."""
    sc = env._scene
    for box, label in zip(sc.boxes, sc.box_labels):
        (n0, e0, d0), (n1, e1, d1) = box
        if sc.parts[label].startswith("building") and -d0 >= 10.0 and e1 - e0 >= 4.0:
            p = np.array([n0 - 2.5, (e0 + e1) / 2, -4.0])
            if env.world.is_free(p, 1.0):
                return p, n0
    raise AssertionError("no suitable building in the test scene")


def test_collision_terminates_with_c_col_and_where():
    probe = make()
    probe.reset(seed=0)
    spawn, wall_n = _building_face(probe)
    env = make("mdp.min_altitude_m=2", f"env.spawn_ned_m=[{spawn[0]}, {spawn[1]}, {spawn[2]}]")
    obs, info = env.reset(seed=0)
    assert np.array_equal(info["position_ned"], spawn)
    obs, r, term, trunc, info = env.step(0)                      # +N, into the wall
    assert term and not trunc and info["collision"]
    assert r == env.cfg.reward.c_col == step_reward(np.zeros((0, 3)), spawn, True, env.cfg.reward)
    assert info["collision_point_ned"][0] == pytest.approx(wall_n, abs=1e-6)
    assert info["position_ned"][0] < wall_n - env.cfg.vehicle.radius_m + 1e-9
    assert info["new_points"] == 0
    with pytest.raises(RuntimeError, match="reset"):
        env.step(6)


def test_truncation_at_max_steps():
    env = make("mdp.max_steps=3")
    env.reset(seed=0)
    flags = [env.step(6)[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


def test_altitude_limits_clip_the_move():
    probe = make()
    probe.reset(seed=0)
    rng = np.random.default_rng(0)
    while True:                         # a spawn whose column from 12 m to 25 m up is free of geometry
        p = probe.world.sample_spawn(rng, 1.0, altitude_m=(18.0, 18.0))
        if probe.world.sphere_sweep(p + [0, 0, 6.0], p - [0, 0, 7.0], 1.0) is None:
            break
    env = make("mdp.min_altitude_m=15", "mdp.altitude_m=18", "mdp.max_altitude_m=22",
               f"env.spawn_ned_m=[{p[0]}, {p[1]}, {p[2]}]")
    env.reset(seed=1)
    for _ in range(2):
        env.step(2)                                               # +D twice: 18 -> 15 (clipped)
    assert -env.vehicle.position_ned[2] == pytest.approx(15.0, abs=env.cfg.vehicle.arrive_tolerance_m)
    env.step(5), env.step(5)                                      # -D twice: -> 22 (clipped)
    assert -env.vehicle.position_ned[2] == pytest.approx(22.0, abs=env.cfg.vehicle.arrive_tolerance_m)


def test_spawn_altitude_range_draws_each_episodes_start_altitude_from_it():
    env = make("env.spawn_altitude_range_m=[10, 50]", "mdp.max_steps=1")
    ups = [-env.reset(seed=s)[1]["position_ned"][2] for s in range(12)]
    assert all(10.0 <= u <= 50.0 for u in ups) and np.ptp(ups) > 10.0, ups
    start = env.reset(seed=3)[1]["position_ned"]
    assert np.array_equal(env.origin_ned, start)                                      # the start is o
    plain = make()
    assert {-plain.reset(seed=s)[1]["position_ned"][2] for s in range(3)} == {plain.cfg.mdp.altitude_m}
    for bad in ("[50, 10]", "[1, 20]", "[20, 500]"):
        with pytest.raises(SpawnError, match=r"env.spawn_altitude_range_m .*want low ≤ high"):
            make(f"env.spawn_altitude_range_m={bad}").reset(seed=0)


def test_coverage_matches_its_definition_brute_force():
    env = make()
    env.reset(seed=4)
    for a in [0, 1, 1, 3]:
        *_, term, _, info = env.step(a)
        if term:
            break
    cell = env.cfg.env.coverage_cell_m
    samples = env._scene.sample_surface(env.cfg.env.coverage_spacing_m, seed=env._scene_seed)
    map_cells = {tuple(c) for c in np.floor(np.asarray(env.point_map.points) / cell).astype(int)}
    covered = sum(tuple(c) in map_cells for c in np.floor(samples / cell).astype(int))
    assert 0 < info["coverage"] == covered / len(samples) < 1
    assert len(np.unique(_cell_keys(samples, cell))) == len({tuple(c) for c in np.floor(samples / cell).astype(int)})


def test_spawn_inside_a_building_is_a_clear_error():
    probe = make()
    probe.reset(seed=0)
    sc = probe._scene
    b = next(i for i, lab in enumerate(sc.box_labels) if sc.parts[lab].startswith("building") and -sc.boxes[i][0][2] > 8)
    centre = sc.boxes[b].mean(axis=0)
    env = make("mdp.min_altitude_m=1", f"env.spawn_ned_m=[{centre[0]}, {centre[1]}, -3.0]")
    with pytest.raises(SpawnError, match=r"env.spawn_ned_m: .*inside building"):
        env.reset(seed=0)


def test_bad_action_is_a_clear_error():
    env = make()
    env.reset(seed=0)
    for bad in (7, -1, 2.5):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)


def test_rgb_array_render_is_a_picture_of_the_map():
    env = make(render_mode="rgb_array")
    env.reset(seed=0)
    env.step(0), env.step(1)
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and img.shape[0] >= 64
    colours = np.unique(img.reshape(-1, 3), axis=0)
    assert len(colours) > 20                                    # heights coloured, path drawn
    assert (np.abs(img.astype(int) - [230, 40, 40]).sum(-1) == 0).sum() > 10   # the red path
    assert make().render() is None


def test_async_vector_env_with_two_workers():
    cfg = load_config(None, SMALL)
    envs = gym.vector.AsyncVectorEnv([functools.partial(make_env, cfg)] * 2)     # pickled by reference
    try:
        obs, info = envs.reset(seed=[0, 1])
        assert obs["matrices"].shape == (2, 2, 32, 16) and obs["position"].shape == (2, 3)
        for _ in range(3):
            obs, r, term, trunc, info = envs.step(np.array([0, 1]))
        assert r.shape == (2,) and info["total_points"].shape == (2,)
        assert np.all(info["total_points"] > 0)
        assert not np.array_equal(obs["matrices"][0], obs["matrices"][1])
    finally:
        envs.close()


def test_planar_actions_move_in_the_plane():
    env = make("mdp.planar=true")
    env.reset(seed=0)
    for a, axis, sign in [(2, 0, -1), (1, 1, +1)]:                 # -N, +E in the planar order
        before = env.vehicle.position_ned
        *_, term, _, _ = env.step(a)
        if term:
            break
        moved = env.vehicle.position_ned - before
        assert moved[axis] == pytest.approx(sign * env.cfg.mdp.c_step_m, abs=env.cfg.vehicle.arrive_tolerance_m)
        assert abs(moved[2]) < 1e-9
