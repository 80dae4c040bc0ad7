"""What ``ldmg fit classifier`` and ``ldmg fit dynamics`` share: the dataset's windows, the
split, the conditions and the writing of a scorer directory.

A window is one frame t of an episode: the normalised observation of t (the scorer's
``obs_keys``, concatenated), the normalised action chunk t + chunk_start ... (``horizon``
steps, clipped to the episode as LeRobot pads), the frame's class and, for h_theta, the
latent of t and of the episode's final frame.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ldmg.harness.cli import CliError
from ldmg.integrations.lerobot.dataset import DatasetArrays, normalize, read_dataset
from ldmg.integrations.lerobot.scorer import (
    CONDITIONS,
    ENV_KEY,
    FORMAT,
    SCORER_JSON,
    STATE_KEY,
    VERSION,
)
from ldmg.models.io import file_sha256

OBS_KEYS = (STATE_KEY, ENV_KEY)


def parse_keys(text: str) -> list[str]:
    keys = [k.strip() for k in text.split(",") if k.strip()]
    if not keys:
        raise CliError("--obs-keys: give at least one key")
    bad = [k for k in keys if k not in OBS_KEYS]
    if bad:
        raise CliError(f"--obs-keys {bad[0]!r}: a scorer reads {' and '.join(OBS_KEYS)} only")
    return [k for k in OBS_KEYS if k in keys]  # LeRobot's order in the conditioning


def check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise CliError(f"--out: {out} is not empty (use --overwrite to replace it)")


def clear_out(out: Path, overwrite: bool) -> None:
    """Empty ``--out`` (``--overwrite``), once every input has been checked."""
    if overwrite and out.exists():
        shutil.rmtree(out)


def load(dataset: Path, obs_keys: list[str], action_key: str, extra: list[str]) -> DatasetArrays:
    """The dataset's columns; bad input as a one-line CliError."""
    keys = list(dict.fromkeys([*obs_keys, action_key, *extra]))
    try:
        return read_dataset(dataset, keys)
    except ValueError as err:
        raise CliError(str(err)) from None


def check_normalization(data: DatasetArrays, keys: list[str], mode: str) -> dict[str, str]:
    for key in keys:
        st = data.stats.get(key, {})
        need = {"min_max": ("min", "max"), "mean_std": ("mean", "std")}.get(mode, ())
        if any(s not in st for s in need):
            raise CliError(f"--normalization {mode}: the dataset has no {need} stats for {key}")
    return dict.fromkeys(keys, mode)


