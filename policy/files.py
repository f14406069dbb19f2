"""Policy files: weights + a JSON spec, loaded without executing code; ONNX and TorchScript export for the drone.

A trained policy is two files with one stem::

    policy.pt     state_dict of the QNetwork        (torch.load(weights_only=True): tensors only)
    policy.json   {"format": "aerolidar-policy", "version": 1, "network": {...}, "observation": {...},
                   "actions": [...], "perception": {...}, "mdp": {...}, "config": {...}}

An exported policy for the companion computer is ``NAME.onnx`` (ONNX, inputs ``matrices`` (B,2,n,m) and
``position`` (B,3), and ``grids`` (B,C,G,G) for an explorer policy, output ``q`` (B,A) Q-values; run by
onnxruntime) and/or ``NAME.ts`` (TorchScript, the same ``forward(matrices, position[, grids]) -> Q``, loaded
with ``torch.jit.load`` only), with the same JSON naming them: ``"onnx": "NAME.onnx"``, ``"torchscript": "NAME.ts"``.
:func:`check_spec` refuses a file whose observation or action spec differs from the config it is asked to run
under, naming each mismatching key.
"""
from __future__ import annotations

import json
import pathlib
import warnings

import numpy as np
import torch

from mission.actions import action_names
from mission.config import Config
from mission.decision.runtimes import PolicyLoadError, check_policy_spec, spec_path
from mission.perception.shield import shielded_order
from policy.networks import NetworkSpec, QNetwork, make_network, obs_to_tensors

FORMAT, VERSION = "aerolidar-policy", 1


class PolicyFileError(PolicyLoadError):
    """A policy file is missing, malformed or does not match the env/controller it should run in.

    A subclass of the controller's :class:`mission.decision.runtimes.PolicyLoadError`: both sides refuse the same files."""


def spec_for(cfg: Config, network: NetworkSpec) -> dict:
    """The JSON spec of a policy trained under ``cfg`` with ``network``."""
    from mission.decision.runtimes import explorer_spec
    p = cfg.perception
    spec = {"format": FORMAT, "version": VERSION, "network": network.to_dict(),
            "observation": {"matrices": [2, p.n_rows, p.m_cols], "position": [3],
                            "position_frame": "NED metres from the mission origin"},
            "actions": list(action_names(cfg.mdp.planar)),
            "perception": {"delta_ob_m": p.delta_ob_m, "c_range_m": p.c_range_m,
                           "n_rows": p.n_rows, "m_cols": p.m_cols},
            "mdp": {"c_step_m": cfg.mdp.c_step_m, "planar": cfg.mdp.planar},
            "config": cfg.to_dict()}
    if network.grid_channels:
        spec["observation"]["grids"] = [network.grid_channels, network.grid_cells, network.grid_cells]
        spec["explorer"] = explorer_spec(cfg)
    return spec


def check_spec(spec: dict, cfg: Config, source: str = "policy") -> None:
    """Raise :class:`PolicyFileError` unless ``spec`` fits ``cfg`` (same matrices, actions, δ_ob, C_range, C_step).

    The very check the controller runs (:func:`mission.decision.runtimes.check_policy_spec`), so a file that
    trains or evaluates here flies there and vice versa.
    """
    try:
        check_policy_spec(spec, cfg, source)
    except PolicyLoadError as e:
        raise PolicyFileError(str(e)) from None


def save_policy(stem: str | pathlib.Path, q_net: QNetwork, cfg: Config) -> pathlib.Path:
    """Write ``stem.pt`` (weights) and ``stem.json`` (spec); returns the .json path."""
    stem = pathlib.Path(stem).with_suffix("")
    torch.save(q_net.state_dict(), stem.with_suffix(".pt"))
    spec = spec_for(cfg, q_net.spec)
    spec["weights"] = stem.with_suffix(".pt").name
    stem.with_suffix(".json").write_text(json.dumps(spec, indent=2))
    return stem.with_suffix(".json")


