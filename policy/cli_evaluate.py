"""``aerolidar evaluate``: compare policies on held-out scenes; the table, coverage curves and the paper's figures.

    aerolidar evaluate --policy policy/pretrained/default.ts --episodes 20
    aerolidar evaluate --config configs/explorer.yaml --policy logs/explorer/policy.pt --mavlink --mavlink-episodes 5
    aerolidar evaluate --run paper=logs/paper --run strong=logs/strong --scaling-runs logs/unscaled logs/strong

Policies: ``random``, ``greedy``, ``frontier``, ``nbv`` (always, unless ``--only``), every ``--policy`` (a name
or a ``NAME.pt``/``NAME.ts`` file) and the ``policy.pt`` of every ``--run`` training folder.

Each held-out episode is a T-step mission (T = ``mdp.max_steps``) flown on to ``--long`` × T steps in the
same episode (3T by default), so the table has coverage at T and at 3T (:func:`policy.evaluate.run_episode`).
The reward column is the paper's Eq. 6-8 for every policy (``explorer.novelty_reward`` is set to 0 here);
the explorer grids are computed when a policy reads them (a policy that does not simply ignores them).
``--mavlink`` flies the first ``--mavlink-episodes`` of those episodes again through ``aerolidar sim`` (a
child process) and the onboard controller with its safety layer (:mod:`policy.evaluate_mavlink`), and the
table gets a ``POLICY (mavlink)`` row per policy.

Writes into the output folder: ``table.md`` (mean [95 % interval] per metric), ``episodes.csv``,
``summary.json``, and unless ``--no-figures``: ``coverage_vs_step.png`` (mean and 95 % band per policy, T
marked), ``paths_vs_greedy.png`` (the first non-baseline policy's flight beside greedy's on the first
seed), and from ``--run`` folders the paper's ``fig8_learning.png``, ``fig9_immediate_reward.png``,
``fig4_5_early_vs_trained.png`` and (``--scaling-runs``) ``fig6_7_unscaled_vs_scaled.png``.
"""
from __future__ import annotations

import json
import pathlib

from mission.cli.common import CommandError, command_parser, new_run_folder, run_cli, stop_on_sigterm

BASELINES = ("random", "greedy", "frontier", "nbv")


