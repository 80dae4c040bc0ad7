"""A picture of scripted play data: TCP paths projected on the tabletop, one colour per
oracle label. ``python -m ldmg.calvin.show STORE.zarr OUT.png``."""

from __future__ import annotations

import os
import sys

import numpy as np

from ldmg.harness.shards import read_replay_store

__all__ = ["plot_play_paths"]


def plot_play_paths(
    store: str | os.PathLike[str], png: str | os.PathLike[str], per_label: int = 20
) -> None:
    """Draw up to ``per_label`` TCP paths (x, y) per oracle label of the store, with the
    landmarks of the nominal scene."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = read_replay_store(store)
    ends = s["meta"]["episode_ends"]
    starts = np.concatenate([[0], ends[:-1]])
    labels = s["meta"]["label"]
    outcomes = s["attrs"]["outcomes"]
    xy = s["data"]["robot_obs"][:, :2]
    fig, ax = plt.subplots(figsize=(6, 5), dpi=120)
    colours = plt.get_cmap("tab10")
    for li, name in enumerate(outcomes):
        idx = np.flatnonzero(labels == li)[:per_label]
        for n, e in enumerate(idx):
            ax.plot(
                *xy[starts[e] : ends[e]].T,
                color=colours(li),
                lw=0.7,
                alpha=0.7,
                label=name if n == 0 else None,
            )
    marks = {
        "button": (-0.12, -0.12),
        "switch": (0.3, 0.023),
        "door handle (door at 0)": (0.04, 0.018),
        "drawer handle (closed)": (0.18, -0.246),
    }
    for name, (x, y) in marks.items():
        ax.plot(x, y, "k^", ms=6)
        ax.annotate(name, (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("scripted play data: TCP paths on the tabletop")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)


if __name__ == "__main__":  # pragma: no cover
    if len(sys.argv) != 3:
        print("usage: python -m ldmg.calvin.show STORE.zarr OUT.png", file=sys.stderr)
        raise SystemExit(2)
    plot_play_paths(sys.argv[1], sys.argv[2])
