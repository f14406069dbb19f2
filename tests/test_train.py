"""The online training loop on the real env: a short full run, and resume == uninterrupted, bit for bit."""
import csv
import json

import numpy as np
import pytest
import torch

from mission.config import load_config
from policy.checkpoint import load_checkpoint
from policy.dqn import train
from policy.files import DQNPolicy

def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_short_paper_style_run_writes_everything(tmp_path, tiny_config):
    cfg = tiny_config(tmp_path, "train.train_every_episodes=3", "train.target_update_every_episodes=4")
    run = tmp_path / "run"
    run.mkdir()
    cfg.dump(run / "config.yaml")
    result = train(cfg, run, progress=False)
    assert result.steps == 200
    episodes = _rows(run / "episodes.csv")
    assert len(episodes) == result.episodes >= 200 // 8
    assert all(int(e["length"]) <= 8 for e in episodes)
    assert all(0 <= int(e["seed"]) < cfg.train.eval_seed_start for e in episodes)
    rounds = _rows(run / "train.csv")
    assert rounds and result.gradient_steps == int(rounds[-1]["gradient_steps"])
    # trained every 3 episodes: each round's gradient steps = env steps since the previous round
    steps = [int(r["step"]) for r in rounds]
    grads = [int(r["gradient_steps"]) for r in rounds]
    assert grads[1:] and all(g2 - g1 == s2 - s1 for (s1, g1), (s2, g2) in zip(zip(steps, grads), zip(steps[1:], grads[1:])))
    assert len(_rows(run / "steps.csv")) == 200
    summary = json.loads((run / "summary.json").read_text())
    assert summary["env_steps_per_s"] > 0 and summary["gradient_steps_per_s"] > 0
    assert any(p.name.startswith("events.out.tfevents") for p in (run / "tb").iterdir())
    policy = DQNPolicy.load(run / "policy.pt", cfg)
    obs = {"matrices": np.zeros((2, 8, 4), np.float32), "position": np.zeros(3, np.float32)}
    assert 0 <= policy.act(obs) < 7
    assert load_checkpoint(run / "checkpoint.pt")["counters"]["step"] == 200


@pytest.mark.parametrize("features", [
    ("train.double_dqn=true", "train.dueling=true", "train.n_step=3", "train.prioritized=true",
     "train.num_envs=2", "train.train_every_episodes=0", "train.train_every_steps=4",
     "train.target_update_every_steps=25"),
])
def test_resume_continues_bit_for_bit(tmp_path, features, tiny_config):
    cfg = tiny_config(tmp_path, *features)
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    for d in (whole, parts):
        d.mkdir()
        cfg.dump(d / "config.yaml")
    a = train(cfg, whole, progress=False)
    train(cfg, parts, progress=False, stop_after_steps=97)          # interrupted mid-episode
    assert load_checkpoint(parts / "checkpoint.pt")["counters"]["step"] == 98   # 2 envs: steps come in pairs
    b = train(load_config(parts / "config.yaml"), parts, resume=True, progress=False)
    assert (a.steps, a.episodes, a.gradient_steps) == (b.steps, b.episodes, b.gradient_steps)
    for (k, va), (_, vb) in zip(a.q_net.state_dict().items(), b.q_net.state_dict().items()):
        assert torch.equal(va, vb), k
    ca, cb = load_checkpoint(whole / "checkpoint.pt"), load_checkpoint(parts / "checkpoint.pt")
    assert np.array_equal(ca["replay"]["arrays"]["reward"], cb["replay"]["arrays"]["reward"])
    assert np.array_equal(ca["replay"]["tree"], cb["replay"]["tree"])
    assert _rows(whole / "episodes.csv") == _rows(parts / "episodes.csv")
    def strip(rows):
        return [{k: r[k] for k in ("step", "gradient_steps", "loss", "q_mean")} for r in rows]
    assert strip(_rows(whole / "train.csv")) == strip(_rows(parts / "train.csv"))


def test_resume_without_checkpoint_is_a_clear_error(tmp_path, tiny_config):
    from policy.cli_train import main
    run = tmp_path / "empty"
    run.mkdir()
    tiny_config(tmp_path).dump(run / "config.yaml")
    assert main(["--resume", str(run), "--no-progress"]) == 1
    assert main(["--resume", str(tmp_path / "nowhere")]) == 2


def test_a_demonstrator_without_ape_x_actors_is_a_clear_error(tmp_path, tiny_config, capsys):
    """`apex.demonstrator` flies actors' envs; the single-process loop has none, so it is refused, not ignored."""
    from policy.cli_train import main
    tiny_config(tmp_path).dump(tmp_path / "tiny-run.yaml")
    assert main(["--config", str(tmp_path / "tiny-run.yaml"), "--set", "apex.demonstrator=nbv",
                 "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    assert capsys.readouterr().err.strip() == ("aerolidar train: apex.demonstrator=nbv flies Ape-X actors' envs: "
                                               "it needs --workers N (N >= 1)")
    assert not (tmp_path / "run").exists()