def main(argv: list[str] | None = None, prog: str = "aerolidar evaluate") -> int:
    parser = command_parser(prog, "Compare policies on held-out scene seeds; write the table and the figures.")
    parser.add_argument("--policy", action="append", default=[], metavar="NAME|FILE",
                        help="a policy to evaluate: random, greedy, frontier, nbv or a NAME.pt/NAME.ts file (repeatable)")
    parser.add_argument("--run", action="append", default=[], metavar="[LABEL=]DIR",
                        help="a training run folder: its policy.pt is evaluated, its CSVs make Figs. 8-9 (repeatable)")
    parser.add_argument("--only", action="store_true", help="evaluate only the given --policy/--run (no baselines)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="held-out episodes per policy (default train.eval_episodes)")
    parser.add_argument("--long", type=int, default=3, metavar="K",
                        help="fly each episode on to K x T steps for the coverage at KT (default 3; 1 = T only)")
    parser.add_argument("--mavlink", action="store_true",
                        help="also fly the episodes through `aerolidar sim` + the controller (safety layer on)")
    parser.add_argument("--mavlink-only", action="store_true", help="only the MAVLink flights (no in-process episodes)")
    parser.add_argument("--combine", nargs="+", default=None, metavar="DIR",
                        help="merge the episodes.csv and curves.npz of earlier evaluate folders into one table and plot")
    parser.add_argument("--mavlink-episodes", type=int, default=None, metavar="N",
                        help="MAVLink flights per policy: the first N held-out episodes (default: all)")
    parser.add_argument("--mavlink-steps", type=int, default=None, metavar="S",
                        help="steps per MAVLink flight (default T; coverage at 3T is then not flown)")
    parser.add_argument("--instance", type=int, default=0, help="simulator instance of the MAVLink flights (ports + i)")
    parser.add_argument("--speedup", default="2", help="simulator clock / wall clock of the MAVLink flights (default 2)")
    parser.add_argument("--scaling-runs", nargs=2, metavar=("UNSCALED", "SCALED"), default=None,
                        help="two run folders trained with reward.xi = 1 and the scaled reward (Figs. 6-7)")
    parser.add_argument("--out", default=None, help="output folder (default logs/<time>-evaluate)")
    parser.add_argument("--no-figures", action="store_true", help="only the table")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar of the in-process episodes")
    return run_cli(parser, argv, _run)


def _flyable(policy: str, stem: pathlib.Path) -> str:
    """What ``aerolidar fly --policy`` takes for ``policy``: a baseline's name or an exported network as it
    is; a saved ``.pt`` (a training run's) exported to ``stem``.json/.onnx/.ts first."""
    if policy in BASELINES or pathlib.Path(policy).suffix != ".pt":
        return policy
    from policy.files import export_policy
    return str(export_policy(policy, stem)["json"])


def _label_dir(item: str) -> tuple[str, pathlib.Path]:
    label, sep, path = item.partition("=")
    if not sep:
        label, path = pathlib.Path(item).name, item
    d = pathlib.Path(path)
    if not (d / "policy.pt").is_file():
        raise CommandError(f"--run {item}: no policy.pt in {d} (not a finished training run)", status=2)
    return label, d


def eval_config(cfg, files: list[pathlib.Path], long: int):
    """The config episodes run under: horizon long·T, Eq. 6-8 reward, and the explorer observation (with the
    move shield if it was trained with one) when a policy reads it and ``cfg`` does not build it
    (:func:`mission.decision.runtimes.observation_for`)."""
    from mission.decision.runtimes import observation_for
    from policy.evaluate import with_overrides
    for f in files:
        cfg, adopted = observation_for(str(f), cfg)
        if adopted:
            print(adopted)
            break
    return with_overrides(cfg, [f"mdp.max_steps={cfg.mdp.max_steps * long}", "explorer.novelty_reward=0.0"])


def _run(args, cfg) -> int:
    from mission.decision.runtimes import PolicyLoadError
    from policy import evaluate as ev
    from policy.baselines import make_policy

    stop_on_sigterm()                   # a kill stops the child simulator too (a MAVLink flight lands first)
    for flag, v in (("--episodes", args.episodes), ("--long", args.long), ("--mavlink-episodes", args.mavlink_episodes),
                    ("--mavlink-steps", args.mavlink_steps)):
        if v is not None and v < 1:
            raise CommandError(f"{flag} must be ≥ 1, got {v}", status=2)
    if args.combine:
        return _combine(args, cfg)
    runs = dict(_label_dir(r) for r in args.run)
    names = ([] if args.only else list(BASELINES)) + [p for p in args.policy if p not in BASELINES or args.only]
    if not names and not runs:
        raise CommandError("nothing to evaluate: give --policy or --run (or drop --only)", status=2)
    files = [pathlib.Path(n) for n in names if n not in BASELINES] + [d / "policy.pt" for d in runs.values()]
    t_steps = cfg.mdp.max_steps
    ecfg = eval_config(cfg, files, args.long)
    policies = {}
    try:
        for n in names:
            policies[pathlib.Path(n).stem if n not in BASELINES else n] = make_policy(n, ecfg, seed=0)
        for label, d in runs.items():
            policies[label] = make_policy(str(d / "policy.pt"), ecfg)
    except PolicyLoadError as e:
        raise CommandError(str(e), status=2) from None
    for label, pol in policies.items():
        pol.name = label
    out = new_run_folder("evaluate", args.out, cfg)
    fly_names = {}
    if args.mavlink or args.mavlink_only:            # before any episode: the controller flies exported networks
        fly_names = {label: _flyable(n, out / "policies" / label)
                     for label, n in zip(policies, names + [str(d / "policy.pt") for d in runs.values()])}
    seeds = ev.eval_seeds(cfg, args.episodes)
    n_fly = len(seeds) if args.mavlink_episodes is None else min(args.mavlink_episodes, len(seeds))
    env = _env(ecfg)
    results: dict[str, list] = {}
    try:
        for label, pol in ({} if args.mavlink_only else policies).items():
            results[label] = _episodes(env, pol, label, seeds, t_steps, args.long, progress=not args.no_progress)
            s = ev.summarize({label: results[label]})[label]
            print(f"{label}: reward {s['reward'][0]:.3f}, coverage {s['coverage'][0]:.3f} at T, "
                  f"{s['coverage_3t'][0]:.3f} at {args.long}T, collisions {s['collision'][0]:.2f}", flush=True)
        if args.mavlink or args.mavlink_only:
            from policy.evaluate_mavlink import fly_episodes
            for label, spec in fly_names.items():
                results[f"{label} (mavlink)"] = fly_episodes(spec, ecfg, env, seeds[:n_fly], label,
                                                             steps=args.mavlink_steps or t_steps,
                                                             mission_steps=t_steps, instance=args.instance,
                                                             folder=out / "flights", speedup=args.speedup)
        summary = ev.summarize(results)
        table = ev.markdown_table(summary, long=args.long)
        reports = ""
        if (out / "flights").is_dir():
            from policy.evaluate_mavlink import report_links
            reports = "\nFlight reports of the MAVLink flights:\n\n" + "\n".join(report_links(out / "flights", out)) + "\n"
        mavlink = (n_fly, args.mavlink_steps or t_steps) if args.mavlink or args.mavlink_only else None
        (out / "table.md").write_text(_table_header(seeds, t_steps, args.long, not args.mavlink_only, mavlink)
                                      + f"\n\n{table}\n" + reports)
        ev.write_episodes_csv(out / "episodes.csv", results)
        ev.save_curves(out / "curves.npz", results)
        (out / "summary.json").write_text(json.dumps({"seeds": seeds, "mission_steps": t_steps,
                                                      "horizon_steps": t_steps * args.long, "policies": {
            k: {m: {"mean": v[0], "ci95": [v[1], v[2]]} for m, v in s.items()} for k, s in summary.items()}}, indent=2))
        print(table)
        if not args.no_figures and not args.mavlink_only:
            _figures(args, ecfg, env, runs, policies, results, summary, seeds[0], t_steps, out)
    finally:
        env.close()
    print(f"wrote {out}")
    return 0


def _table_header(seeds: list[int], t_steps: int, long: int, in_process: bool, mavlink: tuple[int, int] | None) -> str:
    """What table.md's rows were flown on: the in-process episodes' seeds and horizon, and the MAVLink
    flights' (``mavlink``: flights per policy, steps per flight; their "coverage at KT" is at their last step)."""
    parts = []
    if in_process:
        parts.append(f"In process: held-out scene seeds {seeds[0]}..{seeds[-1]} ({len(seeds)} per policy), T = {t_steps}, "
                     f"episodes flown on to {long}T = {t_steps * long}.")
    if mavlink is not None:
        n, steps = mavlink
        at = "" if steps == t_steps * long else f"; their coverage at {long}T is the coverage after {steps} steps"
        parts.append(f"MAVLink (`aerolidar sim` + `aerolidar fly`, safety layer on): seeds {seeds[0]}..{seeds[n - 1]} "
                     f"({n} per policy), {steps} steps per flight, T = {t_steps}{at}.")
    return " ".join(parts + ["Reward = Eq. 6-8; mean [95% interval]."])


def _episodes(env, pol, label: str, seeds: list[int], t_steps: int, long: int, progress: bool) -> list:
    """One policy's in-process episodes, one per seed; with ``progress`` a bar on stderr (episodes done, the
    mean coverage at T and at ``long``·T so far, the table's two coverage columns), as training has one."""
    from policy import evaluate as ev
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(seeds), desc=label, unit="episode", dynamic_ncols=True)
    done = []
    try:
        for s in seeds:
            done.append(ev.run_episode(env, pol, s, mission_steps=t_steps))
            if bar is not None:
                bar.set_postfix(coverage=f"{sum(e.coverage for e in done) / len(done):.3f}",
                                **{f"coverage_{long}T": f"{sum(e.coverage_3t for e in done) / len(done):.3f}"},
                                refresh=False)
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return done


