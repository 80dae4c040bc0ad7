"""Training data of the latent path, built from a CubeTouch store
(:mod:`ldmg.benchmarks.cubetouch.data.store`).

- :func:`touch_states`: the frame in which each demonstration touched its cube. The store
  records the state *before* every action, so it ends one step short of the contact; the
  touch frame is re-simulated from the last stored state (velocity included) and the last
  action, exactly as the env ran it.
- :class:`FrameWindows`: rendered frames for the autoencoder (uint8 images; the shared
  :class:`ldmg.training.data.FrameWindows`).
- :class:`LatentCache`: phi of every ``stride``-th frame of a set of episodes, plus each
  episode's touch frame, computed once with the frozen encoder and saved (safetensors +
  JSON), so the dynamics model trains on cached latents only.
- :class:`LatentWindows`: (z_t, action chunk, target frames) windows over a cache.

Both window classes follow the shared training loop's contract
(:class:`ldmg.training.data.Windows`): ``gather(idx)`` returns numpy arrays with ``obs``,
``action`` and ``label``. The loop's ``to_batch`` keeps only those three, so for the
dynamics model ``label`` carries the *window index* and the loss looks its targets up with
:meth:`LatentWindows.targets`.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file
from tqdm.auto import tqdm

from ldmg.benchmarks.cubetouch.data.store import STATE_KEYS, CubeDataset
from ldmg.models.io import write_json, write_safetensors
from ldmg.training.data import FrameWindows  # shared; re-exported here

__all__ = [
    "FrameWindows",
    "LatentCache",
    "LatentWindows",
    "build_latent_cache",
    "path_offsets",
    "sample_frames",
    "touch_states",
]


def touch_states(
    dataset: CubeDataset, episodes: np.ndarray, max_extra_steps: int = 3
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The touch frame of each episode: full states (E, ...) and ``exact`` (E,) bool.

    The last stored state is put back into a
    :class:`~ldmg.benchmarks.cubetouch.sim.env.CubeTouchEnv` and its
    last action replayed (repeated up to ``max_extra_steps`` more times should the float32
    store have lost the contact); where the labelled cube is still not touched the last
    stored state is used and ``exact`` is False.
    """
    from ldmg.benchmarks.cubetouch.sim.env import CubeTouchEnv

    episodes = np.asarray(episodes, np.int64)
    out = {k: np.zeros((len(episodes), *getattr(dataset, k).shape[1:])) for k in STATE_KEYS}
    exact = np.zeros(len(episodes), bool)
    env = CubeTouchEnv("state", "random", max_episode_steps=10_000)
    for i, e in enumerate(episodes):
        last = int(dataset.episode_ends[e]) - 1
        state = {k: getattr(dataset, k)[last].astype(np.float64) for k in STATE_KEYS}
        env.set_full_state(state)
        action = dataset.action[last]
        for _ in range(1 + max_extra_steps):
            _, _, term, _, info = env.step(action)
            if term:
                break
        if term and info["touched_index"] == int(dataset.labels[e]):
            state = env.get_full_state()
            exact[i] = True
        for k in STATE_KEYS:
            out[k][i] = state[k]
    env.close()
    return out, exact


def sample_frames(
    dataset: CubeDataset, episodes: np.ndarray, n: int, seed: int
) -> dict[str, np.ndarray]:
    """``n`` random frames of ``episodes``: a uniform episode, then a uniform step in
    0..T (T: the touch frame). Returns full states (n, ...)."""
    rng = np.random.default_rng(seed)
    episodes = np.asarray(episodes, np.int64)
    ep = episodes[rng.integers(0, len(episodes), n)]
    lengths = dataset.episode_lengths[ep]
    step = np.floor(rng.random(n) * (lengths + 1)).astype(np.int64)
    is_touch = step == lengths
    g = dataset.episode_starts[ep] + np.minimum(step, lengths - 1)
    states = dataset.full_state(g)
    states = {k: v.astype(np.float64) for k, v in states.items()}
    if is_touch.any():
        touch, _ = touch_states(dataset, ep[is_touch])
        for k in STATE_KEYS:
            states[k][is_touch] = touch[k]
    return states


def _episodes_digest(episodes: np.ndarray) -> str:
    return hashlib.sha256(np.asarray(episodes, np.int64).tobytes()).hexdigest()[:16]


