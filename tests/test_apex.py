"""Ape-X on a real Ray: a local run learns, a 2-node cluster places actors on both nodes and survives an
actor's kill -9, and a run whose driver is killed -9 resumes from its checkpoint.

Ray start-up is slow on a small machine, so the cluster tests share one 2-node cluster
(``ray.cluster_utils.Cluster``: two raylets on this machine, one CPU each) for the module.
"""
import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.slow          # real Ray clusters: tens of seconds each on a small machine

from mission.config import load_config  # noqa: E402
from policy.checkpoint import load_checkpoint  # noqa: E402
from policy.networks import QNetwork, spec_from_config  # noqa: E402

APEX = ("train.double_dqn=true", "train.dueling=true", "train.n_step=3", "train.prioritized=true",
        "train.train_every_episodes=0", "train.target_update_every_steps=25", "train.learning_starts=40",
        "apex.batch_steps=20", "apex.scene_pool_size=2", "apex.publish_every_grad_steps=10")


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def _run_folder(tmp_path, tiny_config, *overrides):
    run = tmp_path / "run"
    run.mkdir()
    cfg = tiny_config(tmp_path, *APEX, *overrides)
    cfg.dump(run / "config.yaml")
    return cfg, run


def _wait_for(predicate, timeout_s, what):
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.2)


