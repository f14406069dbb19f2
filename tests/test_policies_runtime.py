"""Runtime policies: random walk, greedy lookahead, and loading exported ONNX and TorchScript networks."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from mission.actions import action_names
from mission.config import Config, load_config
from mission.perception import PointMap
from mission.decision.runtimes import GreedyPolicy, PolicyLoadError, RandomWalkPolicy, load_policy
from mission.decision.interface import DecisionContext, Policy

A = {n: i for i, n in enumerate(action_names(False))}


def _obs(cfg: Config, density=None, closeness=None):
    n, m = cfg.perception.n_rows, cfg.perception.m_cols
    mats = np.zeros((2, n, m), np.float32)
    mats[1] = 1.0
    if density is not None:
        mats[0] = density
    if closeness is not None:
        mats[1] = closeness
    return {"matrices": mats, "position": np.zeros(3, np.float32)}


def test_random_walk_is_seeded_and_covers_every_action():
    cfg = Config()
    a = RandomWalkPolicy(7, seed=3)
    b = load_policy("random", cfg, seed=3)
    assert isinstance(b, Policy) and b.name == "random"
    xs = [a.act(_obs(cfg)) for _ in range(700)]
    assert xs == [b.act(_obs(cfg)) for _ in range(700)]
    counts = np.bincount(xs, minlength=7)
    assert counts.min() > 60                      # ~100 each
    a.reset(3)
    assert [a.act(_obs(cfg)) for _ in range(5)] == xs[:5]


def test_greedy_on_the_map_avoids_what_it_has_seen_and_blocked_moves():
    cfg = Config()
    pol = load_policy("greedy", cfg)
    pos = np.array([0.0, 0.0, -20.0])
    pmap = PointMap(cfg.perception.delta_ob_m)
    # a wall 4 m north (blocks +N) and a dense patch 15 m east (makes +E less novel)
    wall = np.array([[4.0, e, -20.0 + z] for e in np.arange(-3, 3.01, 0.5) for z in np.arange(-2, 2.01, 0.5)])
    patch = np.array([[n, 15.0 + e, -20.0] for n in np.arange(-6, 6.01, 0.6) for e in np.arange(-3, 3.01, 0.6)])
    pmap.insert(np.vstack([wall, patch]))
    ctx = DecisionContext(map=pmap, position_ned=pos, origin_ned=pos.copy(), c_step_m=cfg.mdp.c_step_m, planar=False)
    s = pol.scores(_obs(cfg), ctx)
    assert s[A["+N"]] == -np.inf
    assert s[A["+E"]] < s[A["-E"]]
    assert s[A["hold"]] < min(s[a] for a in range(7) if np.isfinite(s[a]) and a != A["hold"])
    assert pol.act(_obs(cfg), ctx) == pol.preference(_obs(cfg), ctx)[0] == int(np.argmax(s))
    assert pol.act(_obs(cfg), ctx) not in (A["+N"], A["+E"], A["hold"])


def test_greedy_without_context_reads_the_observation():
    cfg = Config()
    pol = GreedyPolicy(cfg)
    n, m = cfg.perception.n_rows, cfg.perception.m_cols
    u = -np.pi + (np.arange(n) + 0.5) * 2 * np.pi / n
    density = np.zeros((n, m), np.float32)
    density[np.abs(u) < np.pi / 3] = 0.9           # much seen toward north
    closeness = np.ones((n, m), np.float32)
    east = np.abs(u - np.pi / 2) < np.pi / 4
    closeness[east] = 0.1                          # a surface 3 m to the east
    s = pol.scores(_obs(cfg, density, closeness))
    assert s[A["+E"]] == -np.inf
    assert s[A["+N"]] < s[A["-N"]]


def _tiny_net(n_actions: int):
    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(3, n_actions)

        def forward(self, matrices: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
            return self.lin(position) + matrices.mean(dim=(1, 2, 3)).unsqueeze(1)
    torch.manual_seed(0)
    return torch.jit.script(Net())


def _spec(cfg: Config, **change):
    p = cfg.perception
    spec = {"format": "aerolidar-policy", "version": 1,
            "observation": {"matrices": [2, p.n_rows, p.m_cols], "position": [3]},
            "actions": list(action_names(cfg.mdp.planar)),
            "perception": {"delta_ob_m": p.delta_ob_m, "c_range_m": p.c_range_m, "n_rows": p.n_rows, "m_cols": p.m_cols},
            "mdp": {"c_step_m": cfg.mdp.c_step_m, "planar": cfg.mdp.planar}, "torchscript": "net.ts"}
    spec.update(change)
    return spec


def _write(tmp_path, cfg, net, spec):
    net.save(str(tmp_path / "net.ts"))
    (tmp_path / "net.json").write_text(json.dumps(spec))
    return str(tmp_path / "net.ts")


def test_torchscript_policy_acts_on_argmax_q(tmp_path):
    cfg = Config()
    net = _tiny_net(7)
    pol = load_policy(_write(tmp_path, cfg, net, _spec(cfg)), cfg)
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs = {"matrices": rng.random((2, 32, 16)).astype(np.float32), "position": rng.normal(size=3).astype(np.float32)}
        q = net(torch.as_tensor(obs["matrices"])[None], torch.as_tensor(obs["position"])[None])[0].detach().numpy()
        assert pol.act(obs) == int(np.argmax(q))
        assert pol.preference(obs) == [int(a) for a in np.argsort(-q, kind="stable")]


def test_policy_exported_by_the_policy_package_loads(tmp_path):
    pf = pytest.importorskip("policy.files")
    from policy.networks import NetworkSpec, QNetwork
    cfg = Config()
    net = QNetwork(NetworkSpec(cfg.perception.n_rows, cfg.perception.m_cols, 7))
    spec = pf.spec_for(cfg, net.spec)
    spec["torchscript"] = "net.ts"
    pol = load_policy(_write(tmp_path, cfg, torch.jit.script(net), spec), cfg)
    obs = _obs(cfg)
    with torch.no_grad():
        q = net(torch.as_tensor(obs["matrices"])[None], torch.as_tensor(obs["position"])[None])[0].numpy()
    assert pol.act(obs) == int(np.argmax(q))


def test_bad_policy_files_are_refused_with_a_clear_message(tmp_path):
    cfg = Config()
    with pytest.raises(PolicyLoadError, match="not found"):
        load_policy(str(tmp_path / "absent.ts"), cfg)
    with pytest.raises(PolicyLoadError, match="not one of random, greedy"):
        load_policy("smart", cfg)
    path = _write(tmp_path, cfg, _tiny_net(7), _spec(cfg))
    (tmp_path / "net.ts").write_bytes(b"PK\x03\x04 this is not a torchscript archive" * 10)
    with pytest.raises(PolicyLoadError, match="not a readable TorchScript module"):
        load_policy(path, cfg)
    path = _write(tmp_path, cfg, _tiny_net(7), _spec(cfg))
    (tmp_path / "net.json").write_text("{not json")
    with pytest.raises(PolicyLoadError, match="not valid JSON"):
        load_policy(path, cfg)
    (tmp_path / "net.json").unlink()
    with pytest.raises(PolicyLoadError, match="net.json not found"):
        load_policy(path, cfg)
    other = load_config(None, ["perception.n_rows=16"])
    _write(tmp_path, cfg, _tiny_net(7), _spec(cfg))
    with pytest.raises(PolicyLoadError, match=r"observation matrices are \[2, 32, 16\] in the policy but \[2, 16, 16\]"):
        load_policy(path, other)
    planar = load_config(None, ["mdp.planar=true"])
    with pytest.raises(PolicyLoadError, match="mdp.planar is False in the policy but True"):
        load_policy(path, planar)
    # spec says 7 actions but the network returns 5
    _write(tmp_path, cfg, _tiny_net(5), _spec(cfg))
    with pytest.raises(PolicyLoadError, match=r"shape \(5,\).*needs \(7,\)"):
        load_policy(path, cfg)


def test_greedy_does_not_go_back_where_it_has_been():
    cfg = Config()
    pol = GreedyPolicy(cfg)
    pmap = PointMap(cfg.perception.delta_ob_m)
    pos = np.array([0.0, 0.0, -20.0])
    origin = pos.copy()
    path = [pos.copy()]
    for t in range(6):
        ctx = DecisionContext(pmap, pos, origin, cfg.mdp.c_step_m, False, t)
        a = pol.act(_obs(cfg), ctx)
        assert a != A["hold"]
        pos = pos + cfg.mdp.c_step_m * pol.vectors[a]
        assert min(np.linalg.norm(p - pos) for p in path) > 1.0, f"step {t}: back to a visited spot"
        path.append(pos.copy())
    pol.reset()
    assert pol.visited == []


# -- ONNX (the companion's default runtime) ------------------------------------------------------------

def _onnx_model(n_actions: int, seed: int = 0) -> tuple[bytes, np.ndarray, np.ndarray]:
    """A real ONNX graph ``q = position @ W + b + mean(matrices)`` (built with the onnx package, no torch)."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(3, n_actions)).astype(np.float32)
    b = rng.normal(size=n_actions).astype(np.float32)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["position", "W"], ["pw"]), helper.make_node("Add", ["pw", "b"], ["lin"]),
         helper.make_node("ReduceMean", ["matrices", "axes"], ["mean4"], keepdims=1),
         helper.make_node("Reshape", ["mean4", "shape"], ["mean"]), helper.make_node("Add", ["lin", "mean"], ["q"])],
        "tiny", [helper.make_tensor_value_info("matrices", TensorProto.FLOAT, ["B", 2, 32, 16]),
                 helper.make_tensor_value_info("position", TensorProto.FLOAT, ["B", 3])],
        [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["B", n_actions])],
        [numpy_helper.from_array(w, "W"), numpy_helper.from_array(b, "b"),
         numpy_helper.from_array(np.array([1, 2, 3], np.int64), "axes"),
         numpy_helper.from_array(np.array([-1, 1], np.int64), "shape")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 10
    onnx.checker.check_model(model)
    return model.SerializeToString(), w, b


def _write_onnx(tmp_path, cfg, n_actions=7, spec=None, name="net"):
    data, w, b = _onnx_model(n_actions)
    (tmp_path / f"{name}.onnx").write_bytes(data)
    (tmp_path / f"{name}.json").write_text(json.dumps(spec or _spec(cfg, onnx=f"{name}.onnx")))
    return tmp_path / f"{name}.onnx", w, b


def test_onnx_policy_acts_on_argmax_q(tmp_path):
    pytest.importorskip("onnxruntime")
    cfg = Config()
    path, w, b = _write_onnx(tmp_path, cfg)
    pol = load_policy(str(path), cfg)
    assert isinstance(pol, Policy) and pol.runtime == "onnxruntime" and pol.name == "net"
    rng = np.random.default_rng(1)
    for _ in range(20):
        obs = {"matrices": rng.random((2, 32, 16)).astype(np.float32), "position": rng.normal(size=3).astype(np.float32)}
        q = obs["position"].astype(np.float64) @ w + b + obs["matrices"].mean()
        np.testing.assert_allclose(pol.q_values(obs), q, atol=1e-5)
        assert pol.act(obs) == int(np.argmax(q))
        assert pol.preference(obs) == [int(a) for a in np.argsort(-q, kind="stable")]


def test_a_stem_or_json_prefers_onnx_and_falls_back_to_torchscript(tmp_path):
    pytest.importorskip("onnxruntime")
    cfg = Config()
    _write(tmp_path, cfg, _tiny_net(7), _spec(cfg))
    assert load_policy(str(tmp_path / "net"), cfg).runtime == "torchscript"           # only net.ts there
    _write_onnx(tmp_path, cfg, spec=_spec(cfg, onnx="net.onnx"))
    for given in ("net", "net.json"):
        assert load_policy(str(tmp_path / given), cfg).runtime == "onnxruntime"
    assert load_policy(str(tmp_path / "net.ts"), cfg).runtime == "torchscript"        # an explicit file wins
    # without onnxruntime the same stem loads the TorchScript model; with neither runtime, the error names the extras
    script = textwrap.dedent(f"""
        import sys
        sys.modules["onnxruntime"] = None                       # as if it were not installed
        from mission.config import Config
        from mission.decision.runtimes import PolicyLoadError, load_policy
        print(load_policy({str(tmp_path / "net")!r}, Config()).runtime)
        sys.modules["torch"] = None
        try:
            load_policy({str(tmp_path / "net.json")!r}, Config())
        except PolicyLoadError as e:
            print(e)
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    first, second = out.stdout.strip().splitlines()
    assert first == "torchscript"
    assert "net.onnx needs onnxruntime" in second and 'aerolidar[companion]' in second
    assert "net.ts needs torch" in second and 'aerolidar[companion-torch]' in second


def test_the_onnx_path_never_imports_torch(tmp_path):
    pytest.importorskip("onnxruntime")
    cfg = Config()
    _write(tmp_path, cfg, _tiny_net(7), _spec(cfg))
    _write_onnx(tmp_path, cfg, spec=_spec(cfg, onnx="net.onnx"))
    script = textwrap.dedent(f"""
        import sys
        import numpy as np
        from mission.config import Config
        from mission.decision.runtimes import load_policy
        pol = load_policy({str(tmp_path / "net")!r}, Config())
        pol.act({{"matrices": np.zeros((2, 32, 16), np.float32), "position": np.ones(3, np.float32)}})
        print(pol.runtime, "torch" in sys.modules, "onnxruntime" in sys.modules)
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["onnxruntime", "False", "True"]


def test_bad_onnx_files_are_refused_with_a_clear_message(tmp_path):
    pytest.importorskip("onnxruntime")
    cfg = Config()
    with pytest.raises(PolicyLoadError, match="absent.onnx not found"):
        load_policy(str(tmp_path / "absent.onnx"), cfg)
    path, _, _ = _write_onnx(tmp_path, cfg)
    good = path.read_bytes()
    path.write_bytes(good[: len(good) // 2])                 # truncated copy
    with pytest.raises(PolicyLoadError, match="net.onnx is not a readable ONNX model"):
        load_policy(str(path), cfg)
    path.write_bytes(b"\x08\x07garbage" * 40)
    with pytest.raises(PolicyLoadError, match="not a readable ONNX model"):
        load_policy(str(path), cfg)
    path.write_bytes(good)
    other = load_config(None, ["perception.n_rows=16"])
    with pytest.raises(PolicyLoadError, match=r"observation matrices are \[2, 32, 16\] in the policy but \[2, 16, 16\]"):
        load_policy(str(path), other)
    with pytest.raises(PolicyLoadError, match="mdp.c_step_m is 5.0 in the policy but 2.0"):
        load_policy(str(tmp_path / "net"), load_config(None, ["mdp.c_step_m=2"]))
    (tmp_path / "net.json").unlink()
    with pytest.raises(PolicyLoadError, match="net.json not found"):
        load_policy(str(path), cfg)
    _write_onnx(tmp_path, cfg, n_actions=5)                  # spec says 7 actions, the model returns 5
    with pytest.raises(PolicyLoadError, match=r"shape \(5,\).*needs \(7,\)"):
        load_policy(str(path), cfg)
    (tmp_path / "net.onnx").unlink()
    with pytest.raises(PolicyLoadError, match=r"no exported model beside net.json \(expected net.onnx or net.ts"):
        load_policy(str(tmp_path / "net.json"), cfg)


def test_bundled_onnx_policy_chooses_the_bundled_torchscript_actions():
    """policy/pretrained/default.onnx (the demo's and fly's default) is default.ts's network, exported to ONNX."""
    pytest.importorskip("onnxruntime")
    import pathlib
    stem = pathlib.Path(__file__).resolve().parent.parent / "policy" / "pretrained" / "default"
    assert stem.with_suffix(".onnx").stat().st_size <= 2 * 1024 * 1024
    from mission.decision.runtimes import example_observation, observation_for
    cfg, _ = observation_for(str(stem), load_config(None))      # the explorer's grids and shield, as `fly` does
    onnx_pol, ts_pol = load_policy(str(stem), cfg), load_policy(str(stem.with_suffix(".ts")), cfg)
    assert (onnx_pol.runtime, ts_pol.runtime) == ("onnxruntime", "torchscript")
    rng = np.random.default_rng(0)
    for _ in range(200):
        obs = example_observation(cfg, rng)
        obs["matrices"] *= rng.uniform(0, 1)
        q_onnx, q_ts = onnx_pol.q_values(obs), ts_pol.q_values(obs)
        np.testing.assert_allclose(q_onnx, q_ts, rtol=1e-5, atol=1e-5)
        assert onnx_pol.act(obs) == ts_pol.act(obs)
