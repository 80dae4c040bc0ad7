"""Small helpers shared by the typed configs: validation with messages that name the field
and the allowed range, and JSON round trips of (nested) dataclasses."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from typing import Any, TypeVar

from ldmg.schedule import NoiseScheduleConfig

T = TypeVar("T")


def check_int(name: str, value: Any, lo: int, hi: int | None = None) -> None:
    """Raise ValueError unless ``value`` is an int in [lo, hi] (hi None: unbounded)."""
    ok = isinstance(value, int) and not isinstance(value, bool)
    ok = ok and value >= lo and (hi is None or value <= hi)
    if not ok:
        rng = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{name} must be an integer {rng}, got {value!r}")


def check_float(
    name: str, value: Any, lo: float, hi: float | None = None, lo_open: bool = False
) -> None:
    """Raise ValueError unless ``value`` is a real number in [lo, hi] ((lo, hi] if lo_open)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    ok = ok and (value > lo if lo_open else value >= lo) and (hi is None or value <= hi)
    if not ok:
        left = "(" if lo_open else "["
        rng = f"{left}{lo}, {hi}]" if hi is not None else f"{'>' if lo_open else '>='} {lo}"
        raise ValueError(f"{name} must be a number in {rng}, got {value!r}")


def check_choice(name: str, value: Any, choices: Sequence[Any]) -> None:
    """``value`` is one of ``choices``; a flag (choices True / False) takes a bool only."""
    flag = any(isinstance(c, bool) for c in choices)
    if value not in choices or (flag and not isinstance(value, bool)):
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")


def to_dict(cfg: Any) -> dict:
    """A JSON-ready dict of a dataclass (tuples become lists), as ``json.loads`` gives back."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def from_dict(cls: type[T], data: dict) -> T:
    """Rebuild a config dataclass from ``to_dict`` output; unknown keys raise ValueError."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
    kwargs = {}
    for key, value in data.items():
        if key == "schedule" and isinstance(value, dict):
            value = NoiseScheduleConfig(**value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    return cls(**kwargs)


def check_noisy_chunk_head(cfg: Any) -> None:
    """The fields shared by the noise-augmented chunk models (the classifier and h_theta):
    chunk shape, MLP size, the k embedding and the noise augmentation."""
    check_int("action_dim", cfg.action_dim, 1, 64)
    check_int("horizon", cfg.horizon, 1, 1024)
    check_int("hidden_dim", cfg.hidden_dim, 1, 8192)
    check_int("n_layers", cfg.n_layers, 1, 16)
    check_int("k_embed_dim", cfg.k_embed_dim, 4, 1024)
    if cfg.k_embed_dim % 2:
        raise ValueError(f"k_embed_dim must be even, got {cfg.k_embed_dim}")
    check_choice("use_k", cfg.use_k, (True, False))
    check_float("noise_p", cfg.noise_p, 0.0, 1.0, lo_open=True)
    check_float("noised_fraction", cfg.noised_fraction, 0.0, 1.0)
    if not isinstance(cfg.schedule, NoiseScheduleConfig):
        raise ValueError(f"schedule must be a NoiseScheduleConfig, got {cfg.schedule!r}")
