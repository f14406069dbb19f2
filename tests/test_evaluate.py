"""Evaluation: interval statistics, the frontier explorer's plan, episode metrics against the env, the CLI."""
import json
import math

import numpy as np
import pytest

from mission.config import Config
from mission.decision.runtimes import RandomWalkPolicy
from policy.baselines import FrontierPolicy, make_policy
from policy.evaluate import eval_seeds, markdown_table, mean_ci95, run_episode, summarize


def test_mean_ci95_matches_the_t_interval_by_hand():
    x = [1.0, 2.0, 4.0, 7.0]
    m, lo, hi = mean_ci95(x)
    s = math.sqrt(sum((v - 3.5) ** 2 for v in x) / 3)
    half = 3.182446305284263 * s / 2            # t_{0.975, 3} · s / sqrt(4)
    assert (m, lo, hi) == pytest.approx((3.5, 3.5 - half, 3.5 + half))
    assert mean_ci95([5.0]) == (5.0, 5.0, 5.0)


def test_eval_seeds_are_held_out_from_training():
    cfg = Config()
    seeds = eval_seeds(cfg, 5)
    assert seeds == list(range(cfg.train.eval_seed_start, cfg.train.eval_seed_start + 5))


def _lattice(policy, known_cells, blocked_cells):
    size = 2 * policy.radius + 1
    known, blocked = np.zeros((size, size), bool), np.zeros((size, size), bool)
    r = policy.radius
    for i, j in known_cells:
        known[r + i, r + j] = True
    for i, j in blocked_cells:
        blocked[r + i, r + j] = True
    return known, blocked


def test_frontier_heads_for_the_nearest_boundary_around_obstacles():
    pol = FrontierPolicy(Config(), radius_nodes=6)
    # known: a 7x7 square around the vehicle, except that east it reaches only 1 node: frontier east at j=1
    known_cells = [(i, j) for i in range(-3, 4) for j in range(-3, 2)]
    known, blocked = _lattice(pol, known_cells, [])
    assert pol.plan(known, blocked) == "+E"
    # a wall east of the vehicle: the nearest frontier is still east, reached around the wall via N or S
    known, blocked = _lattice(pol, known_cells, [(0, 1)])
    assert pol.plan(known, blocked) in ("+N", "-N")
    # walled in on all four sides: no frontier is reachable → None
    assert pol.plan(*_lattice(pol, known_cells, [(0, 1), (1, 0), (0, -1), (-1, 0)])) is None


def test_frontier_lattice_from_points():
    pol = FrontierPolicy(Config(), radius_nodes=3)
    pos = np.array([0.0, 0.0, -20.0])
    pts = np.array([[0.0, 5.0, 0.0],       # ground one node east: known, free
                    [-5.0, 0.0, -25.0]])   # a roof above flight level one node south: known, blocked
    known, blocked = pol.lattice(pts, pos, 5.0)
    assert known[3, 4] and not blocked[3, 4]
    assert known[2, 3] and blocked[2, 3]
    assert known.sum() == 2 and blocked.sum() == 1


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, tiny_config):
    tmp = tmp_path_factory.mktemp("evaluate")
    return tmp, tiny_config(tmp)


def test_run_episode_metrics_match_stepping_the_env_by_hand(tiny):
    from sim.env import LidarMappingEnv
    _, cfg = tiny
    env = LidarMappingEnv(cfg)
    stats = run_episode(env, RandomWalkPolicy(7, seed=3), seed=cfg.train.eval_seed_start, keep_cloud=True)
    ref = RandomWalkPolicy(7, seed=3)
    ref.reset(cfg.train.eval_seed_start)
    obs, info = env.reset(seed=cfg.train.eval_seed_start)
    total, new, path, done = 0.0, 0, [info["position_ned"]], False
    while not done:
        obs, r, term, trunc, info = env.step(ref.act(obs))
        total, new, done = total + r, new + info["new_points"], term or trunc
        path.append(info["position_ned"])
    length = sum(float(np.linalg.norm(b - a)) for a, b in zip(path, path[1:]))
    assert stats.reward == pytest.approx(total) and stats.new_points == new
    assert stats.path_length_m == pytest.approx(length) and stats.steps == len(path) - 1
    assert stats.collision == int(info["collision"]) and stats.coverage == info["coverage"]
    assert len(stats.points_ned) == info["total_points"]
    env.close()


