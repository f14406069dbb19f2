"""Stopping `aerolidar evaluate --mavlink` with SIGTERM (or Ctrl-C): the flight in the air lands, the child
simulator stops, and the cut-short flight is not scored as an episode."""
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

from tests.conftest import make_tiny_config


def _sims_of(instance: int) -> list[int]:
    """PIDs of `aerolidar sim` processes of simulator instance ``instance`` (from /proc)."""
    pids = []
    for d in pathlib.Path("/proc").iterdir():
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"sim" in cmd and b"--instance" in cmd and cmd[cmd.index(b"--instance") + 1] == str(instance).encode():
            pids.append(int(d.name))
    return pids


def test_sigterm_lands_the_flight_stops_the_simulator_and_scores_nothing(tmp_path, sim_instance):
    cfg = make_tiny_config(tmp_path, "lidar.model=vlp16", "lidar.elevations_deg=[]", "lidar.azimuth_resolution_deg=0.8")
    cfg.dump(tmp_path / "flight.yaml")
    out = tmp_path / "eval"
    proc = subprocess.Popen([sys.executable, "-m", "aerolidar", "evaluate", "--config", str(tmp_path / "flight.yaml"),
                             "--mavlink-only", "--only", "--policy", "greedy", "--episodes", "2", "--mavlink-steps", "300",
                             "--instance", str(sim_instance), "--no-figures", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    flight = out / "flights" / f"greedy-{cfg.train.eval_seed_start}"
    try:
        t0 = time.monotonic()
        while "step 2:" not in ((flight / "fly.log").read_text() if (flight / "fly.log").is_file() else ""):
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            assert time.monotonic() - t0 < 120, "the first flight did not reach step 2 in 120 s"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-2000:]
    assert err.strip().endswith("aerolidar evaluate: interrupted"), err[-2000:]
    summary = json.loads((flight / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["steps"] < 300 and summary["landing"] is not None
    assert not (out / "flights" / f"greedy-{cfg.train.eval_seed_start + 1}").exists()   # no next flight
    assert not (out / "table.md").exists() and not (out / "episodes.csv").exists()         # no episode scored
    assert _sims_of(sim_instance) == [], "the child simulator outlived evaluate"
    assert os.path.isdir(flight)
