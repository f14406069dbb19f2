"""The companion install: a fresh venv with ``pip install ".[companion]"`` flies the simulator.

The venv gets this checkout (not editable) and its companion extra only (which brings onnxruntime; the
core builds its small C kernels at install). The test checks that the simulator and training stacks
(torch included) are absent, that the bundled policy shipped in the install (``policy/pretrained/
default.json`` → its ONNX model) loads with onnxruntime without importing torch, that ``aerolidar
doctor`` passes with it and ``aerolidar fly --steps 3`` flies it against an ``aerolidar sim`` run from the
development environment, its first autopilot HEARTBEAT in the ``.tlog``. (How soon that HEARTBEAT comes,
target ≤ 3 s, is measured by ``bench/companion.py``, never by a timed test.)
"""
from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil


ROOT = pathlib.Path(__file__).resolve().parent.parent
ABSENT = ("pybullet", "open3d", "tensorboard", "torch", "sim_never_installed")
FAST = ["mdp.altitude_m=10", "mdp.min_altitude_m=4", "autopilot.land_speed_m_s=1.5"]

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def venv(tmp_path_factory) -> pathlib.Path:
    path = tmp_path_factory.mktemp("companion") / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(path)], check=True, timeout=120)
    pip = subprocess.run([str(path / "bin" / "pip"), "install", "-q", "--disable-pip-version-check",
                          f"{ROOT}[companion]"], capture_output=True, text=True, timeout=900)
    assert pip.returncode == 0, pip.stdout[-3000:] + pip.stderr[-3000:]
    return path


def _in_venv(venv: pathlib.Path, *args: str, timeout: float = 120, cwd=None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run([str(venv / "bin" / args[0]), *args[1:]], capture_output=True, text=True, timeout=timeout,
                          cwd=cwd, env={**env, "PYTHONUNBUFFERED": "1"})


def _bundled_policy(venv: pathlib.Path) -> pathlib.Path:
    """The bundled policy's spec as the install shipped it (package data), not this checkout's copy."""
    found = sorted(venv.glob("lib/python3*/site-packages/policy/pretrained/default.json"))
    assert found, "the install has no policy/pretrained/default.json"
    assert found[0].with_suffix(".onnx").is_file(), "the install has no policy/pretrained/default.onnx"
    return found[0]


def test_companion_venv_has_no_simulator_or_training_stack(venv, tmp_path):
    probe = _in_venv(venv, "python", "-c", "import importlib.util, json; "
                     f"print(json.dumps([m for m in {ABSENT!r} if importlib.util.find_spec(m)]))", cwd=tmp_path)
    assert probe.returncode == 0, probe.stderr
    assert json.loads(probe.stdout) == []
    # what flies is importable from the install itself, not from this checkout
    where = _in_venv(venv, "python", "-c",
                     "import mission.flight.controller, mission.flight.doctor; print(mission.flight.controller.__file__)",
                     cwd=tmp_path)
    assert where.returncode == 0 and str(venv) in where.stdout, where.stdout + where.stderr
    # the bundled network runs on onnxruntime there, and torch is never imported on that path
    bundled = str(_bundled_policy(venv))
    load = _in_venv(venv, "python", "-c", "import sys, numpy as np; from mission.config import load_config; "
                    "from mission.decision.runtimes import example_observation, load_policy, observation_for; "
                    f"cfg, _ = observation_for({bundled!r}, load_config({str(ROOT / 'configs' / 'default.yaml')!r})); "
                    f"pol = load_policy({bundled!r}, cfg); "
                    "a = pol.act(example_observation(cfg, np.random.default_rng(0))); "
                    "print(pol.runtime, a in range(7), 'torch' in sys.modules)", cwd=tmp_path)
    assert load.returncode == 0, load.stderr
    assert load.stdout.split() == ["onnxruntime", "True", "False"], load.stdout


def test_companion_venv_flies_a_short_mission(venv, tmp_path, simulator):
    # the packaged install has no configs/ folder of its own: give it this checkout's file (see docs/companion.md)
    common = ["--config", str(ROOT / "configs" / "default.yaml")]
    policy = str(_bundled_policy(venv))
    with simulator("--set", FAST[0], "--set", FAST[1], "--set", FAST[2]) as sim:
        connect, lidar = sim.api_address, sim.lidar_address
        doc = _in_venv(venv, "aerolidar", "doctor", "--connect", connect, "--lidar", lidar, "--logs", str(tmp_path),
                       "--policy", policy, *common, cwd=tmp_path)
        assert doc.returncode == 0, doc.stdout + doc.stderr
        out = tmp_path / "run"
        sets = [a for s in FAST for a in ("--set", s)]
        started = time.time()
        fly = _in_venv(venv, "aerolidar", "fly", "--connect", connect, "--lidar", lidar, "--policy", policy,
                       "--steps", "3", "--out", str(out), *common, *sets, timeout=240, cwd=tmp_path)
    assert fly.returncode == 0, fly.stdout[-3000:] + fly.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 3, summary
    assert summary["policy"] == "default" and summary["policy_runtime"] == "onnxruntime", summary
    log = mavutil.mavlink_connection(str(out / "telemetry.tlog"))
    first = None
    while (msg := log.recv_match(type="HEARTBEAT")) is not None:
        if msg.get_srcSystem() == 1 and msg.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID:
            first = msg._timestamp
            break
    assert first is not None, "no autopilot HEARTBEAT in the tlog"
    assert first >= started, "the tlog's first HEARTBEAT is stamped before the controller started"
