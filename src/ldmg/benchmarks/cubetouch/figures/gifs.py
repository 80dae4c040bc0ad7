"""Rollout GIFs: a few rollouts per method, animated (PIL, in the arena's colours).

The trajectories are the cells' own; the cubes are redrawn from each episode's seed.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ldmg.benchmarks.cubetouch.evaluation.field import FIELD_METHODS
from ldmg.benchmarks.cubetouch.evaluation.rollout import episode_seed
from ldmg.benchmarks.cubetouch.figures import arena
from ldmg.benchmarks.cubetouch.figures.common import index_cells
from ldmg.benchmarks.cubetouch.sim.constants import (
    AGENT_RADIUS,
    AGENT_RGB,
    BACKGROUND_RGB,
    CUBE_NAMES,
    WORLD,
)
from ldmg.benchmarks.cubetouch.sim.layouts import Layout, get_layout
from ldmg.benchmarks.cubetouch.sim.render import cube_corners
from ldmg.harness.results import METHOD_LABELS

if TYPE_CHECKING:
    from ldmg.benchmarks.cubetouch.figures.common import CellsArg

__all__ = ["episode_start", "write_rollout_gif"]


def episode_start(layout: str | Layout, seed: int, i: int) -> tuple[np.ndarray, ...]:
    """The start state (agent (2,), cubes (4, 2), angles (4,)) of episode i of a cell with
    seed ``seed`` on ``layout`` (what ``CubeTouchEnv.reset(seed=episode_seed(seed, i))``
    draws)."""
    from gymnasium.utils import seeding

    rng, _ = seeding.np_random(episode_seed(seed, i))
    return get_layout(layout).sample(rng)


def _rgb255(c: tuple[float, float, float]) -> tuple[int, int, int]:
    return (round(255 * c[0]), round(255 * c[1]), round(255 * c[2]))


# The GIF's fixed palette (frames are drawn in "P" mode with these indices, no quantising):
# background, agent, a running trail, tile frames, then the arena's cube faces and the line
# colours of the outcomes.
_BACKGROUND, _AGENT, _TRAIL, _FRAME = 0, 1, 2, 3
_OUTCOMES = (*CUBE_NAMES, "none")
_PALETTE = [
    BACKGROUND_RGB, AGENT_RGB, (0x77, 0x77, 0x77), (0xA0, 0xA0, 0xA0),
    *(_rgb255(arena.CUBE_FACE[n]) for n in CUBE_NAMES),
    *(_rgb255(arena.outcome_colour(n)) for n in _OUTCOMES),
]  # fmt: skip
_FACE_INDEX = {n: 4 + i for i, n in enumerate(CUBE_NAMES)}
_LINE_INDEX = {n: 4 + len(CUBE_NAMES) + i for i, n in enumerate(_OUTCOMES)}


def _gif_palette() -> list[int]:
    flat = [v for rgb in _PALETTE for v in rgb]
    return flat + [0] * (768 - len(flat))


def write_rollout_gif(
    cells: CellsArg,
    path: str | os.PathLike[str],
    layout: str,
    methods: Sequence[str] = ("none", *FIELD_METHODS),
    n_per_method: int = 3,
    stride: int = 3,
    tile: int = 160,
    fps: int = 15,
) -> Path:
    """An animated GIF: one column per method (those of ``methods`` with trajectories in
    ``cells``), ``n_per_method`` rollouts (episodes 0, 1, ...)
    per column, every ``stride``-th control step. The cubes are redrawn from each episode's
    seed (they do not move before the first contact, which ends the episode); a rollout's
    trail turns the colour of the cube it touched when it ends. Returns the path."""
    from PIL import Image, ImageDraw

    idx = index_cells(cells)
    cols = []
    for m in methods:
        cell = idx.get((layout, m))
        if cell is None or not cell.trajectories:
            continue
        rows = []
        for i in range(min(n_per_method, cell.runs)):
            agent, cubes, angles = episode_start(layout, cell.seed, i)
            traj = cell.trajectories[i]
            if not np.allclose(traj[0], agent):  # run with explicit start states: no cubes
                raise ValueError(f"{layout}/{m} episode {i}: start does not match its seed")
            rows.append((traj, cubes, angles, arena.outcome_name(int(cell.outcomes[i]))))
        cols.append((m, rows))
    if not cols:
        raise ValueError(f"no trajectories for layout {layout!r}")
    n_rows = max(len(r) for _, r in cols)
    longest = max(len(t) for _, rows in cols for t, *_ in rows)
    sc = tile / WORLD
    rad = AGENT_RADIUS * sc
    background = Image.new("P", (tile * len(cols), tile * n_rows), _BACKGROUND)
    background.putpalette(_gif_palette())
    draw = ImageDraw.Draw(background)
    for c, (_, rows) in enumerate(cols):
        for r, (_, cubes, angles, _) in enumerate(rows):
            off = np.array([c * tile, r * tile], np.float64)
            corners = cube_corners(cubes, angles) * sc + off
            for i, name in enumerate(CUBE_NAMES):
                draw.polygon([tuple(q) for q in corners[i].tolist()], fill=_FACE_INDEX[name])
            draw.rectangle([*off, *(off + tile - 1)], outline=_FRAME)
    frames = []
    for t in [*range(0, longest - 1, stride), longest - 1]:
        frame = background.copy()
        draw = ImageDraw.Draw(frame)
        for c, (m, rows) in enumerate(cols):
            for r, (traj, _, _, out) in enumerate(rows):
                tt = min(t, len(traj) - 1)
                done = tt >= len(traj) - 1
                off = np.array([c * tile, r * tile], np.float64)
                pts = traj[: tt + 1] * sc + off
                colour = _LINE_INDEX[out] if done else _TRAIL
                if len(pts) > 1:
                    draw.line([tuple(q) for q in pts.tolist()], fill=colour, width=2)
                x, y = pts[-1]
                draw.ellipse([x - rad, y - rad, x + rad, y + rad], fill=_AGENT)
                label = f"{METHOD_LABELS.get(m, m)} #{r}" + (f": {out}" if done else "")
                draw.text((off[0] + 3, off[1] + 2), label, fill=_AGENT)
        frames.append(frame)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    durations = [int(1000 / fps)] * (len(frames) - 1) + [1500]
    frames[0].save(p, save_all=True, append_images=frames[1:], duration=durations, loop=0)
    return p
