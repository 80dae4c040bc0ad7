"""``ldmg cubes show``: draw a layout (several jittered draws overlaid), and the demo-path picture.

Both draw through :mod:`ldmg.benchmarks.cubetouch.figures.arena` on ``Figure`` objects (no pyplot,
no
backend switch, no display needed).
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ldmg.benchmarks.cubetouch.figures import arena
from ldmg.benchmarks.cubetouch.figures.common import new_figure, save_figure
from ldmg.benchmarks.cubetouch.sim.layouts import Layout, get_layout
from ldmg.harness.cli import parse_with_config

__all__ = ["ShowCommand", "draw_layout", "main", "parse", "plot_demo_paths"]


def draw_layout(
    layout: str | os.PathLike[str] | Layout,
    out: str | os.PathLike[str],
    draws: int = 20,
    seed: int = 0,
) -> None:
    """Save a picture of ``draws`` start states of ``layout`` overlaid (translucent), with the
    nominal positions outlined and the goal / obstacles named in the title."""
    layout = get_layout(layout)
    rng = np.random.default_rng(seed)
    fig = new_figure(figsize=(4, 4.3), dpi=150)
    ax = fig.subplots()
    alpha = max(0.08, min(0.6, 2.5 / max(1, draws)))
    for _ in range(draws):
        arena.draw_state(ax, *layout.sample(rng), alpha=alpha)
    arena.mark_nominal(ax, layout)
    title = f"{layout.name}: goal {layout.target}, avoid {', '.join(layout.avoid) or 'none'}"
    if layout.shuffle:
        title += "\n(cubes shuffled over the four slots)"
    arena.style_arena(ax, title + f"\n{draws} draws, seed {seed}")
    fig.tight_layout()
    save_figure(fig, out)


def plot_demo_paths(
    dataset, out: str | os.PathLike[str], n_layouts: int = 12, seed: int = 0
) -> None:
    """Save a grid of ``n_layouts`` random layouts of ``dataset`` (a
    :class:`~ldmg.benchmarks.cubetouch.data.store.CubeDataset`), each with its start state and the
    agent's path of
    every demonstration on it, coloured by the demo's target cube."""
    rng = np.random.default_rng(seed)
    layouts = np.unique(dataset.layout_ids)
    pick = rng.choice(layouts, size=min(n_layouts, len(layouts)), replace=False)
    cols = 4
    rows = int(np.ceil(len(pick) / cols))
    fig = new_figure(figsize=(2.6 * cols, 2.7 * rows), dpi=120)
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax in axes.flat[len(pick) :]:
        ax.axis("off")
    for ax, lid in zip(axes.flat, pick, strict=False):
        eps = np.flatnonzero(dataset.layout_ids == lid)
        s0 = dataset.episode_slice(int(eps[0])).start
        arena.draw_state(
            ax, dataset.agent_pos[s0], dataset.cube_pos[s0], dataset.cube_angle[s0], alpha=0.9
        )
        paths = [dataset.agent_pos[dataset.episode_slice(int(e))] for e in eps]
        targets = [int(dataset.labels[e]) for e in eps]
        arena.draw_trajectories(ax, paths, targets, lw=1.2, end_size=2.5, end_edge=0.3)
        arena.style_arena(ax, f"layout {int(lid)}")
    fig.suptitle(
        f"{dataset.n_episodes} demonstrations; paths of {len(pick)} layouts (colour = target cube)",
        fontsize=9,
    )
    fig.tight_layout()
    save_figure(fig, out)


@dataclass(frozen=True)
class ShowCommand:
    """Draw a layout: several jittered draws overlaid, the nominal positions outlined.
    --config FILE.json supplies any option; flags given as well override it."""

    layout: str = "cube_blockade"
    """a built-in layout name or a layout .json file"""
    out: Path = Path("layout.png")
    """the PNG to write"""
    draws: int = 20
    """jittered draws to overlay"""
    seed: int = 0
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        if isinstance(self.draws, int) and not 1 <= self.draws <= 10_000:
            raise ValueError(f"draws must be in [1, 10000], got {self.draws}")


PROG = "ldmg cubes show"


def parse(argv: list[str], prog: str = PROG) -> ShowCommand:
    """``ldmg cubes show``'s options from ``argv`` (and ``--config``)."""
    return parse_with_config(ShowCommand, argv, prog)


def run(cmd: ShowCommand) -> int:
    try:
        draw_layout(cmd.layout, cmd.out, draws=cmd.draws, seed=cmd.seed)
    except ValueError as exc:
        print(f"ldmg cubes show: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {cmd.out}")
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg cubes show``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
