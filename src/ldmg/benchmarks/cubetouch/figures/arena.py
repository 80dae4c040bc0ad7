"""The one drawing module for the CubeTouch arena on matplotlib axes: walls and axes, cubes,
the agent, a layout's start regions and nominal positions, and agent paths.

One colour table, from :data:`ldmg.benchmarks.cubetouch.sim.constants.CUBE_RGB`: cube faces are the
env's own
colours (:data:`CUBE_FACE`); lines and markers (trajectories, jitter boxes) are the same hues
darkened by :data:`LINE_SHADE` so that green and yellow read on white (:data:`CUBE_LINE`);
a path that touched no cube is :data:`NONE_LINE`. Nothing here computes data or saves files.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from matplotlib.axes import Axes
from matplotlib.patches import Circle, Polygon, Rectangle

from ldmg.benchmarks.cubetouch.sim.constants import (
    AGENT_RADIUS,
    AGENT_RGB,
    CUBE_NAMES,
    CUBE_RGB,
    WALL_HI,
    WALL_LO,
    WORLD,
)
from ldmg.benchmarks.cubetouch.sim.layouts import Layout
from ldmg.benchmarks.cubetouch.sim.render import cube_corners

__all__ = [
    "AGENT_FACE",
    "CUBE_FACE",
    "CUBE_LINE",
    "LINE_SHADE",
    "NONE_LINE",
    "draw_agent",
    "draw_cubes",
    "draw_path",
    "draw_start_regions",
    "draw_state",
    "draw_trajectories",
    "mark_nominal",
    "outcome_colour",
    "outcome_name",
    "style_arena",
]

RGB = tuple[float, float, float]

LINE_SHADE = 0.7
CUBE_FACE: dict[str, RGB] = {n: (r / 255, g / 255, b / 255) for n, (r, g, b) in CUBE_RGB.items()}
CUBE_LINE: dict[str, RGB] = {
    n: (LINE_SHADE * r, LINE_SHADE * g, LINE_SHADE * b) for n, (r, g, b) in CUBE_FACE.items()
}
NONE_LINE: RGB = (0.35, 0.35, 0.35)
AGENT_FACE: RGB = (AGENT_RGB[0] / 255, AGENT_RGB[1] / 255, AGENT_RGB[2] / 255)
TICKS = (0, 128, 256, 384, 512)


def outcome_name(outcome: int) -> str:
    """The name of the cube an episode touched (its index in CUBE_NAMES), or "none" for -1."""
    return CUBE_NAMES[outcome] if outcome >= 0 else "none"


def outcome_colour(outcome: int | str) -> RGB:
    """The line colour of an outcome: a cube index or name, or -1 / "none"."""
    name = outcome if isinstance(outcome, str) else outcome_name(int(outcome))
    return CUBE_LINE.get(name, NONE_LINE)


def style_arena(
    ax: Axes,
    title: str = "",
    *,
    walls: bool = True,
    labelsize: float = 6,
    title_size: float = 8,
) -> None:
    """The world's frame: 0..WORLD px on both axes, y pointing down as in the env's images,
    equal aspect, ticks every 128 px; the walls as a grey square if ``walls``."""
    if walls:
        side = WALL_HI - WALL_LO
        ax.add_patch(Rectangle((WALL_LO, WALL_LO), side, side, fill=False, lw=1.5, ec="0.5"))
    ax.set_xlim(0, WORLD)
    ax.set_ylim(WORLD, 0)
    ax.set_aspect("equal")
    ax.set_xticks(TICKS)
    ax.set_yticks(TICKS)
    ax.tick_params(labelsize=labelsize, length=2)
    if title:
        ax.set_title(title, fontsize=title_size)


def draw_cubes(
    ax: Axes,
    cube_xy: np.ndarray,
    cube_angle: np.ndarray,
    *,
    alpha: float = 1.0,
    edge: float = 0.0,
    zorder: float | None = None,
) -> None:
    """The four cubes (4, 2) px at angles (4,) rad, filled with CUBE_FACE; ``edge``: width of
    a black outline (0: none)."""
    corners = cube_corners(np.asarray(cube_xy, np.float64), np.asarray(cube_angle, np.float64))
    for i, name in enumerate(CUBE_NAMES):
        ax.add_patch(
            Polygon(
                corners[i],
                closed=True,
                fc=CUBE_FACE[name],
                alpha=alpha,
                ec="k" if edge else "none",
                lw=edge,
                zorder=zorder,
            )
        )


def draw_agent(ax: Axes, xy: np.ndarray, *, alpha: float = 1.0) -> None:
    """The agent: a disc of radius AGENT_RADIUS at ``xy`` (2,) px."""
    ax.add_patch(Circle(tuple(np.asarray(xy, np.float64)), AGENT_RADIUS, fc=AGENT_FACE,
                        alpha=alpha, ec="none"))  # fmt: skip


def draw_state(
    ax: Axes, agent: np.ndarray, cube_xy: np.ndarray, cube_angle: np.ndarray, alpha: float = 1.0
) -> None:
    """A full scene state: the cubes, then the agent on top."""
    draw_cubes(ax, cube_xy, cube_angle, alpha=alpha)
    draw_agent(ax, agent, alpha=alpha)


def draw_start_regions(ax: Axes, layout: Layout, zorder: float = 2) -> None:
    """The layout's start regions: each cube's jitter box dotted in its line colour (not for
    shuffled slots), the agent's dashed in black (at least 2 px); nothing for random
    placement."""
    if layout.random_placement:
        return
    for i, spec in enumerate(layout.cubes):
        jx, jy = spec.jitter
        if (jx or jy) and not layout.shuffle:
            corner = (spec.xy[0] - jx, spec.xy[1] - jy)
            ec = CUBE_LINE[CUBE_NAMES[i]]
            box = Rectangle(corner, 2 * jx, 2 * jy, fill=False, ls=":", lw=0.8, ec=ec)
            box.set_zorder(zorder)
            ax.add_patch(box)
    jx, jy = layout.agent.jitter
    corner = (layout.agent.xy[0] - jx, layout.agent.xy[1] - jy)
    w, h = max(2 * jx, 2.0), max(2 * jy, 2.0)
    ax.add_patch(Rectangle(corner, w, h, fill=False, ls="--", lw=1.0, ec="k", zorder=zorder))


def mark_nominal(ax: Axes, layout: Layout) -> None:
    """The layout's nominal positions: "+" per cube (named, or black "slot" marks when
    shuffled), "x" for the agent; nothing for random placement."""
    if layout.random_placement:
        return
    for i, name in enumerate(CUBE_NAMES):
        x, y = layout.cubes[i].xy
        ax.plot(x, y, "+", color="k" if layout.shuffle else CUBE_LINE[name], ms=6, mew=1)
        if not layout.shuffle:
            ax.annotate(name, (x, y), xytext=(4, -6), textcoords="offset points", fontsize=6)
    ax.plot(*layout.agent.xy, "x", color="k", ms=6)


def draw_path(
    ax: Axes,
    path: np.ndarray,
    colour: RGB | str,
    *,
    lw: float = 1.0,
    alpha: float = 1.0,
    dots: float = 0.0,
    end_size: float = 0.0,
    end_edge: float = 0.0,
    zorder: float | None = None,
) -> None:
    """One agent path (T, 2) px. dots: size of a dot at every point (0: none); end_size: size
    of an opaque dot at the last point (0: none), outlined black ``end_edge`` wide if > 0."""
    path = np.asarray(path, np.float64)
    ax.plot(path[:, 0], path[:, 1], "-", color=colour, lw=lw, alpha=alpha,
            marker="." if dots else None, ms=dots, zorder=zorder)  # fmt: skip
    if end_size:
        edge = {"mec": "k", "mew": end_edge} if end_edge else {}
        ax.plot(path[-1, 0], path[-1, 1], "o", color=colour, ms=end_size,
                zorder=None if zorder is None else zorder + 1, **edge)  # fmt: skip


def draw_trajectories(
    ax: Axes,
    paths: Iterable[np.ndarray],
    outcomes: Iterable[int],
    *,
    lw: float = 0.9,
    alpha: float = 1.0,
    end_size: float = 0.0,
    end_edge: float = 0.0,
    zorder: float | None = None,
) -> None:
    """Agent paths, each in the line colour of its outcome (cube index, -1: none); the other
    arguments as :func:`draw_path`."""
    for path, out in zip(paths, outcomes, strict=True):
        draw_path(ax, path, outcome_colour(int(out)), lw=lw, alpha=alpha, end_size=end_size,
                  end_edge=end_edge, zorder=zorder)  # fmt: skip