def _combine(args, cfg) -> int:
    """``--combine DIR ...``: one table, summary and coverage plot from earlier evaluate folders."""
    from policy import evaluate as ev
    from policy import figures
    results, seeds = {}, set()
    for d in map(pathlib.Path, args.combine):
        if not (d / "episodes.csv").is_file():
            raise CommandError(f"--combine {d}: no episodes.csv there (not an evaluate folder)", status=2)
        for label, eps in ev.read_episodes_csv(d / "episodes.csv", d / "curves.npz").items():
            results.setdefault(label, []).extend(eps)
            seeds.update(e.seed for e in eps)
    out = new_run_folder("evaluate", args.out, cfg)
    summary = ev.summarize(results)
    table = ev.markdown_table(summary, long=args.long)
    counts = ", ".join(f"{k}: {len(v)}" for k, v in results.items())
    (out / "table.md").write_text(f"Combined from {', '.join(args.combine)}; episodes per row: {counts}; "
                                  f"T = {cfg.mdp.max_steps}; reward = Eq. 6-8; mean [95% interval].\n\n{table}\n")
    ev.write_episodes_csv(out / "episodes.csv", results)
    (out / "summary.json").write_text(json.dumps({"seeds": sorted(seeds), "mission_steps": cfg.mdp.max_steps, "policies": {
        k: {m: {"mean": v[0], "ci95": [v[1], v[2]]} for m, v in s.items()} for k, s in summary.items()},
        "episodes": {k: len(v) for k, v in results.items()}}, indent=2))
    if not args.no_figures:
        figures.coverage_vs_step(ev.coverage_curves(results), out / "coverage_vs_step.png", cfg.mdp.max_steps,
                                 "Coverage vs step on held-out seeds (in process; MAVLink dashed)")
    print(table)
    print(f"wrote {out}")
    return 0