def test_evaluate_cli_writes_table_json_and_figures(tiny, tmp_path, capsys):
    import matplotlib.image
    from policy.cli_train import main as train_main
    from policy.cli_evaluate import main
    tmp, cfg = tiny
    cfg_path = tmp_path / "c.yaml"
    cfg.train.total_steps = 40
    cfg.dump(cfg_path)
    assert train_main(["--config", str(cfg_path), "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    out = tmp_path / "eval"
    assert main(["--config", str(cfg_path), "--run", f"tiny={tmp_path / 'run'}", "--episodes", "1",
                 "--scaling-runs", str(tmp_path / "run"), str(tmp_path / "run"), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["policies"]) == {"random", "greedy", "frontier", "nbv", "tiny"}
    bars = capsys.readouterr().err                    # a progress bar per policy, finished, with its coverage so far
    for p in summary["policies"]:
        m = summary["policies"][p]
        assert f"{p}: 100%" in bars and f"coverage={m['coverage']['mean']:.3f}" in bars
        assert f"coverage_3T={m['coverage_3t']['mean']:.3f}" in bars
    assert summary["horizon_steps"] == 3 * summary["mission_steps"] == 3 * cfg.mdp.max_steps
    assert summary["seeds"] == [cfg.train.eval_seed_start]
    table = (out / "table.md").read_text()
    assert all(f"| {p} |" in table for p in summary["policies"])
    for fig in ("fig8_learning", "fig9_immediate_reward", "fig4_5_early_vs_trained", "fig6_7_unscaled_vs_scaled",
                "coverage_vs_step", "paths_vs_greedy"):
        img = matplotlib.image.imread(out / f"{fig}.png")
        assert img.ndim == 3 and img.shape[0] > 100
    # a policy trained for another observation is refused with exit status 2
    other = tmp_path / "other.yaml"
    other.write_text(f"base: {cfg_path}\nperception: {{n_rows: 16}}\n")
    assert main(["--config", str(other), "--run", str(tmp_path / "run"), "--episodes", "1",
                 "--out", str(tmp_path / "e2")]) == 2


def test_table_reports_ratio_to_random():
    from policy.evaluate import EpisodeStats
    def mk(name, r):
        return [EpisodeStats(name, s, r + s, 10, 0.1, 0, 5.0, 3) for s in range(3)]
    t = markdown_table(summarize({"random": mk("random", 1.0), "dqn": mk("dqn", 5.0)}))
    assert "| dqn | 6.00" in t and "3.00×" in t
    assert "coverage at 3T" in t and t.count("coverage at") == 2
    once = markdown_table(summarize({"random": mk("random", 1.0)}), long=1)      # flown to T only: no second column
    assert "coverage at T" in once and "coverage at 1T" not in once and once.count("coverage at") == 1


def test_make_policy_names():
    cfg = Config()
    assert make_policy("frontier", cfg).name == "frontier"
    assert make_policy("random", cfg).name == "random" and make_policy("greedy", cfg).name == "greedy"
    from mission.decision.runtimes import PolicyLoadError
    with pytest.raises(PolicyLoadError):
        make_policy("/nonexistent/policy.pt", cfg)


def test_mavlink_flights_of_a_training_run_fly_its_policy_exported(tiny, tmp_path):
    """``evaluate --mavlink --run DIR``: the controller flies exported networks only, so DIR/policy.pt is
    exported (ONNX + TorchScript + spec) before any episode, and ``fly``'s loader takes the result."""
    from mission.decision.runtimes import load_policy
    from policy.cli_evaluate import _flyable
    from policy.files import save_policy
    from policy.networks import make_network, spec_from_config
    _, cfg = tiny
    (tmp_path / "run").mkdir()
    save_policy(tmp_path / "run" / "policy", make_network(spec_from_config(cfg)), cfg)
    pt = tmp_path / "run" / "policy.pt"
    assert _flyable("greedy", tmp_path / "x") == "greedy"                       # baselines fly by name
    flown = _flyable(str(pt), tmp_path / "policies" / "run")
    assert flown.endswith("run.json") and (tmp_path / "policies" / "run.onnx").is_file()
    assert load_policy(flown, cfg).act({"matrices": np.zeros((2, cfg.perception.n_rows, cfg.perception.m_cols),
                                                                np.float32), "position": np.zeros(3, np.float32)}) in range(7)


def test_the_tables_header_says_what_each_kind_of_row_was_flown_on():
    """A MAVLink-only table names its flights, not 20 in-process episodes; a flight shorter than K·T says
    that its "coverage at KT" column is the coverage at its last step."""
    from policy.cli_evaluate import _table_header
    seeds = list(range(1000000, 1000020))
    both = _table_header(seeds, 100, 3, True, (3, 300))
    assert both.startswith("In process: held-out scene seeds 1000000..1000019 (20 per policy), T = 100, episodes "
                           "flown on to 3T = 300. MAVLink")
    assert "seeds 1000000..1000002 (3 per policy), 300 steps per flight, T = 100." in both and "after" not in both
    short = _table_header(seeds, 100, 3, False, (3, 100))
    assert short.startswith("MAVLink") and "In process" not in short
    assert "100 steps per flight, T = 100; their coverage at 3T is the coverage after 100 steps." in short
    assert _table_header(seeds, 100, 1, True, None).endswith("flown on to 1T = 100. Reward = Eq. 6-8; mean [95% interval].")
