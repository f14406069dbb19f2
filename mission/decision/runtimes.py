"""Runtime policies behind :class:`mission.decision.interface.Policy`, and the loader of exported networks.

* ``random`` — the paper's random walk: every step a uniformly random action (seeded).
* ``greedy`` — one-step lookahead over what the drone has observed: for each move it scores the
  target by how little of the map lies around it (novelty), discounted like the reward by the
  target's distance from the origin, minus the times it has been there already, and skips moves
  whose corridor holds an observed point.
* ``nbv`` — next-best-view with information gain (:mod:`mission.decision.nbv`).
* an exported network (``aerolidar export``, see ``policy/files.py``): ``NAME.onnx`` (ONNX, inputs
  ``matrices`` (B,2,n,m) and ``position`` (B,3), plus ``grids`` (B,6,G,G) for an explorer policy, output Q
  (B,A); run by onnxruntime on one thread) and/or ``NAME.ts`` (TorchScript, ``forward(matrices, position[,
  grids]) -> Q``; run by torch), with ``NAME.json`` beside
  them. Given ``NAME.onnx`` or ``NAME.ts`` that file is loaded; given the stem ``NAME`` or ``NAME.json``
  the ONNX model is preferred when onnxruntime is installed (the ``companion`` extra), else TorchScript
  when torch is (``companion-torch``). The spec must match the config's observation shape, action set
  and perception/MDP settings, or :class:`PolicyLoadError` names what differs. ``onnxruntime`` or
  ``torch`` is imported only when such a file is loaded, and only the one that runs it.

Every policy also has ``preference(obs, context) -> list[int]``: its actions best first, which the
safety layer uses to pick the best safe replacement.
"""
from __future__ import annotations

import json
import math
import pathlib
import warnings

import numpy as np

from mission.actions import action_names, action_vectors
from mission.config import Config
from mission.decision.interface import DecisionContext, Policy

POLICY_FORMAT, POLICY_VERSION = "aerolidar-policy", 1
BUILTIN = ("random", "greedy", "nbv")


class PolicyLoadError(ValueError):
    """A policy file is missing, corrupt, or was trained for a different observation/action/MDP."""


class RandomWalkPolicy:
    """Uniformly random actions (the paper's random-walk baseline)."""

    def __init__(self, n_actions: int, seed: int | None = 0):
        self.name, self.n_actions = "random", int(n_actions)
        self._seed = seed
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(self._seed if seed is None else seed)

    def preference(self, obs: dict[str, np.ndarray], context: DecisionContext | None = None) -> list[int]:
        return [int(a) for a in self.rng.permutation(self.n_actions)]

    def act(self, obs: dict[str, np.ndarray], context: DecisionContext | None = None) -> int:
        return self.preference(obs, context)[0]


