"""Numbers that define the CubeTouch scene (shared by the env, the layouts and the renderer).

Kept in a module of their own so that :mod:`ldmg.benchmarks.cubetouch.sim.layouts` and
:mod:`ldmg.benchmarks.cubetouch.sim.render`
do not need pymunk or gymnasium. :mod:`ldmg.benchmarks.cubetouch.sim.env` re-exports them.
"""

from __future__ import annotations

import math

WORLD = 512  # the world is WORLD x WORLD px, y points down
CUBE_SIZE = 40  # side of each cube, px
AGENT_RADIUS = 20  # the agent is a kinematic disc, px
CUBE_NAMES = ("blue", "red", "green", "yellow")  # index order of the cubes everywhere
CONTROL_HZ = 10  # one env step = one control step
SUBSTEPS = 10  # physics substeps per control step
DT = 1.0 / (CONTROL_HZ * SUBSTEPS)  # 0.01 s per substep

KP = 100.0  # PD gains of the agent's local controller
KD = 20.0
ACC_LIMIT = 1000.0  # px/s^2, per axis

WALL_LO = 5.0  # static walls (segments of radius 2) at 5 and 506 px
WALL_HI = 506.0
WALL_RADIUS = 2.0

CUBE_HALF_DIAGONAL = CUBE_SIZE / math.sqrt(2.0)  # 28.28 px
# A cube centre closer than this to a wall may touch it at some rotation.
CUBE_MARGIN = WALL_LO + WALL_RADIUS + CUBE_HALF_DIAGONAL  # 35.3 px
# Two cubes whose centres are at least this far apart cannot overlap at any rotation.
CUBE_CUBE_CLEARANCE = 2.0 * CUBE_HALF_DIAGONAL  # 56.6 px
# The agent cannot touch a cube whose centre is at least this far away, at any rotation.
AGENT_CUBE_CLEARANCE = AGENT_RADIUS + CUBE_HALF_DIAGONAL  # 48.3 px

# Pure RGB colours (the reference draws with pygame's named colours, which are these).
CUBE_RGB = {
    "blue": (0, 0, 255),
    "red": (255, 0, 0),
    "green": (0, 255, 0),
    "yellow": (255, 255, 0),
}
AGENT_RGB = (0, 0, 0)
BACKGROUND_RGB = (255, 255, 255)


def normalise(p):
    """Pixel coordinates -> the observation's [-1, 1] coordinates: (p / WORLD - 0.5) * 2."""
    return (p / WORLD - 0.5) * 2.0


def action_to_px(a):
    """An action in [-1, 1] -> its target position in px: 0.5 (a + 1) WORLD."""
    return 0.5 * (a + 1.0) * WORLD


def px_to_action(p):
    """Inverse of :func:`action_to_px`."""
    return p / (0.5 * WORLD) - 1.0


# An agent centre closer than this to a wall overlaps the wall (the agent passes through walls,
# being kinematic, but layouts keep it inside them).
AGENT_MARGIN = WALL_LO + WALL_RADIUS + AGENT_RADIUS  # 27 px