def _driver(run) -> subprocess.Popen:
    """`aerolidar train` of the run folder's config, as its own process (the driver of the Ape-X run)."""
    return subprocess.Popen([sys.executable, "-m", "aerolidar", "train", "--config", str(run / "config.yaml"),
                             "--out", str(run), "--no-progress"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _wait_for_driver(driver: subprocess.Popen, predicate, what: str, timeout_s: float = 90) -> None:
    """Wait until ``predicate()``; fail at once, with its stderr, if the driver ends first."""
    def check():
        if driver.poll() is not None:
            raise AssertionError(f"the driver ended early: {driver.stderr.read()[-2000:]}")
        return predicate()
    _wait_for(check, timeout_s, what)


def _greedy_returns(cfg, net, seeds, epsilon, rng):
    """Returns of episodes from reset seeds ``seeds`` flown ε-greedily in ``net`` (ε = 1: random)."""
    from sim.env import LidarMappingEnv
    env, out = LidarMappingEnv(cfg), []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        total, done = 0.0, False
        while not done:
            if rng.random() < epsilon:
                a = int(rng.integers(env.action_space.n))
            else:
                with torch.no_grad():
                    a = int(net(torch.from_numpy(obs["matrices"])[None], torch.from_numpy(obs["position"])[None]).argmax())
            obs, r, terminated, truncated, _ = env.step(a)
            total, done = total + r, terminated or truncated
        out.append(total)
    env.close()
    return np.array(out)


def test_local_run_with_two_actors_learns_the_tiny_config(tmp_path, tiny_config):
    """`aerolidar train --workers 2` starts its own local Ray; both actors feed one learner, which learns. The
    ladder's first rung is flown by the greedy planner (`apex.demonstrator`), logged as its episodes."""
    # 1,200 steps: with 400 an actor that Ray started late could finish no episode (seen once in CI)
    cfg, run = _run_folder(tmp_path, tiny_config, "train.total_steps=1200", "reward.alpha=0.1",
                           "apex.demonstrator=greedy", "apex.demonstrator_envs=1")
    r = subprocess.run([sys.executable, "-m", "aerolidar", "train", "--config", str(run / "config.yaml"),
                        "--workers", "2", "--out", str(run), "--no-progress"],
                       capture_output=True, text=True, timeout=150)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["trainer"] == "apex" and summary["workers"] == 2
    assert summary["steps"] >= 1200 and summary["gradient_steps"] > 20 and summary["weights_published"] >= 1
    episodes = _rows(run / "episodes.csv")
    assert {e["env"] for e in episodes} >= {"0", "4"}                       # both actors contributed (4 envs each)
    ladder = {f"{0.4 ** (1 + i):.4f}" for i in range(1, 8)}                # 2 × 4 envs: 0.4^1 … 0.4^8, the first greedy's
    network = [e for e in episodes if e["policy"] == "network"]
    assert {e["epsilon"] for e in network} <= ladder and "0.1600" in {e["epsilon"] for e in network}
    demos = [e for e in episodes if e["policy"] != "network"]
    assert demos and {(e["policy"], e["env"], e["epsilon"]) for e in demos} == {("greedy", "0", "0.0000")}
    assert all(0 <= int(e["seed"]) < cfg.train.eval_seed_start for e in episodes)
    assert _rows(run / "train.csv") and any(p.name.startswith("events.out") for p in (run / "tb").iterdir())
    # trained: the greedy policy it wrote flies the tiny scenes better than random moves (same 12 seeds)
    net = QNetwork(spec_from_config(cfg))
    net.load_state_dict(torch.load(run / "policy.pt", weights_only=True))
    rng = np.random.default_rng(0)
    seeds = list(range(500, 512))
    assert _greedy_returns(cfg, net, seeds, 0.0, rng).mean() > _greedy_returns(cfg, net, seeds, 1.0, rng).mean() + 0.5
    # `aerolidar evaluate --run` takes the Ape-X run folder (no steps.csv: its Fig. 9 is left out)
    from policy.cli_evaluate import main as evaluate_main
    out = tmp_path / "eval"
    assert evaluate_main(["--config", str(run / "config.yaml"), "--only", "--run", f"apex={run}", "--episodes", "1",
                          "--long", "1", "--out", str(out)]) == 0
    assert "| apex |" in (out / "table.md").read_text() and (out / "fig8_learning.png").is_file()
    assert not (out / "fig9_immediate_reward.png").exists()


@pytest.fixture(scope="module")
def cluster():
    """A real 2-node Ray cluster on this machine: a head and a worker node, one CPU each."""
    from ray.cluster_utils import Cluster
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    c.add_node(num_cpus=1)
    yield c
    if ray.is_initialized():
        ray.shutdown()
    c.shutdown()


def test_cluster_places_actors_on_both_nodes_and_survives_an_actor_kill(tmp_path, tiny_config, cluster):
    from policy.apex.trainer import train_distributed
    cfg, run = _run_folder(tmp_path, tiny_config, "train.total_steps=100000", f"apex.address={cluster.address}",
                           "apex.workers=2", "train.checkpoint_every_steps=0")
    stop, result, errors = threading.Event(), {}, []

    def body():
        try:
            result["r"] = train_distributed(cfg, run, progress=False, stop_event=stop, time_limit_s=100)
        except BaseException as e:  # noqa: BLE001 - reported by the main thread
            errors.append(e)
    t = threading.Thread(target=body)
    t.start()
    try:
        actors = lambda: _rows(run / "actors.csv") if (run / "actors.csv").exists() else []  # noqa: E731
        _wait_for(lambda: {a["actor"] for a in actors()} == {"0", "1"}, 60, "both actors' first batches")
        first = {a["actor"]: a for a in actors()}
        assert first["0"]["node"] != first["1"]["node"]                      # one actor per node
        os.kill(int(first["0"]["pid"]), signal.SIGKILL)                      # kill -9 an actor mid-run
        _wait_for(lambda: len([a for a in actors() if a["actor"] == "0"]) >= 2, 120, "Ray to restart actor 0")
    finally:
        stop.set()
        t.join(120)
    assert not errors, errors
    summary = json.loads((run / "summary.json").read_text())
    assert summary["lost_batches"] >= 1                                       # the kill cost its queued batches
    restarted = [a for a in _rows(run / "actors.csv") if a["actor"] == "0"][-1]
    assert restarted["pid"] != first["0"]["pid"]
    assert {a["node"] for a in _rows(run / "actors.csv")} == {first["0"]["node"], first["1"]["node"]}
    assert summary["steps"] > 0 and summary["gradient_steps"] > 0


def test_resume_after_the_driver_is_killed_continues_from_the_checkpoint(tmp_path, tiny_config, cluster):
    from policy.apex.trainer import train_distributed
    cfg, run = _run_folder(tmp_path, tiny_config, "train.total_steps=1000", "train.checkpoint_every_steps=100",
                           f"apex.address={cluster.address}", "apex.workers=2", "apex.actor_cpus=0.5")
    driver = _driver(run)
    try:
        _wait_for_driver(driver, lambda: (run / "checkpoint.pt").exists()
                         and load_checkpoint(run / "checkpoint.pt")["counters"]["step"] >= 200,
                         "a checkpoint at >= 200 env steps")
    finally:
        driver.send_signal(signal.SIGKILL)                                   # kill -9 the driver
        driver.wait(30)
    saved = load_checkpoint(run / "checkpoint.pt")["counters"]
    assert 200 <= saved["step"] < 1000 and saved["generation"] == 0
    result = train_distributed(load_config(run / "config.yaml"), run, resume=True, progress=False)
    summary = json.loads((run / "summary.json").read_text())
    assert result.steps >= 1000 and summary["generation"] == 1
    assert result.gradient_steps > saved["grad_steps"]
    steps = [int(e["step"]) for e in _rows(run / "episodes.csv")]
    assert steps == sorted(steps) and steps[-1] <= result.steps               # rows past the checkpoint were dropped
    assert len({e["episode"] for e in _rows(run / "episodes.csv")}) == len(steps)


def test_sigterm_stops_the_driver_like_ctrl_c_with_a_checkpoint(tmp_path, tiny_config, cluster):
    """`kill PID` (a scheduler's or `timeout`'s SIGTERM) of `aerolidar train --workers 2`: exit 130 after a
    final checkpoint of the steps taken since the last periodic one (Ray's own driver handler died with 15)."""
    cfg, run = _run_folder(tmp_path, tiny_config, "train.total_steps=100000", "train.checkpoint_every_steps=1000",
                           f"apex.address={cluster.address}", "apex.workers=2", "apex.actor_cpus=0.5")
    driver = _driver(run)
    try:
        _wait_for_driver(driver, lambda: (run / "train.csv").exists() and bool(rows := _rows(run / "train.csv"))
                         and int(rows[-1]["step"]) >= 300, "300 env steps in train.csv")
        driver.send_signal(signal.SIGTERM)
        assert driver.wait(60) == 130, driver.stderr.read()[-2000:]
    finally:
        if driver.poll() is None:
            driver.kill()
    assert "interrupted" in driver.stderr.read()
    saved = load_checkpoint(run / "checkpoint.pt")["counters"]
    assert 300 <= saved["step"] < 1000                   # not a periodic one: those come every 1000 steps
