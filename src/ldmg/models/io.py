"""Checkpoints: a directory with ``model.safetensors`` (the state dict) and ``config.json``
(the model kind, its typed config and free-form ``extra`` metadata). Loading never
unpickles anything.

``load_policy`` / ``load_classifier`` return eval-mode models with frozen parameters and a
``checkpoint`` attribute: dict(path=..., sha256=<of model.safetensors>, extra=...), where
``path`` is portable (:func:`checkpoint_name`: the package path of a shipped checkpoint,
never an absolute machine path) and the sha256 is what identifies the weights.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from ldmg.models.classifier import ClassifierConfig, NoisyChunkClassifier
from ldmg.models.config import from_dict, to_dict
from ldmg.models.policy import DiffusionPolicy, PolicyConfig

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
FORMAT_VERSION = 1
_KINDS: dict[str, tuple[type, type]] = {
    "policy": (PolicyConfig, DiffusionPolicy),
    "classifier": (ClassifierConfig, NoisyChunkClassifier),
}


def register_model_kind(kind: str, config_cls: type, model_cls: type) -> None:
    """Let :func:`save_checkpoint` / :func:`load_checkpoint` handle another model kind
    (a benchmark's own networks). Registering the same pair twice is a no-op; a different
    pair under a taken name raises ValueError."""
    have = _KINDS.get(kind)
    if have is not None and have != (config_cls, model_cls):
        raise ValueError(f"model kind {kind!r} is already registered for {have[0].__name__}")
    _KINDS[kind] = (config_cls, model_cls)


_CHECKPOINTS = Path(__file__).resolve().parent.parent / "assets" / "checkpoints"


def _kind_of(config: Any) -> str:
    for kind, (cfg_cls, _) in _KINDS.items():
        if isinstance(config, cfg_cls):
            return kind
    raise ValueError(f"config must be a PolicyConfig or ClassifierConfig, got {type(config)}")


def state_tensors(module: nn.Module) -> dict[str, torch.Tensor]:
    """The state dict as detached, contiguous CPU tensors (what safetensors stores)."""
    return {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}


def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically (temp file + rename)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def write_safetensors(path: Path, tensors: dict[str, torch.Tensor], meta: dict | None = None):
    """Write a safetensors file atomically (temp file + rename)."""
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    os.chmod(tmp, 0o644)  # safetensors creates the file private
    os.replace(tmp, path)


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(
    directory: str | Path, model: nn.Module, config: Any, extra: dict | None = None
) -> Path:
    """Save ``model`` (a DiffusionPolicy or NoisyChunkClassifier) with its ``config`` and
    JSON-serialisable ``extra`` metadata into ``directory`` (created). Returns the path."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    kind = _kind_of(config)
    write_safetensors(directory / WEIGHTS, state_tensors(model), {"kind": kind})
    write_json(
        directory / CONFIG,
        {
            "format_version": FORMAT_VERSION,
            "kind": kind,
            "config": to_dict(config),
            "extra": extra or {},
            "weights_sha256": file_sha256(directory / WEIGHTS),
        },
    )
    return directory


def load_weights(directory: str | Path, expected_sha256: str | None = None) -> dict:
    """The tensors of ``directory``'s weights file, checked against the sha256 recorded
    beside it (``config.json``'s ``weights_sha256``) when there is one. A missing, damaged or
    unreadable file raises ValueError naming it."""
    weights = Path(directory) / WEIGHTS
    if not weights.is_file():
        raise ValueError(f"checkpoint weights missing: {weights}")
    got = file_sha256(weights)
    if expected_sha256 is not None and got != expected_sha256:
        raise ValueError(
            f"checkpoint file damaged: {weights} has sha256 {got[:12]}..., "
            f"its config.json records {expected_sha256[:12]}..."
        )
    try:
        return load_file(str(weights))
    except Exception as e:  # safetensors raises its own error types
        raise ValueError(f"checkpoint file unreadable: {weights} ({e})") from None


def read_config(directory: str | Path) -> dict:
    """The parsed ``config.json`` of a checkpoint directory."""
    path = Path(directory) / CONFIG
    if not path.is_file():
        raise FileNotFoundError(f"no {CONFIG} in checkpoint directory {directory}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise ValueError(f"checkpoint config unreadable: {path} ({e})") from None


def checkpoint_name(directory: str | Path) -> str:
    """How results files name a checkpoint directory without a machine path: a shipped one
    by its package path (``ldmg/assets/checkpoints/policy``), a relative path as given
    (without ``..``), any other by its directory name (its sha256 identifies it)."""
    directory = Path(directory)
    package = Path(__file__).resolve().parent.parent
    try:
        return "ldmg/" + directory.resolve().relative_to(package).as_posix()
    except (ValueError, OSError):
        pass
    if not directory.is_absolute() and ".." not in directory.parts:
        return directory.as_posix()
    return directory.resolve().name


def check_state_dict(model: nn.Module, tensors: dict, where: str) -> None:
    """Raise a one-line ValueError naming the first tensor of ``tensors`` (a checkpoint's
    weights) that the model built from its config lacks, has in another shape, or misses."""
    expected = model.state_dict()
    for name, t in tensors.items():
        if name not in expected:
            raise ValueError(f"{where}: weights hold tensor {name!r} that its config's model lacks")
        if tuple(t.shape) != tuple(expected[name].shape):
            raise ValueError(
                f"{where}: tensor {name!r} has shape {tuple(t.shape)} in the weights, "
                f"{tuple(expected[name].shape)} in the model its config describes"
            )
    missing = [k for k in expected if k not in tensors]
    if missing:
        raise ValueError(f"{where}: weights lack tensor {missing[0]!r} that its config needs")


def load_checkpoint(directory: str | Path, kind: str) -> nn.Module:
    """Load a checkpoint directory of a registered ``kind`` (config, weights checked against
    their recorded sha256 and against the model the config describes, eval mode, no grad);
    ``model.checkpoint`` says what was loaded. A config or weights file that does not fit is
    a one-line ValueError naming the file (and the tensor)."""
    directory = Path(directory)
    meta = read_config(directory)
    path = directory / CONFIG
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    if meta.get("kind") != kind:
        raise ValueError(f"{directory} holds a {meta.get('kind')!r} checkpoint, not a {kind!r}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path}: unsupported checkpoint format_version {meta.get('format_version')!r}"
        )
    cfg_cls, model_cls = _KINDS[kind]
    if not isinstance(meta.get("config"), dict):
        raise ValueError(f"{path}: 'config' must be a JSON object, got {meta.get('config')!r}")
    try:
        model = model_cls(from_dict(cfg_cls, meta["config"]))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: bad {kind} config ({' '.join(str(e).split())})") from None
    weights = directory / WEIGHTS
    sha = meta.get("weights_sha256")
    tensors = load_weights(directory, sha if isinstance(sha, str) else None)
    check_state_dict(model, tensors, str(weights))
    model.load_state_dict(tensors, strict=True)
    model.eval().requires_grad_(False)
    extra = meta.get("extra", {})
    model.checkpoint = {
        "path": checkpoint_name(directory),
        "sha256": file_sha256(weights),
        "extra": extra if isinstance(extra, dict) else {},
    }
    return model


def load_policy(directory: str | Path | None = None) -> DiffusionPolicy:
    """Load a policy checkpoint (default: the shipped one)."""
    return load_checkpoint(directory if directory is not None else default_policy_path(), "policy")


def load_classifier(directory: str | Path | None = None) -> NoisyChunkClassifier:
    """Load a classifier checkpoint (default: the shipped "ce" one)."""
    return load_checkpoint(
        directory if directory is not None else default_classifier_path(), "classifier"
    )


def default_policy_path() -> Path:
    """The shipped base policy, ``ldmg/assets/checkpoints/policy``."""
    return _CHECKPOINTS / "policy"


def default_classifier_path(variant: str = "ce") -> Path:
    """The shipped classifier: ``variant`` "ce" (the default, correct cross-entropy) or
    "softmax_ce" (DynaGuide's released objective, for the ablation)."""
    names = {"ce": "classifier", "softmax_ce": "classifier_softmax_ce"}
    if variant not in names:
        raise ValueError(f"variant must be one of {tuple(names)}, got {variant!r}")
    return _CHECKPOINTS / names[variant]
