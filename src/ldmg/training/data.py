"""Data plumbing for the training loops: the layout-disjoint train/validation windows of a
CubeTouch store, batches as tensors, and the observation range the normaliser is fitted on.

A *windows* object is anything with ``len()`` and a vectorised ``gather(idx)`` returning a
dict of numpy arrays with at least ``obs`` (B, To, Do), ``action`` (B, T, Da) and ``label``
(B,), as :class:`ldmg.benchmarks.cubetouch.data.store.CubeWindows` does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch


class Windows(Protocol):
    def __len__(self) -> int: ...

    def gather(self, idx: np.ndarray) -> dict[str, np.ndarray]: ...


@dataclass
class Split:
    """Train and validation windows over disjoint layouts, plus a description for logs."""

    train: Windows
    val: Windows
    info: dict[str, Any]


class FrameWindows:
    """Rendered frames (N, 3, S, S) uint8 as training-loop windows: ``obs`` the images,
    ``action`` an empty (B, 0) array (an autoencoder sees no actions)."""

    def __init__(self, images: np.ndarray) -> None:
        self.images = np.ascontiguousarray(images, np.uint8)

    def __len__(self) -> int:
        return len(self.images)

    def gather(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        idx = np.asarray(idx, np.int64)
        return {"obs": self.images[idx], "action": np.zeros((len(idx), 0), np.float32)}


def jsonable(v: Any) -> bool:
    return isinstance(v, (str, int, float, bool, type(None))) or (
        isinstance(v, (list, tuple)) and all(jsonable(x) for x in v)
    )


def to_batch(arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """obs and action as float32 tensors, label as int64; ``phi_t`` and ``target``
    (a regression model's input latent and target) as float32 when present; other keys are
    dropped."""
    out = {
        "obs": torch.as_tensor(np.asarray(arrays["obs"], np.float32)),
        "action": torch.as_tensor(np.asarray(arrays["action"], np.float32)),
    }
    if "label" in arrays:
        out["label"] = torch.as_tensor(np.asarray(arrays["label"], np.int64))
    for key in ("phi_t", "target"):
        if key in arrays:
            out[key] = torch.as_tensor(np.asarray(arrays[key], np.float32))
    return out


def obs_range(windows: Windows, chunk: int = 200_000) -> np.ndarray:
    """(2, Do): the min and max of every window's observations (exact, in chunks)."""
    n = len(windows)
    lo = hi = None
    for start in range(0, n, chunk):
        obs = windows.gather(np.arange(start, min(n, start + chunk)))["obs"]
        obs = obs.reshape(-1, obs.shape[-1])
        lo = obs.min(0) if lo is None else np.minimum(lo, obs.min(0))
        hi = obs.max(0) if hi is None else np.maximum(hi, obs.max(0))
    return np.stack([lo, hi]).astype(np.float32)


def fixed_indices(n: int, count: int, seed: int) -> np.ndarray:
    """``count`` distinct window indices (all if fewer), sorted, from ``seed``."""
    rng = np.random.default_rng(seed)
    if count >= n:
        return np.arange(n)
    return np.sort(rng.choice(n, size=count, replace=False))
