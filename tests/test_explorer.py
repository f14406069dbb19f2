"""The explorer preset: its grids (incremental = recomputed), the env and controller observation, the
novelty reward, the network's export and runtime loading, the next-best-view planner, the evaluation's
T/3T and stuck-step figures, and one evaluation episode flown over MAVLink."""
import numpy as np
import pytest

from mission.config import Config, load_config
from mission.perception import Observer, PointMap, observe, step_reward
from mission.perception.explorer import HEIGHT_FLOOR, ExplorerState, grid_shape


def _cfg(**explorer):
    cfg = Config()
    for k, v in explorer.items():
        setattr(cfg.explorer, k, v)
    return cfg


def test_grids_put_points_and_path_in_their_cells():
    cfg = _cfg(enabled=True, grid_cells=5, cell_m=5.0, coarse_factor=3)
    origin = np.array([100.0, -50.0, -20.0])
    st = ExplorerState(cfg.explorer, origin)
    # a roof 2 fine cells north of the vehicle (25 m up, i.e. 5 m above it), ground one cell east
    roof = origin + np.array([[10.0, 0.2, -5.0], [10.4, 1.3, -5.0]])
    ground = origin + np.array([[0.3, 5.2, 20.0]])
    assert st.add_points(np.vstack([roof, ground])) == 3              # three distinct 1 m voxels, all new
    assert st.add_points(roof + 0.01) == 0                            # the same voxels again: nothing new
    st.add_position(origin)
    st.add_position(origin + [0.2, -0.1, 0.0])                        # the same cell again
    g = st.grids(origin)
    assert g.shape == grid_shape(cfg.explorer) == (6, 5, 5)
    c = 2                                                             # the vehicle's cell
    assert g[0, c + 2, c] == pytest.approx(2 / 25) and g[0, c, c + 1] == pytest.approx(1 / 25)
    assert g[0].sum() == pytest.approx(3 / 25)
    assert g[1, c + 2, c] == pytest.approx(0.5)                       # (25 - 20) / height_scale 10
    assert g[1, c, c + 1] == pytest.approx(HEIGHT_FLOOR)              # ground 20 m below: clipped
    assert g[1, c, c] == HEIGHT_FLOOR                                 # no point in the vehicle's cell
    assert g[2, c, c] == pytest.approx(2 / 3) and g[2].sum() == pytest.approx(2 / 3)
    # coarse scale: 3x3 fine cells each; the roof's cell (north +2) lies in the coarse cell north +1
    assert g[3, c + 1, c] == pytest.approx(2 / (25 * 9)) and g[5, c, c] == pytest.approx(2 / 3)


def test_grids_updated_step_by_step_equal_the_recomputation_from_map_and_path():
    cfg = _cfg(enabled=True)
    rng = np.random.default_rng(4)
    origin = np.array([3.0, 4.0, -20.0])
    pts = rng.uniform(-150, 150, (6000, 3)) * [1, 1, 0.1] - [0, 0, 5]
    path = origin + np.cumsum(rng.integers(-1, 2, (12, 3)) * 5.0, axis=0)
    st = ExplorerState(cfg.explorer, origin)
    for chunk, p in zip(np.array_split(pts, len(path)), path):
        st.add_points(chunk)
        st.add_position(p)
    ref = ExplorerState.from_history(cfg.explorer, origin, pts, path)
    for p in (path[-1], origin, origin + [600.0, 0.0, 0.0]):          # the last far outside the tracked area
        assert np.array_equal(st.grids(p), ref.grids(p))
    assert st.voxels == ref.voxels


