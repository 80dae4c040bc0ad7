"""Training windows of CALVIN play data (a store of ``ldmg calvin collect``).

The policy's observation per step is :func:`policy_obs` (21,): ``robot_obs`` (15) with the
TCP's roll wrapped into [0, 2 pi) (the skills hold the TCP pointing down, roll near +-pi,
where the raw Euler angle jumps) and the scene state (6). The latent ``phi`` of a frame is
:func:`phi_of_obs` (10,): the four articulations scaled by their ranges, the two lights
(0/1), the TCP position in units of :data:`EE_UNIT` m and the gripper width over its range.

A window at step t of an episode of T actions has ``obs`` (To, 21) = the frames t - To + 1
.. t (the first frame repeated before the start), ``action`` (H, 7) = actions t .. t + H - 1
(the last action repeated past the end), ``label`` = the episode's outcome index, and
``phi_t`` (10,) / ``target`` (10,): phi of frame t and of frame min(t + H, T), the frame
after the chunk's last action (frame T is the episode's last frame, ``meta/final_*``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ldmg.benchmarks.calvin.sim.scene import GRIPPER_OPEN, JOINT_RANGES
from ldmg.harness.shards import read_replay_store
from ldmg.training.data import Split

__all__ = [
    "EE_UNIT",
    "OBS_DIM",
    "PHI_DIM",
    "PHI_KEYS",
    "CalvinWindows",
    "load_play",
    "load_split",
    "phi_of_obs",
    "policy_obs",
]

OBS_DIM = 21
EE_UNIT = 0.2  # m: one unit of phi's TCP position
PHI_KEYS = ("door", "drawer", "button", "switch", "lightbulb", "led", "x", "y", "z", "width")
PHI_DIM = len(PHI_KEYS)
_SCALE = np.array(
    [
        JOINT_RANGES["base__slide"][1],
        JOINT_RANGES["base__drawer"][1],
        JOINT_RANGES["base__button"][1],
        JOINT_RANGES["base__switch"][1],
        1.0,
        1.0,
        EE_UNIT,
        EE_UNIT,
        EE_UNIT,
        2 * GRIPPER_OPEN,
    ],
    np.float32,
)


def policy_obs(robot_obs: np.ndarray, scene_obs: np.ndarray) -> np.ndarray:
    """(..., 21) float32: robot_obs (roll wrapped into [0, 2 pi)) then scene_obs."""
    r = np.array(robot_obs, np.float32, copy=True)
    r[..., 3] = np.mod(r[..., 3], 2 * np.pi)
    return np.concatenate([r, np.asarray(scene_obs, np.float32)], axis=-1)


def phi_of_obs(obs: Any) -> Any:
    """phi (..., 10) of policy observations (..., 21) (numpy or torch, same type back)."""
    import torch

    if isinstance(obs, torch.Tensor):
        scale = torch.as_tensor(_SCALE, device=obs.device)
        raw = torch.cat([obs[..., 15:21], obs[..., 0:3], obs[..., 6:7]], dim=-1).float()
        return raw / scale
    obs = np.asarray(obs, np.float32)
    raw = np.concatenate([obs[..., 15:21], obs[..., 0:3], obs[..., 6:7]], axis=-1)
    return raw / _SCALE


def load_play(path: str | Path) -> dict[str, Any]:
    """A play store in memory: per-step ``obs`` (N_steps, 21), ``action``; per episode
    ``ends``, ``label``, ``skill``, ``final_obs`` (N, 21); ``outcomes``, ``skills``."""
    path = Path(path)
    if not (path / "zarr.json").exists():
        raise FileNotFoundError(f"no play data store at {path} (run `ldmg calvin collect`)")
    st = read_replay_store(path)
    meta, data, attrs = st["meta"], st["data"], st["attrs"]
    if "final_robot_obs" not in meta:
        raise ValueError(
            f"{path} has no meta/final_robot_obs (collected before format 2); collect again"
        )
    return {
        "obs": policy_obs(data["robot_obs"], data["scene_obs"]),
        "action": np.asarray(data["action"], np.float32),
        "ends": np.asarray(meta["episode_ends"], np.int64),
        "label": np.asarray(meta["label"], np.int64),
        "skill": np.asarray(meta["skill"], np.int64),
        "final_obs": policy_obs(meta["final_robot_obs"], meta["final_scene_obs"]),
        "outcomes": list(attrs["outcomes"]),
        "skills": list(attrs["skills"]),
    }


def window_obs_action(
    play: dict[str, Any],
    t: np.ndarray,
    s: np.ndarray,
    n: np.ndarray,
    obs_horizon: int,
    horizon: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The windows at steps ``t`` (B,) of episodes starting at rows ``s`` (B,) with lengths
    ``n`` (B,): observations (B, obs_horizon, 21), the first repeated before the start, and
    the action chunk (B, horizon, 7), actions t .. t + horizon - 1, the last repeated past
    the end."""
    to = np.arange(-obs_horizon + 1, 1)
    obs = play["obs"][s[:, None] + np.clip(t[:, None] + to[None], 0, None)]
    act_t = np.minimum(t[:, None] + np.arange(horizon)[None], n[:, None] - 1)
    return obs, play["action"][s[:, None] + act_t]


