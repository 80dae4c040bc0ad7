"""``ldmg show``: draw a layout (several jittered draws overlaid), and the demo-path picture.

Both draw with matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from ldmg.cubes.constants import (
    AGENT_RADIUS,
    CUBE_NAMES,
    CUBE_RGB,
    WALL_HI,
    WALL_LO,
    WORLD,
)
from ldmg.cubes.layouts import Layout, get_layout
from ldmg.cubes.render import cube_corners

__all__ = ["add_arguments", "draw_layout", "main", "plot_demo_paths"]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _colour(name: str) -> tuple[float, float, float]:
    r, g, b = CUBE_RGB[name]
    # Pure yellow is hard to see on white; darken it a little in the figures only.
    if name == "yellow":
        r, g, b = 230, 200, 0
    return (r / 255, g / 255, b / 255)


def _arena(ax, title: str = "") -> None:
    from matplotlib.patches import Rectangle

    ax.add_patch(
        Rectangle(
            (WALL_LO, WALL_LO), WALL_HI - WALL_LO, WALL_HI - WALL_LO, fill=False, lw=1.5, ec="0.5"
        )
    )
    ax.set_xlim(0, WORLD)
    ax.set_ylim(WORLD, 0)  # y points down, as in the env's images
    ax.set_aspect("equal")
    ax.set_xticks([0, 128, 256, 384, 512])
    ax.set_yticks([0, 128, 256, 384, 512])
    ax.tick_params(labelsize=6)
    if title:
        ax.set_title(title, fontsize=8)


def _draw_state(ax, agent, cubes, angles, alpha: float, edge: bool = False) -> None:
    from matplotlib.patches import Circle, Polygon

    corners = cube_corners(np.asarray(cubes, np.float64), np.asarray(angles, np.float64))
    for i, name in enumerate(CUBE_NAMES):
        ax.add_patch(
            Polygon(
                corners[i],
                closed=True,
                fc=_colour(name),
                alpha=alpha,
                ec="k" if edge else "none",
                lw=0.5,
            )
        )
    ax.add_patch(Circle(tuple(agent), AGENT_RADIUS, fc="k", alpha=alpha, ec="none"))


def draw_layout(
    layout: str | os.PathLike[str] | Layout,
    out: str | os.PathLike[str],
    draws: int = 20,
    seed: int = 0,
) -> None:
    """Save a picture of ``draws`` start states of ``layout`` overlaid (translucent), with the
    nominal positions outlined and the goal / obstacles named in the title."""
    plt = _plt()
    layout = get_layout(layout)
    rng = np.random.default_rng(seed)
    fig, ax = plt.subplots(figsize=(4, 4.3), dpi=150)
    alpha = max(0.08, min(0.6, 2.5 / max(1, draws)))
    for _ in range(draws):
        agent, cubes, angles = layout.sample(rng)
        _draw_state(ax, agent, cubes, angles, alpha)
    if not layout.random_placement:
        for i, name in enumerate(CUBE_NAMES):
            x, y = layout.cubes[i].xy
            label = "slot" if layout.shuffle else name
            ax.plot(x, y, "+", color="k" if layout.shuffle else _colour(name), ms=6, mew=1)
            if not layout.shuffle:
                ax.annotate(label, (x, y), xytext=(4, -6), textcoords="offset points", fontsize=6)
        ax.plot(*layout.agent.xy, "x", color="k", ms=6)
    title = f"{layout.name}: goal {layout.target}, avoid {', '.join(layout.avoid) or 'none'}"
    if layout.shuffle:
        title += "\n(cubes shuffled over the four slots)"
    _arena(ax, title + f"\n{draws} draws, seed {seed}")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out)
    plt.close(fig)


def plot_demo_paths(
    dataset, out: str | os.PathLike[str], n_layouts: int = 12, seed: int = 0
) -> None:
    """Save a grid of ``n_layouts`` random layouts of ``dataset`` (a
    :class:`~ldmg.cubes.data.CubeDataset`), each with its start state and the agent's path of
    every demonstration on it, coloured by the demo's target cube."""
    plt = _plt()
    rng = np.random.default_rng(seed)
    layouts = np.unique(dataset.layout_ids)
    pick = rng.choice(layouts, size=min(n_layouts, len(layouts)), replace=False)
    cols = 4
    rows = int(np.ceil(len(pick) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.7 * rows), dpi=120, squeeze=False)
    for ax in axes.flat[len(pick) :]:
        ax.axis("off")
    for ax, lid in zip(axes.flat, pick, strict=False):
        eps = np.flatnonzero(dataset.layout_ids == lid)
        s0 = dataset.episode_slice(int(eps[0])).start
        _draw_state(ax, dataset.agent_pos[s0], dataset.cube_pos[s0], dataset.cube_angle[s0], 0.9)
        for e in eps:
            sl = dataset.episode_slice(int(e))
            path = dataset.agent_pos[sl]
            name = CUBE_NAMES[int(dataset.labels[e])]
            ax.plot(path[:, 0], path[:, 1], "-", color=_colour(name), lw=1.2)
            ax.plot(path[-1, 0], path[-1, 1], "o", color=_colour(name), ms=2.5, mec="k", mew=0.3)
        _arena(ax, f"layout {int(lid)}")
    fig.suptitle(
        f"{dataset.n_episodes} demonstrations; paths of {len(pick)} layouts (colour = target cube)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--layout", default="cube_blockade", help="a built-in layout name or a layout .json file"
    )
    parser.add_argument("--out", default="layout.png", help="the PNG to write")
    parser.add_argument("--draws", type=int, default=20, help="jittered draws to overlay")
    parser.add_argument("--seed", type=int, default=0)


def main(args: argparse.Namespace) -> int:
    try:
        draw_layout(args.layout, args.out, draws=args.draws, seed=args.seed)
    except ValueError as exc:
        print(f"ldmg show: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0
