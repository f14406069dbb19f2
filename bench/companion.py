"""Benchmark of the companion install: size on disk in a fresh venv, and per-decision latency of the
exported policy with onnxruntime (ONNX, the companion's default) and with torch CPU (TorchScript, the
alternative), each pinned to one core.

    python bench/companion.py [--work DIR] [--decisions 2000] [--starts 3] [--json FILE] [--keep]

1. A fresh venv gets this checkout with ``pip install ".[companion]"`` (which brings onnxruntime): its
   size is the companion install. onnxruntime's share is the size of the distributions that only it
   needs there (from their RECORDs).
2. ``torch`` (CPU, ``torch==2.13.0``: ``aerolidar[companion-torch]`` asks for it) is added; its cost is
   the size of the distributions it brings that the companion install did not have.
3. Inside that venv an (untrained, seeded) Q-network of the default config is saved and exported with
   the project's own code (``policy.files.export_policy``: ``NAME.onnx`` + ``NAME.ts`` + ``NAME.json``;
   the ``onnx``/``onnxscript`` export tools are installed for that step only, after the sizes are taken).
   Each runtime then runs in its own process pinned to CPU 0, loaded through
   :func:`mission.decision.runtimes.load_policy` as ``aerolidar fly`` loads it (ONNX: one intra-op thread; TorchScript:
   ``torch.set_num_threads(1)``): load time (imports + model), whether torch got imported, and the
   latency of whole decisions (observation → Q-values → argmax) after a warm-up. Both must choose the
   same actions on the same observations.

4. ``aerolidar fly`` of the venv is started ``--starts`` times against an ``aerolidar sim`` of this checkout
   (instance 96, speed-up 4) and flies one step with the bundled policy: the time from its start to the
   first autopilot HEARTBEAT (the ``.tlog`` stamp; target ≤ 3 s), median.

Prints a table and the runtime it recommends: the smallest install whose p99 meets the 2 ms target.
Only the standard library is imported here (the start-up runs borrow ``sim.demo.Simulator`` of the
development install); the inner steps run in the venv (``--inner``).
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
TARGET_MB, TARGET_P99_MS, TARGET_STARTUP_S = 400.0, 2.0, 3.0


# --------------------------------------------------------------------------------------------------
# inner steps: run by the venv's python
# --------------------------------------------------------------------------------------------------

def _inner_sizes() -> dict:
    """{distribution name (normalised): [bytes from RECORD, [requirement names]]} of this interpreter."""
    import importlib.metadata as md
    import re
    out = {}
    for dist in md.distributions():
        name = re.sub(r"[-_.]+", "-", dist.metadata["Name"]).lower()
        size = 0
        for f in dist.files or []:
            try:
                size += (dist.locate_file(f)).stat().st_size
            except OSError:
                pass
        reqs = []
        for r in dist.requires or []:
            if "extra ==" in r:
                continue
            reqs.append(re.sub(r"[-_.]+", "-", re.split(r"[\s;<>=!~\[(]", r, maxsplit=1)[0]).lower())
        out[name] = [size, reqs]
    return out


def _inner_export(folder: str) -> dict:
    """Save a seeded Q-network of the default config and export it (NAME.onnx, NAME.ts, NAME.json)."""
    import torch
    from mission.config import load_config
    from policy.networks import QNetwork, spec_from_config
    from policy.files import export_policy, save_policy
    cfg = load_config(str(ROOT / "configs" / "default.yaml"))
    torch.manual_seed(0)
    net = QNetwork(spec_from_config(cfg)).eval()
    stem = pathlib.Path(folder) / "policy"
    save_policy(stem, net, cfg)
    files = export_policy(stem.with_suffix(".pt"), pathlib.Path(folder) / "exported")
    return {"torchscript": str(files["torchscript"]), "onnx": str(files["onnx"]),
            "ts_bytes": files["torchscript"].stat().st_size, "onnx_bytes": files["onnx"].stat().st_size}


def _observations(n: int, cfg):
    """``n`` random observations of the shapes ``cfg`` builds (the policy's, see ``observation_for``)."""
    import numpy as np
    from mission.decision.runtimes import example_observation
    rng = np.random.default_rng(0)
    return [example_observation(cfg, rng) for _ in range(n)]


def _inner_latency(runtime: str, path: str, decisions: int) -> dict:
    """Load time and decision latency of one runtime in this process, pinned to CPU 0 with one thread."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    t0 = time.perf_counter()
    import numpy as np
    from mission.config import load_config
    cfg = load_config(str(ROOT / "configs" / "default.yaml"))
    from mission.decision.runtimes import load_policy, observation_for
    cfg, _ = observation_for(path, cfg)                  # an explorer policy's grids and shield, as `fly` does
    pol = load_policy(path, cfg)                         # NAME.onnx → onnxruntime, NAME.ts → torch
    assert pol.runtime == runtime, (pol.runtime, runtime)
    act = pol.act
    load_s = time.perf_counter() - t0
    obs = _observations(256, cfg)
    actions = [act(o) for o in obs]                      # also the warm-up
    times, cpu = np.empty(decisions), np.empty(decisions)
    for i in range(decisions):
        o = obs[i % len(obs)]
        t, c = time.perf_counter(), time.thread_time()
        act(o)
        cpu[i] = time.thread_time() - c            # this thread's CPU time: what a busy machine does not inflate
        times[i] = time.perf_counter() - t
    ms, cpu_ms = times * 1e3, cpu * 1e3
    return {"load_s": load_s, "p50_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "mean_ms": float(ms.mean()), "cpu_p50_ms": float(np.median(cpu_ms)),
            "cpu_p99_ms": float(np.percentile(cpu_ms, 99)), "load_avg_1min": os.getloadavg()[0],
            "actions": actions, "torch_imported": "torch" in sys.modules}


# --------------------------------------------------------------------------------------------------
# outer driver
# --------------------------------------------------------------------------------------------------

def _run(cmd: list[str], timeout: float = 1800) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=tempfile.gettempdir())
    if r.returncode != 0:
        raise SystemExit(f"failed: {' '.join(cmd)}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    return r.stdout


def _inner(venv: pathlib.Path, *args: str) -> dict:
    out = _run([str(venv / "bin" / "python"), str(pathlib.Path(__file__).resolve()), "--inner", *args])
    return json.loads(out.strip().splitlines()[-1])


def _disk_mb(path: pathlib.Path, skip_pycache: bool = False) -> float:
    total = 0
    for dirpath, dirnames, files in os.walk(path):
        if skip_pycache:
            dirnames[:] = [d for d in dirnames if d != "__pycache__"]
        for f in files:
            try:
                total += os.lstat(os.path.join(dirpath, f)).st_blocks * 512
            except OSError:
                pass
    return total / 1e6


def _closure(root: str, sizes: dict) -> set[str]:
    seen, todo = set(), [root]
    while todo:
        n = todo.pop()
        if n in seen or n not in sizes:
            continue
        seen.add(n)
        todo += sizes[n][1]
    return seen


STARTUP_INSTANCE = 96          # simulator instance of the start-up runs (ports clear of the test suite's)
FAST = ["mdp.altitude_m=10", "mdp.min_altitude_m=4", "autopilot.land_speed_m_s=1.5"]


def _inner_heartbeat(tlog: str, started: float) -> dict:
    """(In the venv) seconds from ``started`` (wall clock) to the first autopilot HEARTBEAT in ``tlog``."""
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(tlog)
    while (msg := log.recv_match(type="HEARTBEAT")) is not None:
        if msg.get_srcSystem() == 1 and msg.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID:
            return {"s": msg._timestamp - started}
    return {"s": None}


def _startup(venv: pathlib.Path, work: pathlib.Path, runs: int) -> dict:
    """``aerolidar fly`` of the venv, started ``runs`` times against one ``aerolidar sim`` of this
    checkout (speed-up 4, run as ``aerolidar demo`` runs it): seconds from the process start to the first
    autopilot HEARTBEAT (its .tlog stamp). Each run flies one step with the bundled policy, lands and exits."""
    from sim.launcher import SimProcess      # the dev install's simulator (the venv has none): outer run only
    i = STARTUP_INSTANCE
    sim_args = ["--personality", "px4", "--stats", str(work / "sim_stats.json"), *[a for f in FAST for a in ("--set", f)]]
    policy = str(venv_policy(venv))
    times, codes = [], []
    with SimProcess(i, 4, sim_args, log_path=work / "sim.log") as sim:
        sim.wait_ready(90)
        for k in range(runs):
            out = work / f"startup-{k}"
            started = time.time()
            r = subprocess.run([str(venv / "bin" / "aerolidar"), "fly", "--connect", f"udpin:127.0.0.1:{14540 + i}",
                                "--lidar", f"udp:127.0.0.1:{2368 + i}", "--steps", "1", "--out", str(out),
                                "--config", str(ROOT / "configs" / "default.yaml"),
                                "--policy", policy, *[a for f in FAST for a in ("--set", f)]],
                               capture_output=True, text=True, timeout=240, cwd=work)
            codes.append(r.returncode)
            tlog = out / "telemetry.tlog"
            t = _inner(venv, "heartbeat", str(tlog), repr(started))["s"] if tlog.exists() else None
            if t is not None:
                times.append(t)
    times.sort()
    return {"runs": runs, "exit_codes": codes, "first_heartbeat_s": times,
            "median_s": times[len(times) // 2] if times else None, "load_avg_1min": os.getloadavg()[0]}


def venv_policy(venv: pathlib.Path) -> pathlib.Path:
    """The bundled policy as the venv installed it (``policy/pretrained/default.json``)."""
    out = _run([str(venv / "bin" / "python"), "-c",
                "import pathlib, policy; print(pathlib.Path(policy.__file__).parent / 'pretrained' / 'default.json')"])
    return pathlib.Path(out.strip().splitlines()[-1])


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    from mission.cli.common import command_parser
    ap = command_parser(prog, __doc__.split("\n\n")[0], config=False)
    ap.add_argument("--work", default=None, help="folder for the venv (default: a temporary one)")
    ap.add_argument("--decisions", type=int, default=2000, help="timed decisions per runtime")
    ap.add_argument("--json", default=None, help="also write the figures here")
    ap.add_argument("--keep", action="store_true", help="keep the venv")
    ap.add_argument("--starts", type=int, default=3, help="timed starts of `aerolidar fly` (0: skip)")
    ap.add_argument("--inner", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.inner:
        what, rest = args.inner[0], args.inner[1:]
        result = {"sizes": lambda: _inner_sizes(), "export": lambda: _inner_export(rest[0]),
                  "latency": lambda: _inner_latency(rest[0], rest[1], int(rest[2])),
                  "heartbeat": lambda: _inner_heartbeat(rest[0], float(rest[1]))}[what]()
        print(json.dumps(result))
        return 0

    work = pathlib.Path(args.work or tempfile.mkdtemp(prefix="aerolidar-companion-"))
    venv = work / "venv"
    if venv.exists():
        shutil.rmtree(venv)
    pip = [str(venv / "bin" / "pip"), "install", "-q", "--disable-pip-version-check"]
    t = time.monotonic()
    _run([sys.executable, "-m", "venv", str(venv)])
    bare_mb = _disk_mb(venv)
    _run(pip + [f"{ROOT}[companion]"])
    install_s = time.monotonic() - t
    companion_mb, companion_nopyc_mb = _disk_mb(venv), _disk_mb(venv, skip_pycache=True)
    base = _inner(venv, "sizes")
    if "onnxruntime" not in base:
        raise SystemExit("the companion extra did not install onnxruntime")
    ort_set = _closure("onnxruntime", base)
    needed_by_others = set().union(*(_closure(d, base) for d in set(base) - ort_set))
    ort_only = sorted(ort_set - needed_by_others)
    startup = _startup(venv, work, args.starts) if args.starts > 0 else None
    _run(pip + ["torch==2.13.0"])               # the CPU build (README: an unpinned torch is a CUDA build)
    full = _inner(venv, "sizes")
    torch_added = sorted(_closure("torch", full) - set(base))
    runtimes = {"onnxruntime": {"dists": ort_only, "mb": sum(base[d][0] for d in ort_only) / 1e6, "included": True},
                "torchscript": {"dists": torch_added, "mb": sum(full[d][0] for d in torch_added) / 1e6, "included": False}}
    top = sorted(((d, s[0] / 1e6) for d, s in base.items()), key=lambda x: -x[1])[:8]
    _run(pip + ["onnx", "onnxscript"])                     # export tools only, not part of any runtime
    files = _inner(venv, "export", str(work))
    lat = {"torchscript": _inner(venv, "latency", "torchscript", files["torchscript"], str(args.decisions)),
           "onnxruntime": _inner(venv, "latency", "onnxruntime", files["onnx"], str(args.decisions))}
    agree = sum(a == b for a, b in zip(lat["torchscript"].pop("actions"), lat["onnxruntime"].pop("actions")))

    print(f"companion install (fresh venv, pip install \".[companion]\", {install_s:.0f} s): "
          f"{companion_mb:.0f} MB on disk ({companion_nopyc_mb:.0f} MB without __pycache__; bare venv {bare_mb:.0f} MB; "
          f"target ≤ {TARGET_MB:.0f} MB)")
    print("  largest: " + ", ".join(f"{d} {mb:.0f} MB" for d, mb in top))
    if startup is not None:
        med = startup["median_s"]
        print(f"aerolidar fly (companion venv), start to first autopilot HEARTBEAT: median "
              f"{'n/a' if med is None else f'{med:.2f} s'} of {startup['runs']} starts "
              f"({', '.join(f'{t:.2f}' for t in startup['first_heartbeat_s'])}; exit codes {startup['exit_codes']}; "
              f"load avg {startup['load_avg_1min']:.1f}; target ≤ {TARGET_STARTUP_S:.0f} s)")
    print(f"exported policy: {files['ts_bytes'] / 1024:.0f} KiB TorchScript, {files['onnx_bytes'] / 1024:.0f} KiB ONNX; "
          f"same action on {agree}/256 observations")
    print(f"{'runtime':<12} {'its MB':>7} {'install MB':>10} {'load s':>7} {'p50 ms':>7} {'p99 ms':>7} "
          f"{'cpu p50':>7} {'cpu p99':>7} {'torch?':>6}  (load_policy, 1 core, 1 thread; load avg "
          f"{lat['onnxruntime']['load_avg_1min']:.1f})")
    rows = {}
    for name in ("onnxruntime", "torchscript"):
        included = runtimes[name]["included"]
        r = {**lat[name], "install_mb": runtimes[name]["mb"], "dists": runtimes[name]["dists"],
             "total_mb": companion_mb if included else companion_mb + runtimes[name]["mb"],
             "in_companion_extra": included}
        rows[name] = r
        print(f"{name:<12} {r['install_mb']:>7.0f} {r['total_mb']:>10.0f} {r['load_s']:>7.2f} {r['p50_ms']:>7.3f} "
              f"{r['p99_ms']:>7.3f} {r['cpu_p50_ms']:>7.3f} {r['cpu_p99_ms']:>7.3f} "
              f"{'yes' if r['torch_imported'] else 'no':>6}"
              f"  {'(in .[companion])' if included else '(+ torch: .[companion-torch])'}")
    fit = [n for n in rows if rows[n]["p99_ms"] <= TARGET_P99_MS]
    choice = min(fit or rows, key=lambda n: (rows[n]["total_mb"], rows[n]["p99_ms"]))
    other = next(n for n in rows if n != choice)
    print(f"default: {choice} — p99 {rows[choice]['p99_ms']:.3f} ms vs {rows[other]['p99_ms']:.3f} ms, "
          f"+{rows[choice]['install_mb']:.0f} MB vs +{rows[other]['install_mb']:.0f} MB, load "
          f"{rows[choice]['load_s']:.2f} s vs {rows[other]['load_s']:.2f} s")
    if rows["onnxruntime"]["torch_imported"]:
        print("WARNING: the ONNX path imported torch")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(
            {"companion_mb": companion_mb, "companion_nopyc_mb": companion_nopyc_mb, "bare_venv_mb": bare_mb,
             "install_s": install_s, "largest": top, "startup": startup, "runtimes": rows, "same_actions": agree,
             "default": choice,
             "files": files}, indent=2))
    if not args.keep and args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
