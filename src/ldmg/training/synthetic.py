"""A tiny synthetic stand-in for CubeTouch windows (same keys, shapes and dtypes), for
tests and quick experiments without a dataset.

Each "episode" draws an agent and four cube positions in [-0.8, 0.8]^2 and walks in a
straight line toward cube ``label``; the windows are its (obs, 16-step chunk, label).
Layouts are shared by groups of four episodes (one per label), like the real data.
"""

from __future__ import annotations

import numpy as np

from ldmg.training.data import Split


class SyntheticWindows:
    def __init__(
        self, n_layouts: int = 8, episode_len: int = 12, horizon: int = 16, seed: int = 0
    ) -> None:
        rng = np.random.default_rng(seed)
        obs, act, lab, lay = [], [], [], []
        for layout in range(n_layouts):
            agent0 = rng.uniform(-0.8, 0.8, 2)
            cubes = rng.uniform(-0.8, 0.8, (4, 2))
            for label in range(4):
                path = agent0 + np.linspace(0, 1, episode_len + horizon)[:, None] * (
                    cubes[label] - agent0
                )
                for t in range(episode_len):
                    prev = path[max(t - 1, 0)]
                    o = [np.concatenate([p, cubes.ravel()]) for p in (prev, path[t])]
                    obs.append(o)
                    act.append(path[t + 1 : t + 1 + horizon])
                    lab.append(label)
                    lay.append(layout)
        self.obs = np.asarray(obs, np.float32)
        self.action = np.clip(np.asarray(act, np.float32), -1, 1)
        self.label = np.asarray(lab, np.int64)
        self.layout_id = np.asarray(lay, np.int64)

    def __len__(self) -> int:
        return len(self.label)

    def gather(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        idx = np.asarray(idx)
        return {
            "obs": self.obs[idx],
            "action": self.action[idx],
            "label": self.label[idx],
            "layout_id": self.layout_id[idx],
        }


def synthetic_split(n_train_layouts: int = 8, n_val_layouts: int = 2, seed: int = 0) -> Split:
    train = SyntheticWindows(n_train_layouts, seed=seed)
    val = SyntheticWindows(n_val_layouts, seed=seed + 1000)
    info = {"data": "synthetic", "train_windows": len(train), "val_windows": len(val)}
    return Split(train, val, info)
