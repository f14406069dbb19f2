"""The typed config: defaults, presets, derived values, and one clear error per mistake."""
import math

import pytest
import yaml

from mission.config import (CONFIG_DIR, Config, ConfigError, build_config, c_max, load_config,
                            render_documented_yaml)


def test_default_yaml_is_the_documented_defaults():
    # configs/default.yaml is generated from the dataclasses; a field added without regenerating fails here.
    assert (CONFIG_DIR / "default.yaml").read_text() == render_documented_yaml()
    assert load_config().to_dict() == Config().to_dict()


def test_every_preset_loads():
    for path in sorted(CONFIG_DIR.glob("*.yaml")):
        cfg = load_config(path)
        assert cfg.source == str(path)


def test_paper_preset_is_table_1():
    t = load_config(CONFIG_DIR / "paper.yaml").train
    assert (t.learning_rate, t.batch_size, t.buffer_size, t.gamma) == (1e-4, 64, 1000, 0.99)
    assert (t.train_every_episodes, t.target_update_every_episodes) == (5, 10)
    assert not (t.double_dqn or t.dueling or t.prioritized) and t.n_step == 1


def test_c_max_matches_design_formula():
    cfg = Config()
    p = cfg.perception
    assert p.c_max == math.ceil(4 * math.pi * p.c_range_m ** 2 / (p.n_rows * p.m_cols * p.delta_ob_m ** 2))
    assert c_max(30.0, 32, 16, 0.5) == 89


def test_derived_default_is_written_into_the_resolved_config(tmp_path):
    cfg = load_config(overrides=["lidar.model=vlp32c"])
    assert cfg.lidar.azimuth_resolution_deg == 0.2
    cfg.dump(tmp_path / "config.yaml")
    again = load_config(tmp_path / "config.yaml")
    assert again.to_dict() == cfg.to_dict()


def test_base_inheritance_and_overrides(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text(f"base: {CONFIG_DIR / 'default.yaml'}\nmdp:\n  c_step_m: 3\n")
    cfg = load_config(f, ["perception.n_rows=8", "scene.mesh_offset_m=[1, 2, 3]"])
    assert cfg.mdp.c_step_m == 3.0 and isinstance(cfg.mdp.c_step_m, float)
    assert cfg.perception.n_rows == 8
    assert cfg.scene.mesh_offset_m == (1.0, 2.0, 3.0)
    assert cfg.mdp.max_steps == Config().mdp.max_steps


@pytest.mark.parametrize("text, key, words", [
    ("perception:\n  delta_ob: 0.5\n", "perception.delta_ob", "unknown key"),
    ("percepton:\n  delta_ob_m: 0.5\n", "percepton", "unknown key"),
    ("perception:\n  n_rows: 3.5\n", "perception.n_rows", "integer"),
    ("perception:\n  n_rows: true\n", "perception.n_rows", "integer"),
    ("perception:\n  delta_ob_m: -1\n", "perception.delta_ob_m", "> 0"),
    ("perception:\n  delta_ob_m: .nan\n", "perception.delta_ob_m", "finite"),
    ("perception:\n  delta_ob_m: fast\n", "perception.delta_ob_m", "number"),
    ("lidar:\n  model: vlp64\n", "lidar.model", "one of"),
    ("lidar:\n  min_range_m: 200\n", "lidar.min_range_m", "max_range_m"),
    ("lidar:\n  model: custom\n  azimuth_resolution_deg: 1\n", "lidar.elevations_deg", "at least one"),
    ("lidar:\n  mount_rpy_deg: [0, 1]\n", "lidar.mount_rpy_deg", "3 values"),
    ("lidar:\n  dropout: 1.0\n", "lidar.dropout", "< 1"),
    ("mdp:\n  planar: 1\n", "mdp.planar", "true or false"),
    ("mdp:\n  altitude_m: 500\n", "mdp.altitude_m", "min_altitude_m"),
    ("scene:\n  kind: mesh\n", "scene.mesh_path", "required"),
    ("scene: 3\n", "scene", "mapping"),
    ("- a\n- b\n", "", "mapping"),
    ("perception: {n_rows: [1\n", "", "YAML"),
])
def test_bad_config_is_one_clear_error(tmp_path, text, key, words):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(f)
    assert err.value.key == key
    assert str(f) in str(err.value) and words in str(err.value)


def test_missing_file_and_bad_override(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        load_config(overrides=["perception.n_rows"])
    with pytest.raises(ConfigError) as err:
        load_config(overrides=["perception.n_rows=0"])
    assert err.value.source == "--set perception.n_rows=0" and err.value.key == "perception.n_rows"
    with pytest.raises(ConfigError) as err:            # a section set whole: the error names that --set
        load_config(overrides=["mdp={max_steps: -3}"])
    assert err.value.source == "--set mdp={max_steps: -3}" and err.value.key == "mdp.max_steps"
    bad = tmp_path / "bad.yaml"                        # the file's own bad value stays the file's
    bad.write_text("mdp: {max_steps: -3}\n")
    with pytest.raises(ConfigError) as err:
        load_config(bad, overrides=["mdp.c_step_m=4"])
    assert err.value.source == str(bad) and err.value.key == "mdp.max_steps"


def test_circular_base(tmp_path):
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    with pytest.raises(ConfigError, match="circular"):
        load_config(tmp_path / "a.yaml")


def test_build_config_from_dict():
    cfg = build_config(yaml.safe_load("reward: {xi: 1}"))
    assert cfg.reward.xi == 1.0 and cfg.source == "<dict>"


def test_installed_copy_without_configs_folder_uses_built_in_defaults(tmp_path, monkeypatch):
    import mission.config as mc
    monkeypatch.setattr(mc, "CONFIG_DIR", tmp_path)
    cfg = mc.load_config(overrides=["mdp.max_steps=7"])
    assert cfg.source == "<built-in defaults>" and cfg.mdp.max_steps == 7
    assert {**cfg.to_dict(), "mdp": None} == {**Config().to_dict(), "mdp": None}


def test_preset_name_means_the_file_in_configs():
    assert load_config("paper").source == str(CONFIG_DIR / "paper.yaml")
    with pytest.raises(ConfigError, match="not found"):
        load_config("no-such-preset")