@dataclass
class Windows:
    """Per-frame training windows (see the module docstring); ``rows`` selects frames."""

    obs: np.ndarray  # (N, D) normalised
    action: np.ndarray  # (N, Da) normalised
    starts: np.ndarray  # (N,) the frame's episode start row
    ends: np.ndarray  # (N,) its episode's last row
    rows: np.ndarray
    horizon: int
    chunk_start: int
    label: np.ndarray | None = None  # (N,) class index
    phi: np.ndarray | None = None  # (N, Z)
    target: np.ndarray | None = None  # (N, Z): the final frame's latent

    def __len__(self) -> int:
        return len(self.rows)

    def gather(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        r = self.rows[np.asarray(idx, np.int64)]
        offs = np.arange(self.horizon) + self.chunk_start
        act = np.clip(r[:, None] + offs[None, :], self.starts[r, None], self.ends[r, None])
        out = {"obs": self.obs[r][:, None], "action": self.action[act]}
        if self.label is not None:
            out["label"] = self.label[r]
        if self.phi is not None and self.target is not None:
            out["phi_t"] = self.phi[r]
            out["target"] = self.target[r][:, None]
        return out

    def subset(self, rows: np.ndarray) -> Windows:
        return Windows(**{**self.__dict__, "rows": np.asarray(rows, np.int64)})


def windows(
    data: DatasetArrays,
    obs_keys: list[str],
    action_key: str,
    normalization: dict[str, str],
    horizon: int,
    chunk_start: int,
) -> Windows:
    obs = np.concatenate(
        [normalize(data.flat(k), data.stats.get(k, {}), normalization[k]) for k in obs_keys], 1
    )
    action = normalize(
        data.flat(action_key), data.stats.get(action_key, {}), normalization[action_key]
    )
    ep = data.episode_of_row()
    starts = data.starts[ep]
    ends = starts + data.lengths[ep] - 1
    return Windows(obs, action, starts, ends, np.arange(len(obs)), horizon, chunk_start)


def split_rows(
    data: DatasetArrays, val_fraction: float, seed: int, group_key: str | None
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """(train rows, val rows, info): whole episodes (or whole groups of episodes sharing
    ``group_key``'s value at their first frame) go to validation, a ``val_fraction`` of them."""
    ep_pos = data.episode_of_row()
    if group_key is None:
        groups = np.arange(data.n_episodes)
    else:
        groups = data.flat(group_key)[data.starts, 0]
    uniq = np.unique(groups)
    if len(uniq) < 2:
        raise CliError(
            f"--val-fraction: the dataset has {len(uniq)} "
            f"{'episode' if group_key is None else repr(group_key) + ' group'}; a split needs two"
        )
    n_val = min(len(uniq) - 1, max(1, int(np.ceil(val_fraction * len(uniq)))))
    val_groups = np.random.default_rng(seed).permutation(uniq)[:n_val]
    val_ep = np.isin(groups, val_groups)
    val = np.flatnonzero(val_ep[ep_pos])
    train = np.flatnonzero(~val_ep[ep_pos])
    info = {
        "episodes": int(data.n_episodes),
        "train_episodes": int((~val_ep).sum()),
        "val_episodes": int(val_ep.sum()),
        "train_windows": len(train),
        "val_windows": len(val),
        "split_by": group_key or "episode",
    }
    return train, val, info


def labels(data: DatasetArrays, key: str) -> tuple[np.ndarray, list[Any]]:
    """(per-row class index, the classes: sorted label values); one class is an error."""
    raw = data.columns[key]
    raw = np.asarray(raw).reshape(len(raw), -1)
    if raw.shape[1] != 1:
        raise CliError(
            f"--label-key {key}: a label is one value per frame, got shape {raw.shape[1:]}"
        )
    raw = raw[:, 0]
    if not np.issubdtype(raw.dtype, np.integer) and not np.all(np.mod(raw, 1) == 0):
        raise CliError(f"--label-key {key}: labels must be integers, got {raw.dtype}")
    raw = raw.astype(np.int64)
    classes = sorted(int(v) for v in np.unique(raw))
    if len(classes) < 2:
        raise CliError(
            f"--label-key {key}: one class ({classes[0]}) in the dataset; a scorer needs two"
        )
    return np.searchsorted(np.asarray(classes), raw).astype(np.int64), classes


def conditions(
    target: int | None, avoid: str, classes: list[Any], key: str | None
) -> tuple[Any, list]:
    """The default target label and avoid labels: ``--target`` (default: the first class),
    ``--avoid`` comma-separated (default: every other class)."""
    if key is None:
        return None, []
    tgt = classes[0] if target is None else target
    if tgt not in classes:
        raise CliError(f"--target {tgt}: not a value of --label-key {key} (classes {classes})")
    av = (
        [int(a) for a in avoid.split(",") if a.strip()]
        if avoid
        else [c for c in classes if c != tgt]
    )
    for a in av:
        if a not in classes or a == tgt:
            raise CliError(
                f"--avoid {a}: not another value of --label-key {key} (classes {classes})"
            )
    return tgt, av


def write_scorer(out: Path, meta: dict[str, Any], files: list[str]) -> dict[str, Any]:
    """Write ``scorer.json`` with the sha256 of ``files`` (paths under ``out``) and of the
    model weights; returns the meta written."""
    shas = {name: file_sha256(out / name) for name in files if (out / name).is_file()}
    meta = {"format": FORMAT, "version": VERSION, **meta, "files_sha256": shas}
    meta["sha256"] = shas.get("model/model.safetensors")
    tmp = out / (SCORER_JSON + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2, sort_keys=True, default=_json) + "\n")
    tmp.replace(out / SCORER_JSON)
    return meta


def _json(v: Any) -> Any:
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    return str(v)


def dataset_info(data: DatasetArrays) -> dict[str, Any]:
    """What the scorer records about its dataset (by name and content hash, not by path)."""
    info = data.root / "meta" / "info.json"
    return {
        "name": data.root.name,
        "repo_id": data.info.get("repo_id"),
        "info_sha256": file_sha256(info),
        "episodes": int(data.n_episodes),
        "frames": len(data.episode),
        "fps": data.fps,
    }


def clean_on_error(out: Path, existed: bool) -> None:
    """Remove what a failed fit wrote (the directory it created)."""
    if not existed:
        shutil.rmtree(out, ignore_errors=True)


__all__ = ["CONDITIONS", "Windows", "load", "windows"]