def test_observer_is_the_paper_observation_and_reward_when_the_explorer_is_off():
    cfg = Config()
    rng = np.random.default_rng(1)
    m = PointMap(cfg.perception.delta_ob_m)
    origin, pos = np.array([0.0, 0.0, -20.0]), np.array([5.0, 0.0, -20.0])
    first, scan = rng.uniform(-30, 30, (500, 3)), rng.uniform(-30, 30, (500, 3))
    ob = Observer(cfg, origin)
    ob.first_scan(first[m.insert(first)], origin)
    kept = scan[m.insert(scan)]
    assert ob.explorer is None
    assert ob.step(kept, pos, False) == step_reward(kept, origin, False, cfg.reward)
    obs = ob.observe(m, pos)
    p = cfg.perception
    d, c = observe(m, pos, p.n_rows, p.m_cols, p.c_range_m, p.delta_ob_m)
    assert set(obs) == {"matrices", "position"}
    assert np.array_equal(obs["matrices"], np.stack([d, c])) and np.array_equal(obs["position"], [5, 0, 0])
    # explorer on: the same matrices and position, the grids, and β per new voxel on top of Eq. 6-8
    cfg2 = _cfg(enabled=True, novelty_reward=0.01)
    m2 = PointMap(cfg.perception.delta_ob_m)
    ob2 = Observer(cfg2, origin)
    ob2.first_scan(first[m2.insert(first)], origin)
    assert np.array_equal(scan[m2.insert(scan)], kept)
    r2 = ob2.step(kept, pos, False)
    assert r2 == pytest.approx(step_reward(kept, origin, False, cfg.reward) + 0.01 * ob2.new_voxels)
    assert ob2.new_voxels > 0
    obs2 = ob2.observe(m2, pos)
    assert np.array_equal(obs2["matrices"], obs["matrices"]) and obs2["grids"].shape == grid_shape(cfg2.explorer)


@pytest.fixture(scope="module")
def tiny_explorer(tmp_path_factory):
    from tests.conftest import make_tiny_config
    tmp = tmp_path_factory.mktemp("explorer")
    return tmp, make_tiny_config(tmp, "explorer.enabled=true", "explorer.novelty_reward=0.001",
                                 "explorer.grid_cells=7", "explorer.coarse_factor=3")


def test_env_observation_space_and_reward_with_the_explorer(tiny_explorer):
    from sim.env import LidarMappingEnv
    _, cfg = tiny_explorer
    env = LidarMappingEnv(cfg)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs) and obs["grids"].shape == (6, 7, 7)
    obs, r, term, trunc, info = env.step(1)
    assert env.observation_space.contains(obs)
    base = env.unwrapped
    kept = base.point_map.points[-info["new_points"]:] if info["new_points"] else np.zeros((0, 3))
    eq68 = step_reward(kept, base.origin_ned, info["collision"], cfg.reward)
    assert r == pytest.approx(eq68 + 0.001 * info["new_voxels"])
    env.close()


def test_explorer_network_trains_exports_and_loads_in_both_runtimes(tiny_explorer, tmp_path):
    pytest.importorskip("onnxruntime")
    from mission.decision.runtimes import PolicyLoadError, load_policy
    from policy.dqn import train
    from policy.files import DQNPolicy, export_policy
    from sim.env import LidarMappingEnv
    tmp, cfg = tiny_explorer
    cfg.train.total_steps = 40
    cfg.dump(tmp_path / "config.yaml")
    train(cfg, tmp_path, progress=False)
    files = export_policy(tmp_path / "policy.pt", tmp_path / "exported")
    assert files["onnx"].stat().st_size + files["torchscript"].stat().st_size < 2 * 2 ** 20
    env = LidarMappingEnv(cfg)
    obs, _ = env.reset(seed=5)
    q = [load_policy(str(files[k]), cfg).q_values(obs) for k in ("onnx", "torchscript")]
    q.append(DQNPolicy.load(tmp_path / "policy.pt", cfg).q_values(obs))
    assert q[0].shape == (7,) and np.allclose(q[0], q[1], atol=1e-4) and np.allclose(q[1], q[2], atol=1e-4)
    off = load_config(tmp_path / "config.yaml", ["explorer.enabled=false"])
    with pytest.raises(PolicyLoadError, match="explorer grids"):
        load_policy(str(files["onnx"]), off)
    other = load_config(tmp_path / "config.yaml", ["explorer.cell_m=10.0"])
    with pytest.raises(PolicyLoadError, match="explorer.cell_m"):
        load_policy(str(files["torchscript"]), other)
    env.close()


def test_nbv_flies_toward_unseen_space_without_collisions(tiny_explorer):
    from mission.decision.runtimes import load_policy
    from policy.evaluate import run_episode
    from sim.env import LidarMappingEnv
    _, cfg = tiny_explorer
    nbv = load_policy("nbv", cfg)
    env = LidarMappingEnv(cfg)
    e = run_episode(env, nbv, seed=cfg.train.eval_seed_start)
    assert e.collision == 0 and e.steps == cfg.mdp.max_steps and nbv.last_gain >= 0
    env.close()


