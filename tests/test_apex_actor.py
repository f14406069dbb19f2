"""The Ape-X actor in-process: the ε ladder over all envs, and an actor that steps several envs in turn."""
import numpy as np
import pytest
import torch

from policy.apex.actor import Actor, actor_rungs, epsilon_ladder


def test_the_ladder_spans_every_env_and_is_dealt_round_robin():
    """2 actors × 4 envs: the 8-rung ladder 0.4^(1 + 7i/7) = 0.4^(1+i), actor 0 the even rungs, actor 1 the odd."""
    rungs = actor_rungs(2, 4, 0.4, 7.0)
    ladder = [0.4 ** (1 + i) for i in range(8)]
    assert rungs[0] == pytest.approx(ladder[0::2]) and rungs[1] == pytest.approx(ladder[1::2])
    assert actor_rungs(3, 1) == [[e] for e in epsilon_ladder(3)]          # one env per actor: Ape-X's own ladder
    with pytest.raises(ValueError, match="envs_per_actor=0"):
        actor_rungs(2, 0)


def test_an_actor_of_two_envs_steps_both_each_with_its_own_epsilon(tmp_path, tiny_config):
    """ε 1 and ε 0 in one actor: every step taken counted once, both envs' episodes end with their own ε, and
    the ε = 0 env's moves are the network's argmax (one batched forward pass serves it)."""
    cfg = tiny_config(tmp_path, "train.n_step=2", "apex.scene_pool_size=1")
    T = cfg.mdp.max_steps
    actor = Actor(cfg.to_dict(), 3, [1.0, 0.0], [7, 8])
    try:
        exp = actor.collect(2 * T)
        assert exp.steps == 2 * T and exp.actor == 3
        assert sorted((ep["env"], ep["epsilon"]) for ep in exp.episodes) == [(0, 1.0), (1, 0.0)]
        assert all(ep["length"] == T for ep in exp.episodes)                # no collision in T steps of the tiny room
        assert len(exp.transitions) == 2 * T                               # every step's n-step transition, per env
        with torch.no_grad():
            q = actor.net(torch.from_numpy(exp.transitions.matrices.astype(np.float32)),
                          torch.from_numpy(exp.transitions.position))
        greedy = q.argmax(dim=1).numpy() == exp.transitions.action
        assert greedy.sum() >= T                                           # the ε = 0 env's T moves at least
        assert exp.priority.shape == (2 * T,) and np.isfinite(exp.priority).all()
        for _ in range(3):                                                 # odd batches: the envs still take turns
            actor.collect(3)
        assert [ep["length"] for ep in actor.episodes] == [5, 4]                # 9 steps since: 5 to env 0, 4 to env 1
    finally:
        actor.close()


def test_the_demonstrator_flies_the_ladders_first_rungs():
    """2 actors × 4 envs, 3 demonstrated envs: rungs 0, 1, 2 = actor 0's envs 0 and 1, actor 1's env 0."""
    from policy.apex.actor import demonstrated
    assert demonstrated(0, 4, 2, 3) == [True, True, False, False]
    assert demonstrated(1, 4, 2, 3) == [True, False, False, False]
    assert demonstrated(0, 4, 2, 0) == [False] * 4
    assert demonstrated(1, 2, 2, 8) == [True, True]


def test_a_demonstrated_env_flies_the_planner_and_its_flight_enters_the_batch(tmp_path, tiny_config):
    """``apex.demonstrator=nbv``: the actor's env 0 is flown by next-best-view, exactly as NBV flies the same
    seed alone (same return, same new points), and its transitions are in the batch beside the network's."""
    from policy.baselines import make_policy
    from policy.evaluate import run_episode
    from sim.env import LidarMappingEnv
    cfg = tiny_config(tmp_path, "apex.scene_pool_size=0", "apex.workers=1", "apex.demonstrator=nbv",
                      "apex.demonstrator_envs=1")
    T = cfg.mdp.max_steps
    actor = Actor(cfg.to_dict(), 0, [0.0, 0.0], [5, 6])
    try:
        exp = actor.collect(2 * T)
    finally:
        actor.close()
    assert sorted((ep["env"], ep["policy"]) for ep in exp.episodes) == [(0, "nbv"), (1, "network")]
    assert len(exp.transitions) == 2 * T and np.isfinite(exp.priority).all()
    demo = next(ep for ep in exp.episodes if ep["policy"] == "nbv")
    env = LidarMappingEnv(cfg)
    try:
        alone = run_episode(env, make_policy("nbv", cfg), demo["seed"])
    finally:
        env.close()
    assert demo["length"] == alone.steps == T
    assert demo["return"] == pytest.approx(alone.reward, rel=1e-6) and demo["new_points"] == alone.new_points > 0
