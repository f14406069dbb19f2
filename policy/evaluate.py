"""Evaluation on held-out scenes: per-episode metrics, mean and 95 % interval per policy, a table.

Held-out means the env's reset seeds are ``train.eval_seed_start + k`` (k = 0 … episodes−1); training
draws its reset seeds below ``eval_seed_start`` (:func:`policy.dqn.train`), and the env derives each
episode's scene from its reset seed, so no evaluation scene is ever trained on.
"""
from __future__ import annotations

import csv
import math
import pathlib
from dataclasses import asdict, dataclass, field

import numpy as np

from mission.config import Config
from mission.decision.interface import Policy

METRICS = ("reward", "new_points", "coverage", "coverage_3t", "collision", "collision_3t", "path_length_m",
           "steps", "stuck_fraction")


@dataclass
class EpisodeStats:
    """One evaluation episode of a T-step mission, possibly flown on to a longer horizon (3T).

    ``reward``, ``new_points``, ``coverage``, ``collision``, ``path_length_m``, ``steps`` and the stuck
    counts are those of the first T steps (``steps`` ≤ T; fewer when it collided); ``coverage_3t`` and
    ``collision_3t`` are at the end of the horizon (equal to the T figures when the horizon is T).
    ``coverage_curve`` (H+1,) is the coverage after each step (index 0: the first scan), held at its last
    value after a collision. ``points_ned`` (K, 3), the map after T steps, and ``path_ned`` (T+1, 3), the path
    over them, only when kept for figures.
    A *stuck step* is one of the first T steps whose scan adds no point to the map (|V_t| = 0, and no
    collision) while unmapped surface remains within reach: some ground-truth surface cell of the
    coverage metric (``env.coverage_cell_m``) that holds no map point has its centre within
    ``lidar.max_range_m`` of the vehicle's position after the step (where one scan could reach it).
    """
    policy: str
    seed: int
    reward: float
    new_points: int
    coverage: float
    collision: int
    path_length_m: float
    steps: int
    points_ned: np.ndarray | None = field(default=None, repr=False)
    path_ned: np.ndarray | None = field(default=None, repr=False)
    coverage_3t: float = math.nan
    collision_3t: int = 0
    stuck_steps: int = 0
    stuck_fraction: float = 0.0
    mode: str = "in-process"
    coverage_curve: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if math.isnan(self.coverage_3t):
            self.coverage_3t = self.coverage
            self.collision_3t = self.collision

    def row(self) -> dict:
        return {k: v for k, v in asdict(self).items() if k not in ("points_ned", "path_ned", "coverage_curve")}


def run_episode(env, policy: Policy, seed: int, keep_cloud: bool = False, mission_steps: int | None = None) -> EpisodeStats:
    """Fly one episode of ``env`` (a :class:`sim.env.LidarMappingEnv`) with ``policy`` from reset seed ``seed``.

    ``mission_steps`` T (default: the env's ``mdp.max_steps``): the T-step figures are taken after T
    steps; an env made with ``mdp.max_steps`` = 3T flies on and gives the 3T ones in the same episode
    (the policies do not know T, so its first T steps are exactly those of a T-step episode).
    """
    obs, info = env.reset(seed=seed)
    policy.reset(seed)
    base = env.unwrapped
    cfg = base.cfg
    horizon = cfg.mdp.max_steps
    t_steps = horizon if mission_steps is None else int(mission_steps)
    if not 1 <= t_steps <= horizon:
        raise ValueError(f"mission_steps must lie in [1, mdp.max_steps = {horizon}], got {mission_steps}")
    tracker = base.coverage_tracker
    reach_m = float(cfg.lidar.max_range_m)
    path = [np.asarray(info["position_ned"], np.float64)]
    first_points = int(info["new_points"])
    curve = [float(info["coverage"])]
    rewards, news = [], []
    stuck, collided_at, steps = 0, None, 0
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(int(policy.act(obs, base.decision_context())))
        steps += 1
        rewards.append(float(reward))
        news.append(int(info["new_points"]))
        path.append(np.asarray(info["position_ned"], np.float64))
        curve.append(float(info["coverage"]))
        if info["collision"]:
            collided_at = steps
        elif steps <= t_steps and news[-1] == 0 and tracker.uncovered_within(path[-1], reach_m) > 0:
            stuck += 1
        done = terminated or truncated
    path_arr = np.array(path)
    seg = np.linalg.norm(np.diff(path_arr, axis=0), axis=1)
    k = min(steps, t_steps)
    full = np.array(curve + [curve[-1]] * (horizon - steps))
    return EpisodeStats(getattr(policy, "name", type(policy).__name__), int(seed), float(sum(rewards[:k])),
                        int(sum(news[:k])), float(curve[k]), int(collided_at is not None and collided_at <= t_steps),
                        float(seg[:k].sum()), k,
                        np.array(base.point_map.points[:first_points + sum(news[:k])]) if keep_cloud else None,
                        path_arr[:k + 1] if keep_cloud else None,
                        coverage_3t=float(curve[-1]), collision_3t=int(collided_at is not None),
                        stuck_steps=stuck, stuck_fraction=stuck / max(k, 1), coverage_curve=full)


def with_overrides(cfg: Config, overrides: list[str]) -> Config:
    """A copy of ``cfg`` with ``key=value`` overrides applied (the parser of ``--set``)."""
    from mission.config import _apply_override, build_config
    data = cfg.to_dict()
    for item in overrides:
        _apply_override(data, item)
    return build_config(data, source=f"{cfg.source} + {' '.join(overrides)}")


