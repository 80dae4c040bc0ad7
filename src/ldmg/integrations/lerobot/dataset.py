"""Reading a LeRobotDataset on disk into arrays, for fitting scorers on a user's data.

:func:`read_dataset` opens ``DIR`` with LeRobot's own reader (``LeRobotDataset(repo_id,
root=DIR)``: local, nothing downloaded; lerobot is imported when it is called) and returns
the columns asked for as numpy arrays over all frames, with each frame's episode and the
dataset's statistics (``meta/stats.json``, the ones ``lerobot-train`` normalises with).
:func:`normalize` is LeRobot's normalisation (``NormalizerProcessorStep``: MIN_MAX to
[-1, 1], MEAN_STD, IDENTITY) on such arrays, so that a scorer fit here sees a policy's
observations and action chunks exactly as that policy's UNet does.

Every bad input is a ValueError of one line naming the directory or the key.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

MODES = ("min_max", "mean_std", "identity")
EPS = 1e-8  # LeRobot's NormalizerProcessorStep eps


def check_dataset_dir(root: str | Path) -> dict[str, Any]:
    """``meta/info.json`` of a LeRobotDataset directory; a ValueError naming ``root``
    unless it is one."""
    root = Path(root)
    info = root / "meta" / "info.json"
    if not root.is_dir():
        raise ValueError(f"--dataset: no such directory {root}")
    if not info.is_file():
        raise ValueError(f"--dataset {root}: not a LeRobotDataset (no meta/info.json)")
    try:
        meta = json.loads(info.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"--dataset {root}: meta/info.json is not JSON ({err})") from None
    if not isinstance(meta, dict) or "features" not in meta or "codebase_version" not in meta:
        raise ValueError(f"--dataset {root}: not a LeRobotDataset (meta/info.json has no features)")
    return meta


@dataclass
class DatasetArrays:
    """Columns of a LeRobotDataset over all its frames (N), in the file's frame order.

    columns: key -> (N, ...) arrays (images (N, H, W, 3) uint8); episode: (N,) int64 episode
    index of each frame; frame: (N,) int64 its index within the episode; starts, lengths:
    (E,) per episode (episodes in order of first appearance); stats: key -> {"min", "max",
    "mean", "std"} float64 arrays; features: ``info.json``'s features; fps.
    """

    root: Path
    columns: dict[str, np.ndarray]
    episode: np.ndarray
    frame: np.ndarray
    starts: np.ndarray
    lengths: np.ndarray
    stats: dict[str, dict[str, np.ndarray]]
    features: dict[str, Any]
    fps: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def n_episodes(self) -> int:
        return len(self.starts)

    def episode_of_row(self) -> np.ndarray:
        """(N,) the position 0..E-1 of each frame's episode."""
        return np.repeat(np.arange(self.n_episodes), self.lengths)

    def flat(self, key: str) -> np.ndarray:
        """Column ``key`` as (N, D) float32 (scalars as D = 1)."""
        v = self.columns[key]
        return np.asarray(v, np.float32).reshape(len(v), -1)


def read_dataset(root: str | Path, keys: list[str]) -> DatasetArrays:
    """The columns ``keys`` of the LeRobotDataset at ``root`` (see :class:`DatasetArrays`).

    A missing key is a ValueError naming it and the dataset's columns. Frames are sorted by
    (episode, frame) so that each episode is one contiguous run.
    """
    root = Path(root)
    info = check_dataset_dir(root)
    feats = info["features"]
    missing = [k for k in keys if k not in feats]
    if missing:
        raise ValueError(
            f"key {missing[0]!r} is not a column of the LeRobotDataset {root} "
            f"(columns: {', '.join(k for k in feats if k not in _BOOKKEEPING)})"
        )
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as err:
        raise ValueError(
            f"reading a LeRobotDataset needs lerobot with its dataset extra ({err}): "
            "pip install 'ldmg[lerobot]' (Python >= 3.12)"
        ) from None
    ds = LeRobotDataset(str(info.get("repo_id") or "local/dataset"), root=root)
    table = ds.hf_dataset.select_columns([*dict.fromkeys([*keys, "episode_index", "frame_index"])])
    data = table.with_format("numpy")[:]
    episode = np.asarray(data["episode_index"], np.int64).reshape(-1)
    frame = np.asarray(data["frame_index"], np.int64).reshape(-1)
    order = np.lexsort((frame, episode))
    episode, frame = episode[order], frame[order]
    columns = {k: np.asarray(data[k])[order] for k in keys}
    change = np.flatnonzero(np.diff(episode)) + 1
    starts = np.concatenate([[0], change]).astype(np.int64)
    lengths = np.diff(np.concatenate([starts, [len(episode)]])).astype(np.int64)
    stats = {
        k: {s: np.asarray(v, np.float64) for s, v in ds.meta.stats.get(k, {}).items()} for k in keys
    }
    return DatasetArrays(
        root, columns, episode, frame, starts, lengths, stats, feats, float(ds.fps), info
    )


_BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def normalize(x: np.ndarray, stats: dict[str, np.ndarray], mode: str) -> np.ndarray:
    """LeRobot's normalisation of ``x`` (..., D) with a feature's ``stats``: "min_max" to
    [-1, 1] (``2 (x - min) / (max - min) - 1``, eps where max == min), "mean_std"
    (``(x - mean) / (std + eps)``) or "identity"."""
    x = np.asarray(x, np.float64)
    if mode == "identity":
        return x.astype(np.float32)
    if mode == "min_max":
        lo, hi = stats["min"].reshape(-1), stats["max"].reshape(-1)
        denom = hi - lo
        denom = np.where(denom == 0, EPS, denom)
        return (2.0 * (x - lo) / denom - 1.0).astype(np.float32)
    if mode == "mean_std":
        return ((x - stats["mean"].reshape(-1)) / (stats["std"].reshape(-1) + EPS)).astype(
            np.float32
        )
    raise ValueError(f"normalization mode must be one of {MODES}, got {mode!r}")
