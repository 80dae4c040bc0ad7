"""Reading a CubeTouch demonstration store back: episodes, labels and training windows.

The store (written by ``ldmg cubes collect``) follows diffusion_policy's replay buffer: per-step
arrays under ``data/`` concatenated over episodes, ``meta/episode_ends`` the exclusive
cumulative ends. :class:`CubeDataset` loads it all into memory (100k episodes are about 5M
steps, ~350 MB); :class:`CubeWindows` gathers (observation history, action chunk, label)
windows for whole index batches with numpy fancy indexing.

Window alignment (as DynaGuide's robomimic-style sampler): for step ``t`` of an episode of
length ``T``, ``obs`` holds the observations of steps ``t - obs_horizon + 1 .. t`` (steps
before 0 repeat step 0) and ``action`` holds actions ``t + o .. t + o + action_horizon - 1``
for the ``action_offset`` o (0 by default; -1 gives DynaGuide's policy chunk t-1 .. t+14),
actions before 0 repeating the first action and past ``T - 1`` the last.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch

from ldmg.benchmarks.cubetouch.sim.constants import WORLD
from ldmg.training.data import Split, jsonable

__all__ = ["STEP_KEYS", "CubeDataset", "CubeWindows", "split_by_layout", "write_store"]

STATE_KEYS = ("agent_pos", "agent_vel", "cube_pos", "cube_angle")
STEP_KEYS = (*STATE_KEYS, "action")
STEP_SHAPES = {
    "agent_pos": (2,),
    "agent_vel": (2,),
    "cube_pos": (4, 2),
    "cube_angle": (4,),
    "action": (2,),
}
CHUNK_STEPS = 1 << 17  # steps per zarr chunk (4 MiB for cube_pos)
CHUNK_EPISODES = 1 << 16
FORMAT_VERSION = 1


def write_store(
    path: str | os.PathLike[str],
    data: dict[str, np.ndarray],
    episode_ends: np.ndarray,
    labels: np.ndarray,
    layout_ids: np.ndarray,
    extra_meta: dict[str, np.ndarray] | None = None,
    attrs: dict[str, Any] | None = None,
) -> None:
    """Write a store in this module's format (the one ``ldmg cubes collect`` writes): ``data/<key>``
    for the keys of :data:`STEP_KEYS` as float32, ``meta/episode_ends``, ``meta/label``,
    ``meta/layout_id`` as int64, plus ``extra_meta`` arrays under ``meta/`` and ``attrs``.
    Chunked and compressed (Blosc zstd, byte shuffle). Written to ``PATH.tmp`` and renamed,
    so ``path`` is either absent, the old store, or complete."""
    from zarr.codecs import BloscCodec

    from ldmg.harness.shards import commit_store, open_store_tmp

    path = os.fspath(path)
    episode_ends = np.asarray(episode_ends, np.int64)
    n_steps = int(episode_ends[-1])
    n_ep = len(episode_ends)
    for k in STEP_KEYS:
        if data[k].shape != (n_steps, *STEP_SHAPES[k]):
            raise ValueError(
                f"data[{k!r}]: expected shape {(n_steps, *STEP_SHAPES[k])}, got {data[k].shape}"
            )
    tmp, root = open_store_tmp(path, {"format": "ldmg-cubes", "version": FORMAT_VERSION})
    comp = BloscCodec(cname="zstd", clevel=5, shuffle="shuffle")
    g_data = root.create_group("data")
    for k in STEP_KEYS:
        v = np.asarray(data[k], np.float32)
        g_data.create_array(
            k, data=v, chunks=(min(CHUNK_STEPS, n_steps), *v.shape[1:]), compressors=comp
        )
    g_meta = root.create_group("meta")
    meta = {"episode_ends": episode_ends, "label": labels, "layout_id": layout_ids}
    for k, v in meta.items():
        v = np.asarray(v, np.int64)
        if v.shape != (n_ep,):
            raise ValueError(f"meta[{k!r}]: expected shape ({n_ep},), got {v.shape}")
        g_meta.create_array(k, data=v, chunks=(min(CHUNK_EPISODES, n_ep),), compressors=comp)
    for k, v in (extra_meta or {}).items():
        v = np.asarray(v)
        g_meta.create_array(
            k, data=v, chunks=(min(CHUNK_EPISODES, len(v)), *v.shape[1:]), compressors=comp
        )
    root.attrs.update(
        {
            "format": "ldmg-cubes",
            "version": FORMAT_VERSION,
            "n_episodes": n_ep,
            "n_steps": n_steps,
            "label_names": ["blue", "red", "green", "yellow"],
            "units": "px (y down), px/s, radians; action in [-1, 1], target px = 0.5 (a + 1) 512",
            **(attrs or {}),
        }
    )
    commit_store(tmp, path)


class CubeDataset:
    """A demonstration store in memory.

    Attributes: ``n_episodes``, ``n_steps``, ``episode_ends`` (E,) int64 exclusive ends,
    ``episode_starts`` (E,), ``episode_lengths`` (E,), ``labels`` (E,) int64 target cube index,
    ``layout_ids`` (E,) int64, ``attrs`` (the store's attributes), and the per-step arrays
    ``agent_pos`` (N, 2), ``agent_vel`` (N, 2), ``cube_pos`` (N, 4, 2), ``cube_angle`` (N, 4),
    ``action`` (N, 2), all float32.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        import zarr

        self.path = os.fspath(path)
        root = zarr.open_group(self.path, mode="r")
        self.attrs: dict[str, Any] = dict(root.attrs)
        data, meta = root["data"], root["meta"]
        self.agent_pos = np.asarray(data["agent_pos"][:], np.float32)
        self.agent_vel = np.asarray(data["agent_vel"][:], np.float32)
        self.cube_pos = np.asarray(data["cube_pos"][:], np.float32)
        self.cube_angle = np.asarray(data["cube_angle"][:], np.float32)
        self.action = np.asarray(data["action"][:], np.float32)
        self.episode_ends = np.asarray(meta["episode_ends"][:], np.int64)
        self.labels = np.asarray(meta["label"][:], np.int64)
        self.layout_ids = np.asarray(meta["layout_id"][:], np.int64)
        self.episode_starts = np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)
        self.episode_lengths = self.episode_ends - self.episode_starts
        self._state_obs: np.ndarray | None = None

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    def episode_slice(self, e: int) -> slice:
        return slice(int(self.episode_starts[e]), int(self.episode_ends[e]))

    def state_obs(self) -> np.ndarray:
        """(N, 10) float32: the env's state observation at every step (agent xy, then the four
        cube xy, each (p / 512 - 0.5) 2). Computed once, then cached."""
        if self._state_obs is None:
            n = len(self.agent_pos)
            flat = np.concatenate([self.agent_pos, self.cube_pos.reshape(n, 8)], axis=1)
            self._state_obs = ((flat.astype(np.float64) / WORLD - 0.5) * 2.0).astype(np.float32)
        return self._state_obs

    def full_state(self, index: np.ndarray) -> dict[str, np.ndarray]:
        """The stored state at global step indices ``index`` (any shape S): ``agent_pos``
        (S, 2), ``agent_vel`` (S, 2), ``cube_pos`` (S, 4, 2), ``cube_angle`` (S, 4). Use it
        with :func:`ldmg.benchmarks.cubetouch.sim.render.render_batch` to make image observations."""
        index = np.asarray(index, np.int64)
        return {k: getattr(self, k)[index] for k in STATE_KEYS}

    def episode(self, e: int) -> dict[str, np.ndarray]:
        """All arrays of episode ``e``."""
        sl = self.episode_slice(e)
        out = {k: getattr(self, k)[sl] for k in (*STATE_KEYS, "action")}
        out["label"] = self.labels[e]
        out["layout_id"] = self.layout_ids[e]
        return out