def read_spec(path: str | pathlib.Path) -> dict:
    """The JSON spec beside a policy file (``x.pt``, ``x.ts``, ``x.onnx``, ``x.json`` or the stem ``x``)."""
    js = spec_path(str(path))
    if not js.is_file():
        raise PolicyFileError(f"policy spec {js} not found (a policy is NAME.pt or NAME.ts with NAME.json beside it)")
    try:
        spec = json.loads(js.read_text())
    except json.JSONDecodeError as e:
        raise PolicyFileError(f"{js}: not valid JSON: {e}") from None
    if not isinstance(spec, dict) or spec.get("format") != FORMAT:
        raise PolicyFileError(f"{js}: not an aerolidar policy spec")
    spec["_path"] = str(js)
    return spec


def load_q_network(path: str | pathlib.Path, cfg: Config | None = None) -> tuple[QNetwork, dict]:
    """Rebuild the QNetwork of a saved policy (weights_only load); checks the spec against ``cfg`` if given."""
    spec = read_spec(path)
    if cfg is not None:
        check_spec(spec, cfg, spec["_path"])
    weights = pathlib.Path(spec["_path"]).with_name(spec.get("weights", pathlib.Path(spec["_path"]).stem + ".pt"))
    if not weights.is_file():
        raise PolicyFileError(f"weights {weights} not found")
    try:
        state = torch.load(weights, weights_only=True, map_location="cpu")
    except Exception as e:  # noqa: BLE001 - UnpicklingError, EOFError, zip errors: all mean "not our weights"
        raise PolicyFileError(f"{weights}: not a plain tensor file (refused to unpickle anything else): "
                              f"{str(e).splitlines()[0]}") from None
    try:
        net_spec = NetworkSpec.from_dict(spec["network"])
        net = make_network(net_spec)
        net.load_state_dict(state)
    except (KeyError, TypeError, RuntimeError, ValueError, AttributeError) as e:
        raise PolicyFileError(f"{weights}: weights do not fit the spec in {spec['_path']}: {e}") from None
    net.eval()
    return net, spec


ONNX_INPUTS, ONNX_OUTPUT, ONNX_OPSET = ("matrices", "position"), "q", 18


def _export_spec(spec: dict, **files: str) -> dict:
    """The JSON of an exported policy: the trained spec less its private keys, plus the files written."""
    out = {k: v for k, v in spec.items() if not k.startswith("_") and k not in ("weights", "torchscript", "onnx")}
    out.update(files)
    out["output"] = "Q-values (B, A); the action is their argmax"
    return out


def _write_torchscript(net: QNetwork, ts: pathlib.Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)    # TorchScript is what a torch companion loads
        torch.jit.script(net).save(str(ts))


def _write_onnx(net: QNetwork, onnx_path: pathlib.Path) -> None:
    """The Q-network as one self-contained ONNX file (opset 18, batch axis dynamic) via ``torch.onnx.export``.

    Uses the torch.export-based exporter (needs the ``onnx`` and ``onnxscript`` packages of the ``train``
    extra); the weights are stored inside the file, not as external data.
    """
    import logging
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as e:
        raise PolicyFileError(f"exporting to ONNX needs the onnx and onnxscript packages "
                              f"(pip install \"aerolidar[train]\"): {e}") from None
    s = net.spec
    args = (torch.zeros(1, 2, s.n_rows, s.m_cols), torch.zeros(1, 3))
    if s.grid_channels:
        args += (torch.zeros(1, s.grid_channels, s.grid_cells, s.grid_cells),)
    names = list(s.input_names)
    batch = torch.export.Dim("batch")
    quiet = [logging.getLogger(n) for n in ("torch.onnx", "torch.onnx._internal.exporter._registration")]
    levels = [lg.level for lg in quiet]
    for lg in quiet:
        lg.setLevel(logging.ERROR)                            # "torchvision is not installed" and the like
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(net, args, str(onnx_path), dynamo=True, input_names=names,
                              output_names=[ONNX_OUTPUT], opset_version=ONNX_OPSET, external_data=False,
                              dynamic_shapes={n: {0: batch} for n in names}, verbose=False)
    finally:
        for lg, lv in zip(quiet, levels):
            lg.setLevel(lv)