def test_nbv_prefers_the_side_it_has_not_seen():
    from mission.decision.interface import DecisionContext
    from mission.decision.nbv import NextBestViewPolicy
    cfg = Config()
    nbv = NextBestViewPolicy(cfg, k=1)
    m = PointMap(cfg.perception.delta_ob_m)
    # the ground mapped west of the vehicle; east only a strip 80 m out (the area extends there, unseen)
    g = np.stack(np.meshgrid(np.arange(-80, 81, 1.0), np.arange(-80, 81, 1.0), indexing="ij"), -1).reshape(-1, 2)
    g = g[(g[:, 1] <= 0) | (np.abs(g[:, 1] - 80) < 0.5)]
    m.insert(np.column_stack([g, np.zeros(len(g))]))
    pos = np.array([0.0, 0.0, -10.0])                                  # 10 m up; the mission began 20 m up
    ctx = DecisionContext(m, pos, np.array([0.0, 0.0, -20.0]), cfg.mdp.c_step_m, False, 0)
    assert nbv.names[nbv.act({}, ctx)] == "+E" and nbv.last_gain > 0
    nodes, paths = nbv.candidates(np.zeros((0, 3)), pos, ctx.origin_ned, cfg.mdp.c_step_m)
    gain = {nbv.names[f]: len(s) for (f, _), s in zip(paths, nbv.grid.gain_sets(nodes)[1:])}
    assert gain["+E"] > gain["-E"] and gain["+E"] == max(gain.values())


def test_run_episode_t_figures_equal_a_t_step_episode_and_stuck_steps_are_counted(tiny_explorer):
    from policy.evaluate import run_episode, with_overrides
    from mission.decision.runtimes import RandomWalkPolicy
    from sim.env import LidarMappingEnv
    _, cfg = tiny_explorer
    t = cfg.mdp.max_steps
    short = LidarMappingEnv(cfg)
    long = LidarMappingEnv(with_overrides(cfg, [f"mdp.max_steps={3 * t}"]))
    hold = type("Hold", (), {"name": "hold", "reset": lambda self, seed=None: None, "act": lambda self, o, c=None: 6})()
    for pol in (RandomWalkPolicy(7, seed=2), hold):
        a = run_episode(short, pol, seed=7)
        b = run_episode(long, pol, seed=7, mission_steps=t)
        for k in ("reward", "new_points", "coverage", "collision", "path_length_m", "steps", "stuck_steps"):
            assert getattr(a, k) == pytest.approx(getattr(b, k)), k
        assert b.coverage_3t >= b.coverage and len(b.coverage_curve) == 3 * t + 1
    # holding still adds no point after the first scan: every step is stuck while surface is left in reach
    assert a.stuck_steps == t and a.stuck_fraction == 1.0 and a.path_length_m == 0.0
    short.close()
    long.close()


def test_an_evaluation_episode_flown_over_mavlink_is_scored_from_its_run_folder(tiny_explorer, sim_instance, tmp_path):
    from policy.evaluate import with_overrides
    from policy.evaluate_mavlink import fly_episodes
    from sim.env import LidarMappingEnv
    _, cfg = tiny_explorer
    sets = ["explorer.novelty_reward=0.0", "lidar.model=vlp16", "lidar.elevations_deg=[]",
            "lidar.azimuth_resolution_deg=0.8"]                       # the simulator streams VLP-16 packets
    cfg = with_overrides(cfg, sets + (["autopilot.gps_ready_s=0.5"] if hasattr(cfg.autopilot, "gps_ready_s") else []))
    env = LidarMappingEnv(cfg)
    (e,) = fly_episodes("greedy", cfg, env, [cfg.train.eval_seed_start], "greedy", steps=3, mission_steps=3,
                        instance=sim_instance, folder=tmp_path, speedup="2")
    assert e.mode == "mavlink" and e.steps == 3 and e.collision == 0
    assert 0 < e.coverage_curve[0] <= e.coverage <= 1 and len(e.coverage_curve) == 4
    assert e.reward > 0 and e.path_length_m > 0
    env.close()
    # evaluate's table links each flight's report (written by the controller when the flight ended)
    from policy.evaluate_mavlink import report_links
    (link,) = report_links(tmp_path, tmp_path)
    assert link.startswith("- [greedy-") and link.endswith("/report.html)"), link
    assert "<html" in (tmp_path / link.split("](")[1][:-1]).read_text().lower()