class CubeWindows:
    """Training windows over the steps of the selected ``episodes`` (all when None); the
    action chunk of step t starts at t + ``action_offset`` (see the module docstring).

    ``len()`` is the number of steps in those episodes; window ``i`` is centred on the
    ``i``-th of them. :meth:`gather` takes an index array and returns the batch.
    """

    def __init__(
        self,
        dataset: CubeDataset,
        episodes: np.ndarray | None = None,
        obs_horizon: int = 2,
        action_horizon: int = 16,
        action_offset: int = 0,
    ) -> None:
        if obs_horizon < 1 or action_horizon < 1:
            raise ValueError("obs_horizon and action_horizon must be >= 1")
        if not -action_horizon < action_offset <= 0:
            raise ValueError(
                f"action_offset: must be in [{1 - action_horizon}, 0], got {action_offset}"
            )
        self.dataset = dataset
        self.obs_horizon = int(obs_horizon)
        self.action_horizon = int(action_horizon)
        if episodes is None:
            episodes = np.arange(dataset.n_episodes)
        self.episodes = np.asarray(episodes, np.int64)
        starts = dataset.episode_starts[self.episodes]
        lengths = dataset.episode_lengths[self.episodes]
        # Global step index, episode index and its bounds for every selected step.
        ep_of_step = np.repeat(self.episodes, lengths)
        offsets = np.arange(int(lengths.sum())) - np.repeat(np.cumsum(lengths) - lengths, lengths)
        self._ep = ep_of_step
        self._global = np.repeat(starts, lengths) + offsets
        self._obs = dataset.state_obs()
        self._obs_offsets = np.arange(-self.obs_horizon + 1, 1, dtype=np.int64)
        self.action_offset = int(action_offset)
        self._act_offsets = np.arange(self.action_horizon, dtype=np.int64) + self.action_offset

    def __len__(self) -> int:
        return len(self._global)

    def gather(self, idx: np.ndarray) -> dict[str, Any]:
        """The windows ``idx`` (B,): ``obs`` (B, obs_horizon, 10) float32, ``action``
        (B, action_horizon, 2) float32, ``label`` (B,) int64, ``layout_id`` (B,) int64, ``step``
        (B,) int64 (the step within its episode), ``episode`` (B,) int64, ``obs_index``
        (B, obs_horizon) global step indices of the observations (for rendering images with
        ``dataset.full_state``), and ``full_state``, the current step's state (a dict of
        (B, ...) arrays, see :meth:`CubeDataset.full_state`)."""
        idx = np.asarray(idx, np.int64)
        ds = self.dataset
        g = self._global[idx]
        ep = self._ep[idx]
        start = ds.episode_starts[ep]
        last = ds.episode_ends[ep] - 1
        obs_index = np.maximum(g[:, None] + self._obs_offsets[None, :], start[:, None])
        act_index = np.clip(g[:, None] + self._act_offsets[None, :], start[:, None], last[:, None])
        return {
            "obs": self._obs[obs_index],
            "action": ds.action[act_index],
            "label": ds.labels[ep],
            "layout_id": ds.layout_ids[ep],
            "step": g - start,
            "episode": ep,
            "obs_index": obs_index,
            "full_state": ds.full_state(g),
        }


