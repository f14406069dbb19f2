"""View gain (mission/perception/viewgain.py): the gain sets against a ray-by-ray reference, what a scan
observes, the explorer's view-gain channels (env = a replay of its steps through a fresh Observer, as the
controller builds them), and the warm start that adds those channels to a saved policy."""
import math

import numpy as np
import pytest

from mission.config import Config
from mission.perception import Observer
from mission.perception.explorer import grid_shape
from mission.perception.viewgain import GAIN_FULL, ViewGainMap, view_gain_grids


def _small_map(seed: int = 0) -> tuple[ViewGainMap, np.ndarray]:
    """A 2 m grid 40 m around o, 20 m high, 3 beams x 8 azimuths to 30 m; a ground patch and a wall of points."""
    rng = np.random.default_rng(seed)
    vg = ViewGainMap(np.radians([-15.0, -5.0, 5.0]), 30.0, np.zeros(3), altitude_m=10.0, azimuths=8,
                     extent_m=40.0, height_m=20.0)
    ground = np.column_stack([rng.uniform(-30, 10, 400), rng.uniform(-30, 30, 400), np.full(400, 10.0)])
    wall = np.column_stack([np.full(200, 14.0), rng.uniform(-10, 10, 200), rng.uniform(2.0, 10.0, 200)])
    pts = np.concatenate([ground, wall])
    vg.add_points(pts)
    return vg, pts


def _reference_rays(vg: ViewGainMap, node: np.ndarray) -> list[tuple[int, int, int]]:
    """The voxels each ray from ``node`` (3,) reaches, one ray and one sample at a time, in the module's float32
    arithmetic: the first occupied voxel, the ground (up < 0) or the grid's edge stops a ray (an occupied
    voxel or a sample in the grid counts as reached, one below the ground or outside does not)."""
    v0 = [(node[0] - vg.origin_ned[0]) / vg.cell_m + 0.5 + vg.half,
          (node[1] - vg.origin_ned[1]) / vg.cell_m + 0.5 + vg.half,
          (vg.ground_down - node[2]) / vg.cell_m]
    out = []
    for d in vg.dirs_ned:
        dv = (d[0] / vg.cell_m, d[1] / vg.cell_m, -d[2] / vg.cell_m)
        for t in vg.t:
            v = [np.float32(v0[c]) + np.float32(dv[c] * t) for c in range(3)]
            ijk = tuple(int(math.floor(x)) for x in v)
            inside = all(0 <= ijk[c] < vg.shape[c] for c in range(3))
            if not inside or v[2] < 0.0:
                break
            out.append(ijk)
            if vg.occupied[ijk]:
                break
    return out


def _reference_gain(vg: ViewGainMap, node: np.ndarray, points: np.ndarray) -> set[tuple[int, int, int]]:
    top = np.floor((vg.ground_down - points[:, 2].min()) / vg.cell_m)
    lo = vg.voxels(points.min(0)[None])[0]
    hi = vg.voxels(points.max(0)[None])[0]
    return {ijk for ijk in _reference_rays(vg, node)
            if not vg.occupied[ijk] and not vg.observed[ijk]
            and lo[0] <= ijk[0] <= hi[0] and lo[1] <= ijk[1] <= hi[1] and ijk[2] <= top}


def test_gain_sets_and_scans_equal_a_ray_by_ray_reference():
    vg, pts = _small_map()
    vg.mark_observed(np.array([-10.0, -10.0, 0.0]))
    assert vg.observed.sum() == len(set(_reference_rays(vg, np.array([-10.0, -10.0, 0.0])))) > 0
    nodes = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 5.0, -5.0], [-20.0, 15.0, 3.0], [10.0, 0.0, 4.0]])
    sets = vg.gain_sets(nodes)
    for node, got in zip(nodes, sets):
        want = {int(np.ravel_multi_index(ijk, vg.shape)) for ijk in _reference_gain(vg, node, pts)}
        assert set(got.tolist()) == want
    assert sum(len(s) for s in sets) > 0


def test_a_scan_gains_nothing_where_the_last_one_was_taken_and_most_toward_unseen_space():
    vg, _ = _small_map(1)
    here = np.array([-10.0, 0.0, 0.0])
    vg.mark_observed(here)
    east, west = here + [0.0, 5.0, 0.0], here + [0.0, -5.0, 0.0]
    assert len(vg.gain_sets(here[None])[0]) == 0
    vg.mark_observed(west)                                     # the west was scanned from further west, too
    g_east, g_west = (len(s) for s in vg.gain_sets(np.array([east, west])))
    assert g_west == 0 and g_east > 0


def _explorer_cfg(*overrides: str) -> Config:
    from mission.config import load_config
    return load_config("configs/explorer.yaml", ["explorer.view_gain=true", "mdp.max_steps=12", *overrides])