@dataclass
class LatentCache:
    """phi of every ``stride``-th stored frame (steps 0, stride, 2 stride, ... < T) of each
    episode, followed by its touch frame. ``offsets[i]``: the row of episode i's step 0;
    ``counts[i]``: its stored rows (the touch frame is at ``offsets[i] + counts[i]``).
    ``episodes`` are dataset episode indices; ``meta`` records the encoder, data and stride."""

    episodes: np.ndarray
    lengths: np.ndarray
    offsets: np.ndarray
    counts: np.ndarray
    latents: torch.Tensor
    stride: int
    exact_touch: np.ndarray
    meta: dict[str, Any]

    def touch_rows(self, pos: np.ndarray) -> np.ndarray:
        return self.offsets[pos] + self.counts[pos]

    def save(self, path: str | Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tensors = {
            "latents": self.latents.contiguous(),
            "episodes": torch.from_numpy(self.episodes),
            "lengths": torch.from_numpy(self.lengths),
            "exact_touch": torch.from_numpy(self.exact_touch.astype(np.uint8)),
        }
        write_safetensors(path, tensors)
        write_json(path.with_suffix(".json"), {**self.meta, "stride": self.stride})

    @classmethod
    def load(cls, path: str | Path) -> LatentCache:
        path = Path(path)
        t = load_file(str(path))
        meta = json.loads(path.with_suffix(".json").read_text())
        return cls.from_arrays(
            t["episodes"].numpy(),
            t["lengths"].numpy(),
            t["latents"],
            int(meta["stride"]),
            t["exact_touch"].numpy().astype(bool),
            meta,
        )

    @classmethod
    def from_arrays(cls, episodes, lengths, latents, stride, exact_touch, meta) -> LatentCache:
        lengths = np.asarray(lengths, np.int64)
        counts = -(-lengths // stride)  # ceil: steps 0, stride, ... < T
        offsets = np.concatenate([[0], np.cumsum(counts + 1)[:-1]]).astype(np.int64)
        if int((counts + 1).sum()) != len(latents):
            raise ValueError(f"cache holds {len(latents)} rows, expected {(counts + 1).sum()}")
        return cls(
            np.asarray(episodes, np.int64),
            lengths,
            offsets,
            counts,
            latents,
            int(stride),
            np.asarray(exact_touch, bool),
            dict(meta),
        )

    def matches(self, meta: dict[str, Any]) -> bool:
        return all(self.meta.get(k) == v for k, v in meta.items())


def cache_meta(
    dataset: CubeDataset, episodes: np.ndarray, stride: int, encoder_sha256: str
) -> dict[str, Any]:
    """What a cache depends on (compared by :meth:`LatentCache.matches`)."""
    return {
        "format": "ldmg-latent-cache",
        "version": 1,
        "data": str(dataset.path),
        "data_steps": int(dataset.n_steps),
        "episodes_sha": _episodes_digest(episodes),
        "n_episodes": len(episodes),
        "stride": int(stride),
        "encoder_sha256": encoder_sha256,
    }


def build_latent_cache(
    dataset: CubeDataset,
    episodes: np.ndarray,
    encoder: Any,
    stride: int = 1,
    batch: int = 4096,
    progress: bool = True,
    workers: int = 1,
) -> LatentCache:
    """Encode every ``stride``-th frame and the touch frame of each of ``episodes`` with the
    frozen ``encoder`` (an
    :class:`~ldmg.benchmarks.cubetouch.scorers.latent.encoder.ObservationEncoder`), rendering in
    ``workers`` processes."""
    episodes = np.asarray(episodes, np.int64)
    lengths = dataset.episode_lengths[episodes].astype(np.int64)
    touch, exact = touch_states(dataset, episodes)
    # Global step indices of the stored rows, in cache order, with -1 - i marking the touch
    # frame of episode position i.
    parts = []
    for i, e in enumerate(episodes):
        start = int(dataset.episode_starts[e])
        parts.append(start + np.arange(0, lengths[i], stride, dtype=np.int64))
        parts.append(np.array([-1 - i], np.int64))
    rows = np.concatenate(parts)
    z_dim = encoder.latent_dim
    latents = torch.zeros(len(rows), z_dim)
    bar = tqdm(total=len(rows), desc="latents", unit="frame", disable=not progress)
    for s in range(0, len(rows), batch):
        r = rows[s : s + batch]
        stored = r >= 0
        states = {k: np.zeros((len(r), *getattr(dataset, k).shape[1:])) for k in STATE_KEYS}
        for k in STATE_KEYS:
            states[k][stored] = getattr(dataset, k)[r[stored]]
            states[k][~stored] = touch[k][-1 - r[~stored]]
        latents[s : s + len(r)] = encoder.encode_states(states, batch, workers)
        bar.update(len(r))
    bar.close()
    meta = cache_meta(dataset, episodes, stride, encoder.checkpoint["sha256"])
    meta["exact_touch_fraction"] = float(exact.mean()) if len(exact) else 1.0
    return LatentCache.from_arrays(episodes, lengths, latents, stride, exact, meta)


def path_offsets(steps: np.ndarray, lengths: np.ndarray, n_frames: int) -> np.ndarray:
    """(B, F) steps of the path frames of windows at ``steps`` (B,) in episodes of
    ``lengths`` (B,): t + round(i / F (T - t)) for i = 1..F (the last is T, the touch)."""
    frac = np.arange(1, n_frames + 1, dtype=np.float64) / n_frames
    t = steps[:, None].astype(np.float64)
    return np.rint(t + frac[None, :] * (lengths[:, None] - t)).astype(np.int64)


class LatentWindows:
    """Windows at the cached steps of the episode positions ``positions`` of ``cache``.

    Window w is (episode position p, step t) with t a multiple of the cache's stride below
    T. ``gather`` returns ``obs`` = z_t (B, Z) float32, ``action`` the chunk a[t : t + T_h]
    (B, T_h, 2) padded by repeating the last action (as
    :class:`~ldmg.benchmarks.cubetouch.data.store.CubeWindows`),
    ``label`` = the window index (B,) int64, and ``episode``, ``step``.
    """

    def __init__(
        self,
        cache: LatentCache,
        dataset: CubeDataset,
        positions: np.ndarray | None = None,
        horizon: int = 16,
        n_frames: int = 1,
    ) -> None:
        self.cache, self.dataset = cache, dataset
        self.horizon, self.n_frames = int(horizon), int(n_frames)
        if positions is None:
            positions = np.arange(len(cache.episodes))
        self.positions = np.asarray(positions, np.int64)
        counts = cache.counts[self.positions]
        self._pos = np.repeat(self.positions, counts)
        within = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        self._row = cache.offsets[self._pos] + within
        self._step = within * cache.stride
        self._act_offsets = np.arange(self.horizon, dtype=np.int64)
        # Per episode position: the cache positions of its layout's episodes by cube label
        # (-1 where that cube's demo is not in the cache), for the outcome accuracy.
        ds = dataset
        ep = cache.episodes
        lay, lab = ds.layout_ids[ep], ds.labels[ep]
        table: dict[int, np.ndarray] = {}
        for p in range(len(ep)):
            table.setdefault(int(lay[p]), np.full(4, -1, np.int64))[int(lab[p])] = p
        self._outcomes = np.stack([table[int(lay[p])] for p in range(len(ep))])

    def __len__(self) -> int:
        return len(self._row)

    def gather(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        idx = np.asarray(idx, np.int64)
        pos, step = self._pos[idx], self._step[idx]
        ep = self.cache.episodes[pos]
        g = self.dataset.episode_starts[ep] + step
        last = self.dataset.episode_ends[ep] - 1
        act = np.minimum(g[:, None] + self._act_offsets[None, :], last[:, None])
        return {
            "obs": self.cache.latents[self._row[idx]].numpy(),
            "action": self.dataset.action[act],
            "label": idx,
            "episode": ep,
            "step": step,
        }

    def segment_lengths(self, idx: np.ndarray) -> np.ndarray:
        """(B,) steps from the start of each window's demonstration to its touch frame."""
        return self.cache.lengths[self._pos[np.asarray(idx, np.int64)]]

    def target_rows(self, idx: np.ndarray) -> np.ndarray:
        """(B, F) cache rows of the target frames (path frames rounded to the stride)."""
        idx = np.asarray(idx, np.int64)
        pos, step = self._pos[idx], self._step[idx]
        lengths = self.cache.lengths[pos]
        s = path_offsets(step, lengths, self.n_frames)
        counts = self.cache.counts[pos][:, None]
        q = np.minimum(np.rint(s / self.cache.stride).astype(np.int64), counts - 1)
        rows = self.cache.offsets[pos][:, None] + q
        touch = s >= lengths[:, None]
        return np.where(touch, (self.cache.offsets[pos] + self.cache.counts[pos])[:, None], rows)

    def targets(self, idx: np.ndarray) -> torch.Tensor:
        """(B, F, Z) target latents of windows ``idx``."""
        return self.cache.latents[torch.from_numpy(self.target_rows(idx))]

    def outcome_latents(self, idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """For the held-out check: the touch latents (B, 4, Z) of the four demos of each
        window's layout (by cube index), a mask (B, 4) of those present, the label (B,)."""
        pos = self._pos[np.asarray(idx, np.int64)]
        cand = self._outcomes[pos]  # (B, 4) cache positions
        present = cand >= 0
        rows = self.cache.touch_rows(np.where(present, cand, pos[:, None]))
        lab = self.dataset.labels[self.cache.episodes[pos]]
        return (
            self.cache.latents[torch.from_numpy(rows)],
            torch.from_numpy(present),
            torch.from_numpy(lab),
        )