def permute_cube_slots(
    batch: dict[str, torch.Tensor], generator: torch.Generator
) -> dict[str, torch.Tensor]:
    """The batch with each window's four cube slots of ``obs`` (B, To, 10: agent xy, then
    four cube xy) permuted at random, one permutation per window over all its To frames.
    Everything else (the actions) is unchanged: an unconditioned policy's demos hold one
    demo per cube and layout, so their distribution does not depend on the colours."""
    obs = batch["obs"]
    if obs.ndim != 3 or obs.shape[-1] != 10:
        raise ValueError(f"obs: expected (B, To, 10), got {tuple(obs.shape)}")
    b, t = obs.shape[:2]
    perm = torch.argsort(torch.rand(b, 4, generator=generator), dim=1)  # (B, 4)
    cubes = obs[..., 2:].reshape(b, t, 4, 2)
    cubes = torch.gather(cubes, 2, perm[:, None, :, None].expand(b, t, 4, 2))
    return {**batch, "obs": torch.cat([obs[..., :2], cubes.reshape(b, t, 8)], dim=-1)}


def split_by_layout(
    dataset: CubeDataset, val_fraction: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Episode indices (train, val), sorted, whose layout sets are disjoint: a random
    ``val_fraction`` of the layouts (at least one when the fraction is positive) goes to val."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction: must be in [0, 1), got {val_fraction}")
    layouts = np.unique(dataset.layout_ids)
    n_val = int(np.ceil(val_fraction * len(layouts))) if val_fraction > 0 else 0
    perm = np.random.default_rng(seed).permutation(layouts)
    val_layouts = perm[:n_val]
    is_val = np.isin(dataset.layout_ids, val_layouts)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def load_split(
    path: str,
    val_fraction: float,
    split_seed: int,
    obs_horizon: int,
    horizon: int,
    max_episodes: int | None = None,
    action_offset: int = 0,
) -> Split:
    """Open the zarr store at ``path`` and split its episodes by layout; the windows' action
    chunks start ``action_offset`` steps from the latest observation (see ``CubeWindows``)."""
    ds = CubeDataset(path)
    train_eps, val_eps = split_by_layout(ds, val_fraction, split_seed)
    train_eps, val_eps = np.asarray(train_eps), np.asarray(val_eps)
    if max_episodes is not None:
        n_val = max(1, round(max_episodes * val_fraction))
        train_eps, val_eps = train_eps[: max_episodes - n_val], val_eps[:n_val]
    kw = {"obs_horizon": obs_horizon, "action_horizon": horizon, "action_offset": action_offset}
    train = CubeWindows(ds, episodes=train_eps, **kw)
    val = CubeWindows(ds, episodes=val_eps, **kw)
    layouts = np.asarray(ds.layout_ids)
    info = {
        "data": str(path),
        "n_episodes": int(ds.n_episodes),
        "train_episodes": len(train_eps),
        "val_episodes": len(val_eps),
        "train_layouts": len(np.unique(layouts[train_eps])),
        "val_layouts": len(np.unique(layouts[val_eps])),
        "train_windows": len(train),
        "val_windows": len(val),
    }
    attrs = getattr(ds, "attrs", None)
    if isinstance(attrs, dict):
        info["data_attrs"] = {k: v for k, v in attrs.items() if jsonable(v)}
    return Split(train, val, info)
