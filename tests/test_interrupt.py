"""Stopping commands that start a child simulator with SIGTERM (as `kill`, `timeout` or a scheduler do):
`aerolidar evaluate --mavlink` lands the flight in the air, stops the simulator and scores nothing of the
cut-short flight; `aerolidar demo` stopped while its simulator boots stops the simulator too."""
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


def _sigterm_once(argv: list[str], instance: int, ready, what: str, timeout_s: float) -> tuple[int, str, list[int]]:
    """Run the command ``argv``, send it SIGTERM as soon as ``ready()``; return its exit status, its stderr
    and the simulators of ``instance`` still running half a second after it ended (an orphan would be).
    Whatever the outcome, the command and any simulator it left are killed after."""
    proc = subprocess.Popen([sys.executable, "-m", "aerolidar", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while not ready():
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            assert time.monotonic() - t0 < timeout_s, f"no {what} in {timeout_s} s"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=90)
        time.sleep(0.5)
        return proc.returncode, err, _sims_of(instance)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in _sims_of(instance):
            os.kill(pid, signal.SIGKILL)


def test_sigterm_lands_the_flight_stops_the_simulator_and_scores_nothing(tmp_path, sim_instance):
    cfg = make_tiny_config(tmp_path, "lidar.model=vlp16", "lidar.elevations_deg=[]", "lidar.azimuth_resolution_deg=0.8")
    cfg.dump(tmp_path / "flight.yaml")
    out = tmp_path / "eval"
    flight = out / "flights" / f"greedy-{cfg.train.eval_seed_start}"

    def flying() -> bool:
        return (flight / "fly.log").is_file() and "step 2:" in (flight / "fly.log").read_text()
    returncode, err, sims_left = _sigterm_once(
        ["evaluate", "--config", str(tmp_path / "flight.yaml"), "--mavlink-only", "--only", "--policy", "greedy",
         "--episodes", "2", "--mavlink-steps", "300", "--instance", str(sim_instance), "--no-figures", "--out", str(out)],
        sim_instance, flying, "step 2 of the first flight", 120)
    assert returncode == 130, err[-2000:]
    assert err.strip().endswith("aerolidar evaluate: interrupted"), err[-2000:]
    summary = json.loads((flight / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["steps"] < 300 and summary["landing"] is not None
    assert not (out / "flights" / f"greedy-{cfg.train.eval_seed_start + 1}").exists()   # no next flight
    assert not (out / "table.md").exists() and not (out / "episodes.csv").exists()         # no episode scored
    assert sims_left == [], "the child simulator outlived evaluate"


def test_sigterm_while_the_demos_simulator_boots_stops_it(tmp_path, sim_instance):
    """Before the flight no controller holds SIGTERM: Python's default would end demo and orphan the simulator."""
    out = tmp_path / "demo"
    returncode, err, sims_left = _sigterm_once(
        ["demo", "--instance", str(sim_instance), "--steps", "5", "--policy", "greedy", "--out", str(out)],
        sim_instance, lambda: bool(_sims_of(sim_instance)), "simulator started by demo", 60)
    assert not (out / "fly.log").exists(), "the flight had started: the signal came too late for this test"
    assert returncode == 130 and err.strip().endswith("aerolidar demo: interrupted"), err[-2000:]
    assert sims_left == [], "the child simulator outlived demo"