def test_view_gain_channels_in_the_env_equal_a_replay_of_its_steps_and_the_gains_of_the_moves():
    from sim.env import LidarMappingEnv
    cfg = _explorer_cfg()
    env = LidarMappingEnv(cfg)
    obs, _ = env.reset(seed=7)
    base = env.unwrapped
    assert obs["grids"].shape == grid_shape(cfg.explorer) == (9, 15, 15) and env.observation_space.contains(obs)
    replay = Observer(cfg, base.origin_ned)
    replay.first_scan(base.point_map.points, base.vehicle.position_ned)
    for _ in range(8):
        obs, _, term, trunc, info = env.step(int(np.flatnonzero(obs["allowed"])[-1]))
        kept = base.point_map.points[len(base.point_map) - info["new_points"]:]
        replay.step(kept, base.vehicle.position_ned, info["collision"])
        again = replay.observe(base.point_map, base.vehicle.position_ned)
        assert all(np.array_equal(again[k], obs[k]) for k in obs)
    pos, c, m = base.vehicle.position_ned, 7, cfg.mdp
    gains = obs["grids"][6:]
    moves = {(0, c + 1, c): [m.c_step_m, 0, 0], (0, c, c + 1): [0, m.c_step_m, 0], (0, c - 1, c): [-m.c_step_m, 0, 0],
             (0, c, c - 1): [0, -m.c_step_m, 0], (1, c, c): [0, 0, -m.c_step_m], (2, c, c): [0, 0, m.c_step_m]}
    for (ch, i, j), d in moves.items():
        n = len(replay.view_gain.gain_sets((pos + d)[None])[0])
        assert gains[ch, i, j] == np.float32(min(math.log1p(n) / math.log1p(GAIN_FULL), 1.0))
    rest = gains.copy()
    for ch, i, j in moves:
        rest[ch, i, j] = 0
    assert not rest.any() and gains.max() > 0
    top = view_gain_grids(replay.view_gain, np.array([0, 0, -m.max_altitude_m]), 15, m.c_step_m, False,
                          m.min_altitude_m, m.max_altitude_m)
    assert top[1, c, c] == 0                                   # no climb past the ceiling
    env.close()


def test_warm_start_adds_the_view_gain_channels_through_zero_weights(tmp_path):
    import torch
    from policy.dqn import Learner, train
    from policy.files import PolicyFileError, load_q_network
    from policy.networks import obs_to_tensors
    from sim.env import LidarMappingEnv
    from tests.conftest import make_tiny_config
    cfg = make_tiny_config(tmp_path, "explorer.enabled=true", "explorer.shield=true", "explorer.grid_cells=7",
                           "explorer.coarse_factor=3")
    cfg.train.total_steps = 40
    (tmp_path / "six").mkdir()
    train(cfg, tmp_path / "six", progress=False)
    saved, _ = load_q_network(tmp_path / "six" / "policy.pt")
    wide = make_tiny_config(tmp_path, "explorer.enabled=true", "explorer.shield=true", "explorer.grid_cells=7",
                            "explorer.coarse_factor=3", "explorer.view_gain=true",
                            f"train.init_policy={tmp_path / 'six' / 'policy.pt'}")
    learner = Learner(wide)
    env = LidarMappingEnv(wide)
    obs, _ = env.reset(seed=4)
    obs, *_ = env.step(int(np.flatnonzero(obs["allowed"])[0]))
    x = obs_to_tensors(obs)
    assert x[2].shape[1] == 9 and x[2][:, 6:].abs().sum() > 0
    with torch.no_grad():
        assert torch.equal(learner.q_net(*x), saved(x[0], x[1], x[2][:, :6]))
    other = make_tiny_config(tmp_path, "explorer.enabled=true", "explorer.shield=true", "explorer.grid_cells=7",
                             "explorer.coarse_factor=3", "explorer.view_gain=true", "explorer.cell_m=10.0",
                             f"train.init_policy={tmp_path / 'six' / 'policy.pt'}")
    with pytest.raises(PolicyFileError, match="explorer.cell_m"):
        Learner(other)
    smaller = make_tiny_config(tmp_path, "explorer.enabled=true", "explorer.shield=true", "explorer.grid_cells=5",
                               "explorer.coarse_factor=3", "explorer.view_gain=true",
                               f"train.init_policy={tmp_path / 'six' / 'policy.pt'}")
    with pytest.raises(PolicyFileError, match="explorer.grid_cells"):      # the setting named, not the network
        Learner(smaller)
    from mission.config import load_config
    from mission.decision.runtimes import observation_for
    from policy.files import save_policy
    (tmp_path / "nine").mkdir()
    stem = save_policy(tmp_path / "nine" / "policy", learner.q_net, wide)
    flown, note = observation_for(str(stem), load_config(None))        # as `aerolidar fly --policy` finds it
    assert flown.explorer.view_gain and flown.explorer.shield and "explorer.view_gain" in note
    assert grid_shape(flown.explorer) == (9, 7, 7)
    env.close()


def test_a_policy_without_the_view_gain_channels_is_refused_by_a_config_with_them(tmp_path):
    from mission.decision.runtimes import PolicyLoadError, load_policy
    with pytest.raises(PolicyLoadError, match="view_gain"):
        load_policy("policy/pretrained/default.onnx", _explorer_cfg())


def test_bench_explorer_takes_config_overrides_to_the_policy_check():
    import json
    import subprocess
    import sys
    run = [sys.executable, "-m", "aerolidar", "bench", "explorer", "--steps", "2"]   # a child: it pins one core
    ok = subprocess.run(run + ["--json"], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0 and json.loads(ok.stdout)["steps"] >= 1, ok.stderr[-2000:]
    refused = subprocess.run(run + ["--set", "explorer.view_gain=true"], capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "explorer.view_gain adds 3 channels" in refused.stderr, refused.stderr[-2000:]
    assert "Traceback" not in refused.stderr
