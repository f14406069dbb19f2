"""A training run's metric files: episodes.csv, train.csv, steps.csv and tb/ (TensorBoard).

Both trainers write them (:func:`policy.dqn.train`, the single-process loop, and the Ape-X learner of
:mod:`policy.apex`). On resume each CSV first drops the rows written after the checkpoint's env step, and
TensorBoard purges events past it, so a resumed run's files read as if it had never stopped.
"""
from __future__ import annotations

import csv
import pathlib

EPISODE_FIELDS = ["step", "episode", "env", "seed", "return", "length", "new_points", "total_points",
                  "coverage", "collision", "epsilon", "policy"]   # policy: "network", or the Ape-X demonstrator
TRAIN_FIELDS = ["step", "gradient_steps", "loss", "q_mean", "td_abs", "env_steps_per_s", "gradient_steps_per_s",
                "wall_s"]            # wall_s: seconds since training started (this session, single-process)
STEP_FIELDS = ["step", "reward"]
RECENT_EPISODES = 20          # the "recent return" of the progress bar and summary.json: mean of the last 20


class Csv:
    """Append-only CSV that, on resume, first drops rows written after the checkpoint's step."""

    def __init__(self, path: pathlib.Path, fields: list[str], resume_step: int | None):
        self.path, self.fields = path, fields
        if resume_step is not None and path.exists():
            with path.open() as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        else:
            rows = []
        self.f = path.open("w", newline="")
        self.w = csv.DictWriter(self.f, fieldnames=fields)
        self.w.writeheader()
        self.w.writerows(rows)

    def write(self, row: dict, flush: bool = True) -> None:
        self.w.writerow({k: row.get(k, "") for k in self.fields})
        if flush:
            self.f.flush()

    def close(self) -> None:
        self.f.close()


class TrainLog:
    """The run folder's metric files and the recent returns; ``resume_step`` trims them to a checkpoint."""

    def __init__(self, run_dir: pathlib.Path, resume_step: int | None, recent: list[float] | None = None,
                 with_steps: bool = True):
        from torch.utils.tensorboard import SummaryWriter
        run_dir = pathlib.Path(run_dir)
        self.episodes = Csv(run_dir / "episodes.csv", EPISODE_FIELDS, resume_step)
        self.train = Csv(run_dir / "train.csv", TRAIN_FIELDS, resume_step)
        self.steps = Csv(run_dir / "steps.csv", STEP_FIELDS, resume_step) if with_steps else None
        self.writer = SummaryWriter(str(run_dir / "tb"), purge_step=resume_step)
        self.recent: list[float] = list(recent or [])

    def step(self, step: int, reward: float) -> None:
        """One env step's reward (steps.csv; flushed with the next episode or training row)."""
        if self.steps is not None:
            self.steps.write({"step": step, "reward": f"{float(reward):.6g}"}, flush=False)

    def episode(self, step: int, episode: int, env: int, ep: dict, info: dict, epsilon: float) -> None:
        """A finished episode: ``ep`` holds seed, return, length, new_points and, for a demonstrator's
        episode, ``policy`` (its name; the recent returns are the network's only); ``info`` the env's last info."""
        row = {"step": step, "episode": episode, "env": env, "seed": ep["seed"],
               "return": f"{ep['return']:.6g}", "length": ep["length"], "new_points": ep["new_points"],
               "total_points": int(info.get("total_points", 0)),
               "coverage": f"{float(info.get('coverage', float('nan'))):.6g}",
               "collision": int(bool(info.get("collision", False))), "epsilon": f"{epsilon:.4f}",
               "policy": ep.get("policy", "network")}
        self.episodes.write(row)
        self.writer.add_scalar("episode/return", ep["return"], step)
        self.writer.add_scalar("episode/new_points", ep["new_points"], step)
        self.writer.add_scalar("episode/collision", row["collision"], step)
        if row["policy"] == "network":
            self.recent = (self.recent + [ep["return"]])[-RECENT_EPISODES:]

    def train_round(self, row: dict) -> None:
        """A row of train.csv (TRAIN_FIELDS); loss, q_mean and td_abs also go to TensorBoard."""
        self.train.write(row)
        for k in ("loss", "q_mean", "td_abs"):
            self.writer.add_scalar(f"train/{k}", row[k], row["step"])

    def scalar(self, name: str, value: float, step: int) -> None:
        self.writer.add_scalar(name, value, step)

    def close(self) -> None:
        for f in (self.episodes, self.train, self.steps):
            if f is not None:
                f.close()
        self.writer.close()