class GreedyPolicy:
    """One-step lookahead on the observed map (see the module docstring).

    With a :class:`DecisionContext` it scores targets on the map O_t; without one it uses the
    observation alone (the move whose direction shows the least density and no near surface).
    """

    def __init__(self, cfg: Config):
        self.name = "greedy"
        self.cfg = cfg
        self.planar = cfg.mdp.planar
        self.vectors = action_vectors(self.planar)
        self.hold = action_names(self.planar).index("hold")
        self.visited: list[np.ndarray] = []

    def reset(self, seed: int | None = None) -> None:
        self.visited = []

    def scores(self, obs: dict[str, np.ndarray], context: DecisionContext | None = None) -> np.ndarray:
        """(A,) score of each action (higher is better; blocked moves −inf, hold a low constant)."""
        out = np.full(len(self.vectors), -np.inf)
        out[self.hold] = -1e9
        rw = self.cfg.reward
        if context is not None:
            from mission.perception import points_within
            from mission.perception.shield import corridor_blocked
            pos = np.asarray(context.position_ned, dtype=np.float64)
            origin = np.asarray(context.origin_ned, dtype=np.float64)
            c_step = float(context.c_step_m)
            look = 0.5 * self.cfg.perception.c_range_m
            near = points_within(context.map, pos, c_step + 3.0) if len(context.map) else np.zeros((0, 3))
            if not self.visited or min(np.linalg.norm(v - pos) for v in self.visited) > 0.25 * c_step:
                self.visited.append(pos.copy())
            visited = np.array(self.visited)
            for a, vec in enumerate(self.vectors):
                if a == self.hold:
                    continue
                if corridor_blocked(near, pos, vec, c_step):
                    continue
                target = pos + vec * c_step
                count = len(points_within(context.map, target, look)) if len(context.map) else 0
                discount = rw.xi ** (-np.linalg.norm(target - origin) / rw.delta_td_m)
                revisits = int(np.sum(np.linalg.norm(visited - target, axis=1) < 0.5 * c_step))
                out[a] = discount / (1.0 + count) - revisits       # never go back while new ground is open
            return out
        mats = np.asarray(obs["matrices"], dtype=np.float64)
        density, closeness = mats[0], mats[1]
        n, m = density.shape
        u = -math.pi + (np.arange(n) + 0.5) * 2 * math.pi / n
        sin_el = (-2 + (np.arange(m) + 0.5) * 4 / m) / 2
        cos_el = np.sqrt(np.clip(1 - sin_el ** 2, 0, 1))
        dirs = np.stack(np.broadcast_arrays(np.cos(u)[:, None] * cos_el, np.sin(u)[:, None] * cos_el,
                                            np.broadcast_to(sin_el, (n, m))), axis=-1)   # (n, m, 3) N, E, up
        c_range = self.cfg.perception.c_range_m
        for a, vec in enumerate(self.vectors):
            if a == self.hold:
                continue
            v_neu = np.array([vec[0], vec[1], -vec[2]])
            cos_t = dirs @ v_neu
            cone = cos_t > math.cos(math.radians(60))
            if not cone.any():
                continue
            r = closeness * c_range                      # nearest observed point of each cell
            sin_t = np.sqrt(np.clip(1 - cos_t ** 2, 0, 1))
            ahead = (closeness < 1.0) & (cos_t > 0) & (r * cos_t <= self.cfg.mdp.c_step_m + 2.0) & (r * sin_t <= 2.0)
            if ahead.any():
                continue
            out[a] = 1.0 - density[cone].mean()
        return out

    def preference(self, obs: dict[str, np.ndarray], context: DecisionContext | None = None) -> list[int]:
        s = self.scores(obs, context)
        return [int(a) for a in sorted(range(len(s)), key=lambda a: (-s[a], a))]

    def act(self, obs: dict[str, np.ndarray], context: DecisionContext | None = None) -> int:
        return self.preference(obs, context)[0]


class _QPolicy:
    """An exported Q-network: the action is the argmax of its Q-values (ties: the lower action)."""

    runtime = ""

    def reset(self, seed: int | None = None) -> None:
        pass

    def q_values(self, obs: dict[str, np.ndarray]) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError

    def preference(self, obs: dict[str, np.ndarray], context: DecisionContext | None = None) -> list[int]:
        """Actions by Q, best first; with the move shield (``obs["allowed"]``) the allowed ones first."""
        from mission.perception.shield import shielded_order
        return shielded_order(self.q_values(obs), obs.get("allowed"))

    def act(self, obs: dict[str, np.ndarray], context: DecisionContext | None = None) -> int:
        return self.preference(obs, context)[0]


