"""``aerolidar bench explorer``: what one explorer decision costs on the companion, on one core.

Flies one held-out env episode (``--config``, default ``configs/explorer.yaml``) with the exported policy
(``--policy NAME``: ``NAME.onnx``/``.ts`` + ``NAME.json``, default ``policy/pretrained/default``, or the
untrained network of the config when that is not an explorer policy) and times, at every step, on the
observations that episode really produces:

* ``observe``: :meth:`mission.perception.Observer.observe` (Gall-Peters matrices and the grids);
* ``update``: :meth:`mission.perception.Observer.step` bookkeeping of the step's points (grids, voxels);
* ``decide``: the network's Q-values through the runtime the controller uses (onnxruntime, one thread;
  ``--runtime torchscript`` for torch).

Prints p50/p99 per phase in ms, the exported files' size, and whether the issue's targets hold
(decision p99 ≤ 2 ms on one core, exported file ≤ 2 MiB); ``--json`` for the figures as JSON.
"""
from __future__ import annotations

import json
import os
import pathlib
import sys
import time

import numpy as np

from mission.cli.common import command_parser

TARGET_P99_MS, TARGET_FILE_BYTES = 2.0, 2 * 2 ** 20
ROOT = pathlib.Path(__file__).resolve().parent.parent


def bench(config: str, policy: str, runtime: str, steps: int, seed: int, overrides: tuple[str, ...] = ()) -> dict:
    from mission.decision.runtimes import load_policy
    from mission.perception import Observer
    from sim.env import LidarMappingEnv
    from mission.config import load_config
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})      # one core, as the companion
    cfg = load_config(config, [*overrides, f"mdp.max_steps={steps}"])
    model = pathlib.Path(policy).with_suffix(".onnx" if runtime == "onnx" else ".ts")
    pol = load_policy(str(model), cfg, torch_threads=1)
    env = LidarMappingEnv(cfg)
    obs, info = env.reset(seed=seed)
    base = env.unwrapped
    ob = Observer(cfg, base.origin_ned)
    ob.first_scan(base.point_map.points, info["position_ned"])
    t_obs, t_upd, t_dec = [], [], []
    done, last = False, len(base.point_map)
    while not done:
        t0 = time.perf_counter()
        q = pol.q_values(obs)
        t_dec.append(time.perf_counter() - t0)
        obs, _, term, trunc, info = env.step(int(np.argmax(q)))
        kept = base.point_map.points[last:]
        last = len(base.point_map)
        t0 = time.perf_counter()
        ob.step(kept, info["position_ned"], bool(info["collision"]))
        t1 = time.perf_counter()
        mine = ob.observe(base.point_map, info["position_ned"])
        t_obs.append(time.perf_counter() - t1)
        t_upd.append(t1 - t0)
        if "grids" in obs and not np.array_equal(mine["grids"], obs["grids"]):
            raise AssertionError("the controller's grids differ from the env's")          # same function, same data
        done = term or trunc
    env.close()
    def ms(xs, p):
        return float(np.percentile(np.array(xs) * 1e3, p))
    sizes = {sfx: model.with_suffix(sfx).stat().st_size for sfx in (".onnx", ".ts") if model.with_suffix(sfx).is_file()}
    out = {"config": cfg.source, "policy": str(model), "runtime": runtime, "steps": len(t_dec),
           "decide_p50_ms": ms(t_dec, 50), "decide_p99_ms": ms(t_dec, 99),
           "observe_p50_ms": ms(t_obs, 50), "observe_p99_ms": ms(t_obs, 99),
           "update_p50_ms": ms(t_upd, 50), "update_p99_ms": ms(t_upd, 99),
           "file_bytes": sizes, "map_points": last}
    out["targets"] = {"decision_p99_le_2ms": out["decide_p99_ms"] <= TARGET_P99_MS,
                      "file_le_2MiB": bool(sizes) and max(sizes.values()) <= TARGET_FILE_BYTES}
    return out


def main(argv: list[str] | None = None, prog: str = "aerolidar bench explorer") -> int:
    ap = command_parser(prog, __doc__.splitlines()[0], config=False)
    ap.add_argument("--config", default=str(ROOT / "configs" / "explorer.yaml"), help="config file or preset name")
    ap.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                    help="override one config value (repeatable), e.g. --set explorer.view_gain=true")
    ap.add_argument("--policy", default=str(ROOT / "policy" / "pretrained" / "default"),
                    help="exported policy stem (NAME.onnx / NAME.ts with NAME.json)")
    ap.add_argument("--runtime", choices=("onnx", "torchscript"), default="onnx", help="runtime of the exported policy")
    ap.add_argument("--steps", type=int, default=100, help="decisions to time (one episode)")
    ap.add_argument("--seed", type=int, default=1000000, help="held-out reset seed of the episode")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    from mission.decision.runtimes import PolicyLoadError
    try:
        r = bench(args.config, args.policy, args.runtime, args.steps, args.seed, tuple(args.overrides))
    except PolicyLoadError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    print(f"{r['policy']} ({r['runtime']}, one core), {r['steps']} decisions, map {r['map_points']} points")
    for k in ("decide", "observe", "update"):
        print(f"  {k:8s} p50 {r[k + '_p50_ms']:7.3f} ms   p99 {r[k + '_p99_ms']:7.3f} ms")
    print(f"  files    {', '.join(f'{s} {b / 2 ** 20:.2f} MiB' for s, b in r['file_bytes'].items())}")
    for k, ok in r["targets"].items():
        print(f"  target {k}: {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
