"""Offscreen rendering of a CubeTouch state: a pure function of (agent xy, cube xy, cube angle).

Drawn with PIL at the world's 512 x 512 px (white background, the four cubes as filled
rotated squares in pure blue / red / green / yellow, the agent as a black disc on top), then
reduced to the requested size by area averaging (PIL's BOX filter), which antialiases. No
display, no pygame. The dataset never stores images: models render them from the stored
states with these same functions.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from ldmg.cubes.constants import (
    AGENT_RADIUS,
    AGENT_RGB,
    BACKGROUND_RGB,
    CUBE_NAMES,
    CUBE_RGB,
    CUBE_SIZE,
    WORLD,
)

__all__ = ["cube_corners", "render_batch", "render_state"]

_LOCAL_CORNERS = 0.5 * CUBE_SIZE * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)


def cube_corners(cube_xy: np.ndarray, cube_angle: np.ndarray) -> np.ndarray:
    """World corners (..., 4, 2) of cubes at ``cube_xy`` (..., 2) rotated by ``cube_angle`` (...)
    (pymunk's convention: world = centre + R(angle) local)."""
    c, s = np.cos(cube_angle)[..., None], np.sin(cube_angle)[..., None]
    lx, ly = _LOCAL_CORNERS[:, 0], _LOCAL_CORNERS[:, 1]
    x = cube_xy[..., 0:1] + c * lx - s * ly
    y = cube_xy[..., 1:2] + s * lx + c * ly
    return np.stack([x, y], axis=-1)


def render_state(
    agent_xy: np.ndarray,
    cube_xy: np.ndarray,
    cube_angle: np.ndarray,
    size: int = 128,
) -> np.ndarray:
    """The scene as a uint8 (size, size, 3) RGB image. Inputs in px / radians."""
    img = Image.new("RGB", (WORLD, WORLD), BACKGROUND_RGB)
    draw = ImageDraw.Draw(img)
    corners = cube_corners(np.asarray(cube_xy, np.float64), np.asarray(cube_angle, np.float64))
    for i, name in enumerate(CUBE_NAMES):
        draw.polygon([tuple(p) for p in corners[i].tolist()], fill=CUBE_RGB[name])
    ax, ay = (float(v) for v in np.asarray(agent_xy, np.float64))
    r = AGENT_RADIUS
    draw.ellipse([ax - r, ay - r, ax + r, ay + r], fill=AGENT_RGB)
    if size != WORLD:
        img = img.resize((size, size), resample=Image.Resampling.BOX)
    return np.asarray(img, dtype=np.uint8)


def render_batch(
    agent_xy: np.ndarray,
    cube_xy: np.ndarray,
    cube_angle: np.ndarray,
    size: int = 128,
) -> np.ndarray:
    """:func:`render_state` over a batch: (B, 2), (B, 4, 2), (B, 4) -> (B, size, size, 3)."""
    agent_xy = np.asarray(agent_xy).reshape(-1, 2)
    cube_xy = np.asarray(cube_xy).reshape(-1, 4, 2)
    cube_angle = np.asarray(cube_angle).reshape(-1, 4)
    out = np.empty((len(agent_xy), size, size, 3), dtype=np.uint8)
    for b in range(len(agent_xy)):
        out[b] = render_state(agent_xy[b], cube_xy[b], cube_angle[b], size)
    return out