def export_policy(path: str | pathlib.Path, out_stem: str | pathlib.Path, onnx: bool = True,
                  torchscript: bool = True) -> dict[str, pathlib.Path]:
    """Export a saved policy for the companion: ``out_stem.onnx`` (ONNX Runtime), ``out_stem.ts`` (TorchScript)
    and the shared ``out_stem.json`` spec naming them (``"onnx"``, ``"torchscript"``).

    Returns ``{"onnx": ..., "torchscript": ..., "json": ...}`` for the files written. A file of a format
    not asked for is removed, so the folder never holds an export that the JSON does not describe.
    """
    net, spec = load_q_network(path)
    out_stem = pathlib.Path(out_stem).with_suffix("")
    out_stem.parent.mkdir(parents=True, exist_ok=True)
    written: dict[str, pathlib.Path] = {}
    files: dict = {}
    for kind, wanted, suffix, write in (("onnx", onnx, ".onnx", _write_onnx),
                                        ("torchscript", torchscript, ".ts", _write_torchscript)):
        target = out_stem.with_suffix(suffix)
        if not wanted:
            target.unlink(missing_ok=True)
            continue
        write(net, target)
        written[kind], files[kind] = target, target.name
    if "onnx" in files:
        files.update(onnx_inputs=list(net.spec.input_names), onnx_output=ONNX_OUTPUT, onnx_opset=ONNX_OPSET)
    js = out_stem.with_suffix(".json")
    js.write_text(json.dumps(_export_spec(spec, **files), indent=2))
    written["json"] = js
    return written


def export_torchscript(path: str | pathlib.Path, out_stem: str | pathlib.Path) -> pathlib.Path:
    """Export a saved policy to ``out_stem.ts`` + ``out_stem.json`` only; returns the .ts (see :func:`export_policy`)."""
    return export_policy(path, out_stem, onnx=False)["torchscript"]


class DQNPolicy:
    """A trained Q-network behind :class:`mission.decision.interface.Policy`: greedy (argmax Q) actions."""

    def __init__(self, net: torch.nn.Module, spec: dict, name: str = "dqn"):
        self.net, self.spec, self.name = net, spec, name

    @classmethod
    def load(cls, path: str | pathlib.Path, cfg: Config | None = None, name: str | None = None) -> "DQNPolicy":
        """Load ``NAME.pt``/``NAME.ts`` with its JSON; refuses a spec that does not match ``cfg``."""
        p = pathlib.Path(path)
        if p.suffix == ".ts":
            spec = read_spec(p)
            if cfg is not None:
                check_spec(spec, cfg, spec["_path"])
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", DeprecationWarning)
                    net = torch.jit.load(str(p), map_location="cpu")
            except Exception as e:  # noqa: BLE001
                raise PolicyFileError(f"{p}: not a readable TorchScript module: {str(e).splitlines()[0]}") from None
        else:
            net, spec = load_q_network(p, cfg)
        return cls(net, spec, name or p.stem)

    def reset(self, seed: int | None = None) -> None:
        pass

    def q_values(self, obs: dict) -> np.ndarray:
        """(A,) Q-values of one observation, or (B, A) for a batch."""
        reads = self.spec.get("observation") or {}
        keys = [k for k in ("matrices", "position", "grids") if k in reads or k != "grids"]
        with torch.no_grad():
            q = self.net(*obs_to_tensors({k: obs[k] for k in keys if k in obs})).numpy()
        return q[0] if np.ndim(obs["matrices"]) == 3 else q

    def preference(self, obs: dict, context=None) -> list[int]:
        """Actions best first (what the controller's safety layer picks a safe replacement from): with the
        move shield (``obs["allowed"]``) the allowed ones first (:func:`mission.perception.shield.shielded_order`)."""
        return shielded_order(self.q_values(obs), obs.get("allowed"))

    def act(self, obs: dict, context=None) -> int:
        return self.preference(obs, context)[0]
