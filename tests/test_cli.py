"""The aerolidar dispatcher: help for every command, clean config errors, import boundaries."""
import re
import subprocess
import sys

import pytest

import aerolidar


def run(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "aerolidar", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_top_level_help_lists_every_command():
    r = run("--help")
    assert r.returncode == 0
    for name in aerolidar.COMMANDS:
        assert name in r.stdout


def test_unknown_command_is_an_error():
    r = run("fly-to-the-moon")
    assert r.returncode == 2 and "unknown command" in r.stderr


@pytest.mark.parametrize("name", sorted(aerolidar.COMMANDS))
def test_every_command_has_help(name):
    r = run(name, "--help")
    built = "not built yet" not in r.stderr
    if built:
        assert r.returncode == 0, r.stderr
        assert "usage:" in r.stdout
        said_twice = re.findall(r"default[^()]*\) \(default: [^()]*\)", " ".join(r.stdout.split()))
        assert not said_twice, f"an option's help states its default twice: {said_twice}"
    else:  # a command of a later issue says so, and fails
        assert r.returncode == 2


def test_config_help_names_every_preset_in_configs():
    from mission.config import CONFIG_DIR
    text = " ".join(run("train", "--help").stdout.split())
    presets = sorted(f.stem for f in CONFIG_DIR.glob("*.yaml") if f.stem != "default")
    assert "explorer" in presets and f"preset name ({', '.join(presets)})" in text


def test_help_shows_a_default_of_zero_and_hides_a_flags_false():
    text = " ".join(run("demo", "--help").stdout.split())
    assert "every port + i (default: 0)" in text          # 0 == False: once hidden with the flags
    assert "(default: False)" not in text


def test_bench_lists_benchmarks_and_perception_has_help():
    r = run("bench", "--help")
    assert r.returncode == 0 and "perception" in r.stdout
    r = run("bench", "perception", "--help")
    assert r.returncode == 0 and "usage:" in r.stdout


@pytest.mark.parametrize("name", sorted(aerolidar.BENCHES))
def test_every_benchmark_has_help_and_one_line_errors(name):
    r = run("bench", name, "--help")
    assert r.returncode == 0 and "usage:" in r.stdout, r.stderr
    r = run("bench", name, "--no-such-option")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--help" in r.stderr, r.stderr


def test_config_error_exits_2_without_traceback(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("perception:\n  delta_ob_m: -1\n")
    r = run("bench", "perception", "--config", str(bad), "--quick")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert str(bad) in r.stderr and "perception.delta_ob_m" in r.stderr


def test_mission_never_imports_sim_or_training():
    code = ("import importlib, pkgutil, sys, mission\n"
            "for m in pkgutil.walk_packages(mission.__path__, 'mission.'):\n"
            "    importlib.import_module(m.name)\n"
            "bad = [n for n in ('sim', 'policy', 'bench', 'pybullet', 'open3d', 'torch', 'ray', 'gymnasium.envs.box2d')\n"
            "       if n in sys.modules]\n"
            "print(','.join(bad))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == ""


def test_run_folder_is_absolute_and_holds_the_resolved_config(tmp_path, monkeypatch):
    from mission.cli.common import new_run_folder
    from mission.config import load_config
    monkeypatch.chdir(tmp_path)
    folder = new_run_folder("x", out="rel/run", cfg=load_config(overrides=["mdp.max_steps=3"]))
    assert folder.is_absolute() and folder == (tmp_path / "rel" / "run")
    assert load_config(folder / "config.yaml").mdp.max_steps == 3