class TorchScriptPolicy(_QPolicy):
    """An exported TorchScript Q-network run by torch."""

    runtime = "torchscript"

    def __init__(self, module, spec: dict, name: str):
        self.module, self.spec, self.name = module, spec, name

    def q_values(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """(A,) Q-values of one observation."""
        import torch
        args = [torch.as_tensor(np.asarray(obs[k], dtype=np.float32)).unsqueeze(0) for k in _inputs(self.spec)]
        with torch.no_grad():
            return self.module(*args).numpy()[0].astype(np.float64)


class OnnxPolicy(_QPolicy):
    """An exported ONNX Q-network run by an ``onnxruntime.InferenceSession`` (CPU, one thread)."""

    runtime = "onnxruntime"

    def __init__(self, session, spec: dict, name: str):
        self.session, self.spec, self.name = session, spec, name
        inputs = [i.name for i in session.get_inputs()]
        self._keys = _inputs(spec)
        wanted = list(spec.get("onnx_inputs") or self._keys)
        self._inputs = wanted if set(wanted) <= set(inputs) else inputs[:len(self._keys)]
        self._output = session.get_outputs()[0].name

    def q_values(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """(A,) Q-values of one observation."""
        feed = {name: np.asarray(obs[k], dtype=np.float32)[None] for name, k in zip(self._inputs, self._keys)}
        q = self.session.run([self._output], feed)[0]
        return np.asarray(q)[0].astype(np.float64)


def _inputs(spec: dict) -> tuple[str, ...]:
    """The observation keys a network reads, in its input order (grids only for an explorer policy)."""
    return ("matrices", "position", "grids") if "grids" in (spec.get("observation") or {}) else ("matrices", "position")


EXPLORER_KEYS = ("grid_cells", "cell_m", "coarse_factor", "column_m", "height_scale_m", "visits_full")


def explorer_spec(cfg: Config) -> dict:
    """The explorer settings an explorer policy's spec records (those that shape ``obs["grids"]``)."""
    return {k: getattr(cfg.explorer, k) for k in EXPLORER_KEYS}


def example_observation(cfg: Config, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
    """An observation of the keys and shapes ``cfg`` builds (:class:`mission.perception.Observer`): zeros, or
    with ``rng`` random matrices in [0, 1), a position ~ N(0, 30 m) and grids in [−2, 1]; every move allowed.
    For checking and timing a policy without a flight."""
    p = cfg.perception
    obs = {"matrices": np.zeros((2, p.n_rows, p.m_cols), np.float32), "position": np.zeros(3, np.float32)}
    if rng is not None:
        obs = {"matrices": rng.random((2, p.n_rows, p.m_cols), dtype=np.float32),
               "position": rng.normal(0, 30, 3).astype(np.float32)}
    if cfg.explorer.enabled:
        from mission.perception.explorer import grid_shape
        shape = grid_shape(cfg.explorer)
        obs["grids"] = np.zeros(shape, np.float32) if rng is None else rng.uniform(-2, 1, shape).astype(np.float32)
    if cfg.explorer.shield:
        obs["allowed"] = np.ones(len(action_names(cfg.mdp.planar)), np.float32)
    return obs


def observation_for(policy: str, cfg: Config) -> tuple[Config, str | None]:
    """The config whose observation ``policy`` (a name; a stem, .json, .onnx, .ts or .pt file) reads: ``cfg``
    itself, or, when the policy file reads the explorer grids and ``cfg`` does not build them, ``cfg`` with
    the explorer observation the policy was trained with (the grid settings of its spec, ``explorer.shield``
    and ``explorer.view_gain`` of its training config) and a line saying so.

    A policy file thus flies with the default config as it was trained (the bundled explorer policy does);
    a config that enables the explorer itself is used as it is. Unreadable files are left to
    :func:`load_policy` to report."""
    if policy in BUILTIN or cfg.explorer.enabled:
        return cfg, None
    path = spec_path(policy)
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError):
        return cfg, None
    if not isinstance(meta, dict) or "grids" not in (meta.get("observation") or {}):
        return cfg, None
    from mission.config import build_config
    data = cfg.to_dict()
    spec_ex = meta.get("explorer") or {}
    trained = (meta.get("config") or {}).get("explorer") or {}
    shield, view_gain = bool(trained.get("shield", False)), bool(trained.get("view_gain", False))
    data["explorer"].update({k: spec_ex[k] for k in EXPLORER_KEYS if k in spec_ex}, enabled=True, shield=shield,
                            view_gain=view_gain)
    on = ["explorer.enabled"] + ["explorer.shield"] * shield + ["explorer.view_gain"] * view_gain
    note = f"{path.name} reads the explorer observation: {', '.join(on)} on, grid settings from its spec"
    return build_config(data, source=f"{cfg.source} + {path.name}'s observation"), note


def _same(a, b) -> bool:
    if isinstance(b, float) and isinstance(a, (int, float)) and not isinstance(a, bool):
        return abs(a - b) <= 1e-9 * max(1.0, abs(b))
    return a == b


def check_policy_spec(spec: dict, cfg: Config, source: str) -> None:
    """Raise :class:`PolicyLoadError` unless the JSON ``spec`` fits ``cfg`` (names every mismatch)."""
    if not isinstance(spec, dict) or spec.get("format") != POLICY_FORMAT:
        fmt = spec.get("format") if isinstance(spec, dict) else None
        raise PolicyLoadError(f"{source}: not an aerolidar policy spec (format {fmt!r})")
    if spec.get("version") != POLICY_VERSION:
        raise PolicyLoadError(f"{source}: spec version {spec.get('version')!r}, this aerolidar reads {POLICY_VERSION}")
    p = cfg.perception
    problems = []
    want_obs = [2, p.n_rows, p.m_cols]
    got_obs = (spec.get("observation") or {}).get("matrices")
    if got_obs != want_obs:
        problems.append(f"observation matrices are {got_obs} in the policy but {want_obs} in the config")
    want = {"perception": {"delta_ob_m": p.delta_ob_m, "c_range_m": p.c_range_m, "n_rows": p.n_rows, "m_cols": p.m_cols},
            "mdp": {"c_step_m": cfg.mdp.c_step_m, "planar": cfg.mdp.planar}}
    for section, keys in want.items():
        for k, v in keys.items():
            got = (spec.get(section) or {}).get(k)
            if not _same(got, v):
                problems.append(f"{section}.{k} is {got!r} in the policy but {v!r} in the config")
    got_grids = (spec.get("observation") or {}).get("grids")
    if got_grids is not None and not cfg.explorer.enabled:
        problems.append("the policy reads the explorer grids but explorer.enabled is false in the config "
                        "(use --config configs/explorer.yaml or --set explorer.enabled=true)")
    elif got_grids is not None:
        from mission.perception.explorer import grid_shape
        if list(got_grids) != list(grid_shape(cfg.explorer)):
            problems.append(f"the policy reads grids of shape {list(got_grids)} but the config builds "
                            f"{list(grid_shape(cfg.explorer))} (explorer.view_gain adds 3 channels)")
        want_ex = explorer_spec(cfg)
        for k, v in want_ex.items():
            got = (spec.get("explorer") or {}).get(k)
            if not _same(got, v):
                problems.append(f"explorer.{k} is {got!r} in the policy but {v!r} in the config")
    names = list(action_names(cfg.mdp.planar))
    if spec.get("actions") != names:
        problems.append(f"actions are {spec.get('actions')} in the policy but {names} in the config")
    if problems:
        raise PolicyLoadError(f"{source} does not match this config: " + "; ".join(problems))


RUNTIMES = {".onnx": ("onnxruntime", "companion"), ".ts": ("torch", "companion-torch")}


def _importable(module: str) -> bool:
    import importlib.util
    return importlib.util.find_spec(module) is not None


def _first_line(e: Exception) -> str:
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__


def spec_path(policy: str) -> pathlib.Path:
    """The JSON spec of the policy named ``policy``: ``NAME.json`` for ``NAME``, ``NAME.json``, ``NAME.onnx``,
    ``NAME.ts`` or ``NAME.pt`` (a training run's ``policy.pt`` has its ``policy.json`` beside it too)."""
    path = pathlib.Path(policy)
    return path.with_suffix(".json") if path.suffix in (".pt", ".json", *RUNTIMES) else path.with_name(path.name + ".json")


def _resolve(spec: str) -> pathlib.Path:
    """The model file that ``spec`` (``NAME.onnx``, ``NAME.ts``, ``NAME.json`` or the stem ``NAME``) means."""
    path = pathlib.Path(spec)
    if path.suffix in RUNTIMES:
        if not path.is_file():
            raise PolicyLoadError(f"policy file {path} not found")
        return path
    stem = path.with_suffix("") if path.suffix == ".json" else path
    found = [stem.with_name(stem.name + sfx) for sfx in RUNTIMES if stem.with_name(stem.name + sfx).is_file()]
    if not found:
        if path.suffix == ".json" or spec_path(spec).is_file():
            raise PolicyLoadError(f"policy {spec!r}: no exported model beside {stem.name}.json "
                                  f"(expected {stem.name}.onnx or {stem.name}.ts, made by `aerolidar export`)")
        raise PolicyLoadError(f"policy {spec!r}: not one of {', '.join(BUILTIN)} and not an exported "
                              f"network NAME.onnx / NAME.ts (export one with `aerolidar export`)")
    for model in found:                                   # ONNX first, then TorchScript
        if _importable(RUNTIMES[model.suffix][0]):
            return model
    names = " or ".join(f"{m.name} needs {RUNTIMES[m.suffix][0]} (pip install \"aerolidar[{RUNTIMES[m.suffix][1]}]\")"
                        for m in found)
    raise PolicyLoadError(f"policy {spec!r}: no runtime for the exported network installed: {names}")


def _onnx_session(path: pathlib.Path, threads: int):
    try:
        import onnxruntime as ort
    except ImportError:
        raise PolicyLoadError(f"policy {path}: an ONNX model needs onnxruntime "
                              f"(pip install \"aerolidar[companion]\")") from None
    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3                           # errors only: no warnings on the flight console
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - InvalidProtobuf, Fail, ...: the file is unusable
        raise PolicyLoadError(f"policy file {path} is not a readable ONNX model: {_first_line(e)}") from None


def _torchscript_module(path: pathlib.Path, threads: int | None):
    try:
        import torch
    except ImportError:
        raise PolicyLoadError(f"policy {path}: a TorchScript network needs torch "
                              f"(pip install \"aerolidar[companion-torch]\")") from None
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(str(path), map_location="cpu")
        module.eval()
    except Exception as e:  # noqa: BLE001 - any failure to deserialise means the file is unusable
        raise PolicyLoadError(f"policy file {path} is not a readable TorchScript module: {_first_line(e)}") from None
    return module


def load_policy(spec: str, cfg: Config, seed: int | None = 0, torch_threads: int | None = 1) -> Policy:
    """``"random"``, ``"greedy"``, ``"nbv"`` or an exported network → a :class:`Policy`.

    A network is ``NAME.onnx`` (onnxruntime), ``NAME.ts`` (torch), or ``NAME`` / ``NAME.json``: the ONNX
    model when onnxruntime is importable, else the TorchScript one when torch is; ``NAME.json`` must be
    beside it and match ``cfg``.

    ``torch_threads``: threads of the runtime. ONNX Runtime gets that many intra-op threads (one when
    ``None``); torch gets ``torch.set_num_threads`` (process-wide; ``None`` leaves torch's setting alone).
    One thread is what the controller wants: a small Q-network answers in well under a millisecond, where
    a default thread pool on a busy companion computer takes 100 ms.
    """
    if spec == "random":
        return RandomWalkPolicy(len(action_names(cfg.mdp.planar)), seed)
    if spec == "greedy":
        return GreedyPolicy(cfg)
    if spec == "nbv":
        from mission.decision.nbv import NextBestViewPolicy
        return NextBestViewPolicy(cfg)
    path = _resolve(spec)
    js = spec_path(str(path))
    if not js.is_file():
        raise PolicyLoadError(f"policy spec {js} not found (an exported policy is {path.name} with {js.name} beside it)")
    try:
        meta = json.loads(js.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PolicyLoadError(f"{js}: not valid JSON: {e}") from None
    check_policy_spec(meta, cfg, str(js))
    if path.suffix == ".onnx":
        pol: _QPolicy = OnnxPolicy(_onnx_session(path, 1 if torch_threads is None else int(torch_threads)), meta, path.stem)
    else:
        pol = TorchScriptPolicy(_torchscript_module(path, torch_threads), meta, path.stem)
    n_actions = len(action_names(cfg.mdp.planar))
    try:
        q = pol.q_values(example_observation(cfg))
    except Exception as e:  # noqa: BLE001
        raise PolicyLoadError(f"policy {path} fails on an observation of shape (2, {cfg.perception.n_rows}, "
                              f"{cfg.perception.m_cols}): {_first_line(e)}") from None
    if q.shape != (n_actions,) or not np.all(np.isfinite(q)):
        raise PolicyLoadError(f"policy {path} returns Q-values of shape {q.shape} (finite: "
                              f"{bool(np.all(np.isfinite(q)))}), the config needs ({n_actions},)")
    return pol
