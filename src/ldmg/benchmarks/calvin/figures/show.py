"""A picture of scripted play data: TCP paths projected on the tabletop, one colour per
oracle label. ``ldmg calvin show STORE.zarr OUT.png``."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ldmg.harness.cli import parse_typed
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


@dataclass(frozen=True)
class ShowPlayCommand:
    """Draw the TCP paths of scripted play data on the tabletop, one colour per task."""

    data: Path = Path("data/calvin_play.zarr")
    """the play data store (``ldmg calvin collect``)"""
    out: Path = Path("calvin_play_paths.png")
    """the PNG to write"""


PROG = "ldmg calvin show"


def parse(argv: list[str], prog: str = PROG) -> ShowPlayCommand:
    return parse_typed(ShowPlayCommand, argv, prog)


def run(cmd: ShowPlayCommand) -> int:
    if not Path(cmd.data).exists():
        raise FileNotFoundError(f"--data: no such store {cmd.data}")
    plot_play_paths(cmd.data, cmd.out)
    print(f"wrote {cmd.out}")
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg calvin show``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
