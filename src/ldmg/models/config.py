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


def _type_error(name: str, tp: Any, value: Any) -> str | None:
    """Why ``value`` (from JSON) is not of the field type ``tp`` (None: it is, or ``tp`` is
    not one of the plain kinds checked here)."""
    import types
    import typing

    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errs = [_type_error(name, a, value) for a in args if a is not type(None)]
        return None if any(e is None for e in errs) else errs[0]
    if origin is typing.Literal:
        return None if value in args else f"{name} must be one of {args}, got {value!r}"
    if tp is bool:
        return None if isinstance(value, bool) else f"{name} must be true or false, got {value!r}"
    if tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
        return None if ok else f"{name} must be an integer, got {value!r}"
    if tp is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        return None if ok else f"{name} must be a number, got {value!r}"
    if tp is str:
        return None if isinstance(value, str) else f"{name} must be a string, got {value!r}"
    if origin is tuple:
        if not isinstance(value, list | tuple):
            return f"{name} must be a list, got {value!r}"
        inner = args[0] if args else Any
        for i, v in enumerate(value):
            err = _type_error(f"{name}[{i}]", inner, v)
            if err:
                return err
    return None


def from_dict(cls: type[T], data: dict) -> T:
    """Rebuild a config dataclass from ``to_dict`` output; unknown keys and values of the
    wrong JSON type (``"abc"`` for an integer, ``5`` for a path) raise ValueError naming the
    field."""
    import typing

    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__}: expected a JSON object, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
    try:
        hints = typing.get_type_hints(cls)
    except Exception:  # an annotation this module cannot resolve: no type checks
        hints = {}
    kwargs = {}
    for key, value in data.items():
        if key == "schedule" and isinstance(value, dict):
            value = NoiseScheduleConfig(**value)
        elif key in hints:
            err = _type_error(key, hints[key], value)
            if err:
                raise ValueError(err)
        if isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ValueError(f"{cls.__name__}: {e}") from None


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
