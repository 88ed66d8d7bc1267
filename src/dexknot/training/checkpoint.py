"""Policy checkpoints without pickle: safetensors weights + JSON config + JSON normaliser stats.

A checkpoint is a folder, written atomically (temp folder, then rename):

- ``model.safetensors``: the state dict (network weights, normaliser buffers, joint limits).
- ``config.json``: ``{"format_version": 1, "policy": DiffusionPolicyConfig.to_dict(), "metadata": {...}}``.
- ``normalizer.json``: the normaliser statistics and joint limits, for people and tools
  that read them without torch; on load it must agree with the weights file.

Loading rebuilds the module from the config and reads the tensors with
``safetensors`` (no ``torch.load``, so no code runs from the file).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from dexknot.core.errors import CheckpointError
from dexknot.io.atomic import atomic_directory
from dexknot.policy.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig, PolicyConfigError

FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
NORMALIZER_FILE = "normalizer.json"


def _json_dump(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def save_policy(policy: DiffusionPolicy, path: str | Path, metadata: Mapping[str, Any] | None = None) -> Path:
    """Write ``policy`` (pass the EMA copy for export) to the folder ``path``; returns ``path``.

    ``metadata``: JSON-serialisable extras (method name, training step, git revision).
    """
    path = Path(path)
    state = {name: tensor.detach().to("cpu").contiguous() for name, tensor in policy.state_dict().items()}
    with atomic_directory(path) as tmp:
        save_file(state, str(tmp / WEIGHTS_FILE), metadata={"format_version": str(FORMAT_VERSION)})
        _json_dump(tmp / CONFIG_FILE, {"format_version": FORMAT_VERSION, "policy": policy.config.to_dict(),
                                       "metadata": dict(metadata or {})})
        _json_dump(tmp / NORMALIZER_FILE, {"stats": policy.normalizer.stats(),
                                           "joint_limits": policy.joint_limits.tolist()})
    return path


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise CheckpointError(f"{path}: missing")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise CheckpointError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: expected a JSON object")
    return data


def read_config(path: str | Path) -> tuple[DiffusionPolicyConfig, dict[str, Any]]:
    """The policy config and the metadata of the checkpoint folder ``path``."""
    config_path = Path(path) / CONFIG_FILE
    data = _read_json(config_path)
    if data.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{config_path}: field 'format_version' is {data.get('format_version')!r}, "
                              f"expected {FORMAT_VERSION}")
    if not isinstance(data.get("policy"), dict):
        raise CheckpointError(f"{config_path}: field 'policy' must be an object")
    try:
        config = DiffusionPolicyConfig.from_dict(data["policy"], source=str(config_path))
    except PolicyConfigError as error:
        raise CheckpointError(str(error)) from None
    return config, dict(data.get("metadata", {}))


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> DiffusionPolicy:
    """Rebuild the policy saved in the folder ``path``, in eval mode, on ``device``."""
    path = Path(path)
    config, _ = read_config(path)
    weights_path = path / WEIGHTS_FILE
    if not weights_path.is_file():
        raise CheckpointError(f"{weights_path}: missing")
    try:
        state = load_file(str(weights_path), device=str(device))
    except (SafetensorError, OSError) as error:
        raise CheckpointError(f"{weights_path}: not a readable safetensors file ({error})") from None
    limits = state.get("joint_limits")
    if limits is None:
        raise CheckpointError(f"{weights_path}: tensor 'joint_limits' missing")
    policy = DiffusionPolicy(config, limits.cpu().numpy())
    result = policy.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise CheckpointError(f"{weights_path}: does not match {path / CONFIG_FILE}: missing tensors "
                              f"{result.missing_keys[:5]}, unexpected tensors {result.unexpected_keys[:5]}")
    _check_normalizer_json(path / NORMALIZER_FILE, policy)
    return policy.to(device).eval()


def _check_normalizer_json(path: Path, policy: DiffusionPolicy) -> None:
    data = _read_json(path)
    stats = data.get("stats")
    if not isinstance(stats, dict) or set(stats) != set(policy.normalizer.fields):
        raise CheckpointError(f"{path}: field 'stats' must have the fields {sorted(policy.normalizer.fields)}")
    for name, norm in policy.normalizer.fields.items():
        for key in ("min", "max"):
            value = stats[name].get(key) if isinstance(stats[name], dict) else None
            if not _same(value, getattr(norm, key)):
                raise CheckpointError(f"{path}: field stats[{name!r}][{key!r}] disagrees with {WEIGHTS_FILE}")
    if not _same(data.get("joint_limits"), policy.joint_limits):
        raise CheckpointError(f"{path}: field 'joint_limits' disagrees with {WEIGHTS_FILE}")


def _same(value: Any, tensor: torch.Tensor) -> bool:
    try:
        array = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError):
        return False
    expected = tensor.cpu().numpy()
    return array.shape == expected.shape and np.allclose(array, expected, rtol=1e-6, atol=1e-7)