def eval_seeds(cfg: Config, episodes: int | None = None) -> list[int]:
    """The held-out reset seeds: ``eval_seed_start + k``."""
    n = cfg.train.eval_episodes if episodes is None else episodes
    return [cfg.train.eval_seed_start + k for k in range(n)]


def mean_ci95(values) -> tuple[float, float, float]:
    """(mean, low, high) of the 95 % confidence interval of the mean (Student t; NaN-free input)."""
    from scipy.special import stdtrit       # Student t quantile (scipy.stats costs seconds to import)
    x = np.asarray(values, np.float64)
    if len(x) == 0:
        return math.nan, math.nan, math.nan
    m = float(x.mean())
    if len(x) == 1:
        return m, m, m
    half = float(stdtrit(len(x) - 1, 0.975) * x.std(ddof=1) / math.sqrt(len(x)))
    return m, m - half, m + half


def summarize(results: dict[str, list[EpisodeStats]]) -> dict[str, dict[str, tuple[float, float, float]]]:
    """{policy: {metric: (mean, low, high)}} for every metric of :data:`METRICS`."""
    return {name: {k: mean_ci95([getattr(e, k) for e in eps]) for k in METRICS} for name, eps in results.items()}


def markdown_table(summary: dict, baseline: str | None = "random", long: int = 3) -> str:
    """The evaluation table (mean [95 % interval]); a ×-random column when the baseline is present.

    ``summary`` maps a row label (a policy, or ``policy (mavlink)``) to :func:`summarize`'s metrics;
    the ×-random ratio of a MAVLink row is taken against ``random (mavlink)`` when that row exists.
    ``long``: the horizon multiple K that the ``coverage_3t`` column was flown to (its header says KT; at
    K = 1 it would repeat "coverage at T" and is left out).
    """
    cols = [("reward", "episode reward", "{:.2f}"), ("new_points", "new points", "{:.0f}"),
            ("coverage", "coverage at T", "{:.3f}"), ("coverage_3t", f"coverage at {long}T", "{:.3f}"),
            ("collision", "collision rate", "{:.2f}"), ("path_length_m", "path length (m)", "{:.0f}"),
            ("stuck_fraction", "stuck steps", "{:.3f}")]
    cols = [c for c in cols if all(c[0] in s for s in summary.values()) and not (c[0] == "coverage_3t" and long <= 1)]
    head = ["policy"] + [c[1] for c in cols]
    has_base = baseline in summary
    if has_base:
        head.append("reward / random")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, s in summary.items():
        cells = [name] + [f"{f.format(s[k][0])} [{f.format(s[k][1])}, {f.format(s[k][2])}]" for k, _, f in cols]
        if has_base:
            ref = f"{baseline} (mavlink)" if name.endswith("(mavlink)") and f"{baseline} (mavlink)" in summary else baseline
            base = summary[ref]["reward"][0]
            cells.append(f"{s['reward'][0] / base:.2f}×" if base > 0 else "n/a")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_episodes_csv(path: pathlib.Path, results: dict[str, list[EpisodeStats]]) -> None:
    rows = [e.row() for eps in results.values() for e in eps]
    with pathlib.Path(path).open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["policy"])
        w.writeheader()
        w.writerows(rows)


def coverage_curves(results: dict[str, list[EpisodeStats]]) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """{label: (mean, low, high)} of coverage after each step (95 % interval per step) over the episodes."""
    out = {}
    for name, eps in results.items():
        curves = [e.coverage_curve for e in eps if e.coverage_curve is not None]
        if not curves:
            continue
        n = min(len(c) for c in curves)
        stats = np.array([mean_ci95([c[t] for c in curves]) for t in range(n)])
        out[name] = (stats[:, 0], stats[:, 1], stats[:, 2])
    return out


def save_curves(path: pathlib.Path, results: dict[str, list[EpisodeStats]]) -> None:
    """``curves.npz``: per row label, the (episodes, H+1) coverage curves and their seeds."""
    arrays = {}
    for i, (label, eps) in enumerate(results.items()):
        curves = [e.coverage_curve for e in eps if e.coverage_curve is not None]
        if curves:
            n = min(len(c) for c in curves)
            arrays[f"curve_{i}"] = np.array([c[:n] for c in curves])
            arrays[f"label_{i}"] = np.array(label)
            arrays[f"seeds_{i}"] = np.array([e.seed for e in eps if e.coverage_curve is not None])
    np.savez(path, **arrays)


_INT_FIELDS = ("seed", "new_points", "collision", "steps", "collision_3t", "stuck_steps")


def read_episodes_csv(path: pathlib.Path, curves_path: pathlib.Path | None = None) -> dict[str, list[EpisodeStats]]:
    """The episodes an ``episodes.csv`` holds (rows labelled as written, MAVLink ones with " (mavlink)"),
    with their coverage curves from ``curves.npz`` when it is there."""
    curves: dict[tuple[str, int], np.ndarray] = {}
    if curves_path is not None and pathlib.Path(curves_path).is_file():
        z = np.load(curves_path)
        for key in z.files:
            if key.startswith("curve_"):
                i = key[6:]
                label = str(z[f"label_{i}"])
                for seed, c in zip(z[f"seeds_{i}"], z[key]):
                    curves[(label, int(seed))] = c
    out: dict[str, list[EpisodeStats]] = {}
    with pathlib.Path(path).open(newline="") as f:
        for r in csv.DictReader(f):
            kw = {k: (int(v) if k in _INT_FIELDS else v if k in ("policy", "mode") else float(v)) for k, v in r.items()}
            label = kw["policy"] + (" (mavlink)" if kw.get("mode") == "mavlink" else "")
            e = EpisodeStats(**kw)
            e.coverage_curve = curves.get((label, e.seed))
            out.setdefault(label, []).append(e)
    return out