def _env(cfg):
    from sim.env import LidarMappingEnv
    return LidarMappingEnv(cfg)


def _figures(args, cfg, env, runs, policies, results, summary, seed, t_steps, out: pathlib.Path) -> None:
    from policy import evaluate as ev
    from policy import figures
    from policy.evaluate import run_episode
    from policy.files import DQNPolicy
    figures.coverage_vs_step(ev.coverage_curves(results), out / "coverage_vs_step.png", t_steps,
                             f"Coverage vs step, held-out seeds ({len(next(iter(results.values())))} per policy)")
    learned = [label for label in policies if label not in BASELINES]
    if learned and "greedy" in policies:
        panels = []
        for label in (learned[0], "greedy"):
            e = run_episode(env, policies[label], seed, keep_cloud=True, mission_steps=t_steps)
            panels.append((f"{label}: coverage {e.coverage:.3f} after T = {t_steps} steps", e.points_ned, e.path_ned))
        figures.topdown_clouds(panels, out / "paths_vs_greedy.png", f"Held-out scene seed {seed}: map and path after T steps")
    if runs:
        figures.learning_curves(runs, out / "fig8_learning.png", summary.get("random", {}).get("reward"))
        figures.immediate_reward(runs, out / "fig9_immediate_reward.png")
        label, d = next(iter(runs.items()))
        panels = []
        for stem, what in (("policy_early", "early in learning"), ("policy", "trained")):
            if (d / f"{stem}.pt").is_file():
                e = run_episode(env, DQNPolicy.load(d / f"{stem}.pt", cfg), seed, keep_cloud=True, mission_steps=t_steps)
                panels.append((f"{label}, {what} (reward {e.reward:.2f})", e.points_ned, e.path_ned))
        figures.topdown_clouds(panels, out / "fig4_5_early_vs_trained.png", f"Figs. 4-5: held-out scene seed {seed}")
    if args.scaling_runs:
        panels = []
        for d, what in zip(args.scaling_runs, ("unscaled reward (ξ = 1)", "scaled reward")):
            e = run_episode(env, DQNPolicy.load(pathlib.Path(d) / "policy.pt", cfg), seed, keep_cloud=True,
                            mission_steps=t_steps)
            panels.append((f"{what}, {e.new_points} new points", e.points_ned, e.path_ned))
        figures.topdown_clouds(panels, out / "fig6_7_unscaled_vs_scaled.png", f"Figs. 6-7: held-out scene seed {seed}")


if __name__ == "__main__":
    raise SystemExit(main())