class CalvinWindows:
    """Every step of the chosen episodes as a training window (see the module doc)."""

    def __init__(
        self, play: dict[str, Any], episodes: np.ndarray, obs_horizon: int = 2, horizon: int = 16
    ) -> None:
        ends = play["ends"]
        starts = np.concatenate([[0], ends[:-1]])
        episodes = np.asarray(episodes, np.int64)
        self.play, self.obs_horizon, self.horizon = play, int(obs_horizon), int(horizon)
        lengths = ends[episodes] - starts[episodes]
        self.ep = np.repeat(episodes, lengths)
        self.t = np.concatenate([np.arange(n) for n in lengths]) if len(lengths) else np.zeros(0)
        self.t = self.t.astype(np.int64)
        self.start = starts[self.ep]
        self.length = lengths.repeat(lengths) if len(lengths) else np.zeros(0, np.int64)
        self.phi_final = phi_of_obs(play["final_obs"])

    def __len__(self) -> int:
        return len(self.ep)

    def gather(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        idx = np.asarray(idx, np.int64)
        t, s, n, ep = self.t[idx], self.start[idx], self.length[idx], self.ep[idx]
        obs, action = window_obs_action(self.play, t, s, n, self.obs_horizon, self.horizon)
        phi_t = phi_of_obs(obs[:, -1])
        nxt = t + self.horizon
        inside = nxt < n
        target = self.phi_final[ep].copy()
        target[inside] = phi_of_obs(self.play["obs"][s[inside] + nxt[inside]])
        return {
            "obs": obs,
            "action": action,
            "label": self.play["label"][ep],
            "phi_t": phi_t,
            "target": target,
        }


def load_split(
    path: str | Path,
    val_fraction: float = 0.05,
    split_seed: int = 0,
    obs_horizon: int = 2,
    horizon: int = 16,
    max_episodes: int | None = None,
) -> Split:
    """Train and validation windows over disjoint episodes of the store at ``path``."""
    play = load_play(path)
    n = len(play["ends"]) if max_episodes is None else min(max_episodes, len(play["ends"]))
    if n < 2:
        raise ValueError(f"{path}: need at least 2 episodes, got {n}")
    perm = np.random.default_rng(split_seed).permutation(n)
    n_val = max(1, round(val_fraction * n))
    val_eps, train_eps = np.sort(perm[:n_val]), np.sort(perm[n_val:])
    train = CalvinWindows(play, train_eps, obs_horizon, horizon)
    val = CalvinWindows(play, val_eps, obs_horizon, horizon)
    info = {
        "data": str(path),
        "episodes": int(n),
        "train_episodes": len(train_eps),
        "val_episodes": len(val_eps),
        "train_windows": len(train),
        "val_windows": len(val),
    }
    return Split(train, val, info)
