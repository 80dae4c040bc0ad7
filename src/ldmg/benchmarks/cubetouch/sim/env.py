"""``ldmg/CubeTouch-v0``: DynaGuide's four-cube touch scene on pymunk 7 and gymnasium 1.x.

A 512 x 512 px world (y down, zero gravity) with static walls at 5 and 506 px, four movable
40 x 40 px cubes of mass 1 (Blue, Red, Green, Yellow, in that index order) and a kinematic
agent disc of radius 20 px. An action is an absolute target position in [-1, 1]^2, mapped to
pixels by 0.5 (a + 1) 512; each env step runs 10 substeps of 0.01 s (10 Hz control) of the PD
law ``acc = 100 (target - pos) - 20 vel``, clipped to +-1000 px/s^2 per axis, which this env
integrates itself into the agent's velocity. An episode terminates on the first agent-cube
contact (reward 1, ``info["touched"]`` names the cube) or when the agent's centre leaves
[0, 512]^2 (reward -1, ``info["out_of_bounds"]``), and is truncated after
``max_episode_steps`` steps.

``contact`` picks when a contact counts: "substep" (the default) ends the step after the
substep in which the first contact begins; "control_step" (DynaGuide) runs all 10 substeps
and then tests whether the agent overlaps a cube (DynaGuide's ``shapes_collide``), crediting
the cube in contact (the deepest overlap if several), so a graze that ends within the step
is missed.
``layout_redraw`` and ``layout_shuffle`` are handed to :meth:`Layout.sample` on every reset.
"""

from __future__ import annotations

import os
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pymunk
from gymnasium import spaces

from ldmg.benchmarks.cubetouch.sim.constants import (
    ACC_LIMIT,
    AGENT_CUBE_CLEARANCE,
    AGENT_RADIUS,
    CONTROL_HZ,
    CUBE_CUBE_CLEARANCE,
    CUBE_MARGIN,
    CUBE_NAMES,
    CUBE_SIZE,
    DT,
    KD,
    KP,
    SUBSTEPS,
    WALL_HI,
    WALL_LO,
    WALL_RADIUS,
    WORLD,
)
from ldmg.benchmarks.cubetouch.sim.layouts import Layout, get_layout
from ldmg.benchmarks.cubetouch.sim.render import render_state

__all__ = [
    "AGENT_RADIUS",
    "CONTROL_HZ",
    "CUBE_NAMES",
    "CUBE_SIZE",
    "SUBSTEPS",
    "WORLD",
    "CubeTouchEnv",
    "state_obs",
]

OBS_MODES = ("state", "image", "both")
CONTACT_MODES = ("substep", "control_step")
_AGENT_TYPE = 1
_CUBE_TYPE0 = 10
# Bound of the normalised state box: positions inside the world are in [-1, 1]; the agent may
# overshoot the world by one step's travel before the out-of-bounds termination.
_OBS_BOUND = 2.0


def state_obs(agent_pos: np.ndarray, cube_pos: np.ndarray) -> np.ndarray:
    """The state observation: agent xy then the four cube xy, each (p / 512 - 0.5) 2, float32.

    Works on single states ((2,), (4, 2) -> (10,)) and batches ((N, 2), (N, 4, 2) -> (N, 10)).
    """
    agent_pos = np.asarray(agent_pos, np.float64)
    cube_pos = np.asarray(cube_pos, np.float64)
    flat = cube_pos.reshape(*cube_pos.shape[:-2], 2 * cube_pos.shape[-2])
    out = np.concatenate([agent_pos, flat], axis=-1)
    return ((out / WORLD - 0.5) * 2.0).astype(np.float32)


class CubeTouchEnv(gym.Env):
    """The CubeTouch environment. See the module docstring and ``docs/cubes.md``."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}
    # Integrate contact-free substeps without pymunk (identical results, faster); the
    # tests switch it off to check that.
    fast_free_flight = True

    def __init__(
        self,
        obs_mode: str = "state",
        layout: str | os.PathLike[str] | Layout = "random",
        max_episode_steps: int = 400,
        render_mode: str | None = None,
        image_size: int = 128,
        contact: str = "substep",
        layout_redraw: bool = True,
        layout_shuffle: bool = True,
    ) -> None:
        super().__init__()
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode: expected one of {OBS_MODES}, got {obs_mode!r}")
        if contact not in CONTACT_MODES:
            raise ValueError(f"contact: expected one of {CONTACT_MODES}, got {contact!r}")
        for name, flag in (("layout_redraw", layout_redraw), ("layout_shuffle", layout_shuffle)):
            if not isinstance(flag, bool):
                raise ValueError(f"{name}: expected True or False, got {flag!r}")
        self.contact = contact
        self.layout_redraw = layout_redraw
        self.layout_shuffle = layout_shuffle
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: expected None or 'rgb_array', got {render_mode!r}")
        if int(max_episode_steps) < 1:
            raise ValueError(f"max_episode_steps: must be >= 1, got {max_episode_steps!r}")
        self.obs_mode = obs_mode
        self.render_mode = render_mode
        self.image_size = int(image_size)
        self.max_episode_steps = int(max_episode_steps)
        self.layout: Layout = get_layout(layout)

        state_space = spaces.Box(-_OBS_BOUND, _OBS_BOUND, shape=(10,), dtype=np.float32)
        image_space = spaces.Box(
            0, 255, shape=(self.image_size, self.image_size, 3), dtype=np.uint8
        )
        if obs_mode == "state":
            self.observation_space = state_space
        elif obs_mode == "image":
            self.observation_space = image_space
        else:
            self.observation_space = spaces.Dict({"state": state_space, "image": image_space})
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

        self._space: pymunk.Space | None = None
        self._agent: pymunk.Body | None = None
        self._cubes: list[pymunk.Body] = []
        self._boxes: list[pymunk.Poly] = []
        self._cube_xy: list[tuple[float, float]] = []
        self._cubes_at_rest = False
        self._state_cache: dict[str, np.ndarray] | None = None
        # An agent centre farther than this from every cube centre cannot touch a cube at any
        # rotation (squared, 4 px to spare). Like chipmunk, which tests for contacts at the end
        # of each substep, the fast path tests the substep end positions.
        self._reach2 = (AGENT_CUBE_CLEARANCE + 4.0) ** 2
        self._touched = -1
        self._contact_began = False
        self._steps = 0

    # ------------------------------------------------------------------ simulation

    def _build(
        self,
        agent_pos: np.ndarray,
        agent_vel: np.ndarray,
        cube_pos: np.ndarray,
        cube_angle: np.ndarray,
    ) -> None:
        """A fresh pymunk space in the given state (no stale contacts from a past episode)."""
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        # DynaGuide's value. pymunk's damping is the fraction of velocity kept per second, so 0
        # stops a pushed cube at once; it only matters after a contact, which ends the episode.
        space.damping = 0.0
        lo, hi = WALL_LO, WALL_HI
        for a, b in (
            ((lo, hi), (lo, lo)),
            ((lo, lo), (hi, lo)),
            ((hi, lo), (hi, hi)),
            ((lo, hi), (hi, hi)),
        ):
            space.add(pymunk.Segment(space.static_body, a, b, WALL_RADIUS))

        agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        agent.position = (float(agent_pos[0]), float(agent_pos[1]))
        agent.velocity = (float(agent_vel[0]), float(agent_vel[1]))
        disc = pymunk.Circle(agent, AGENT_RADIUS)
        disc.collision_type = _AGENT_TYPE
        space.add(agent, disc)

        cubes, boxes = [], []
        moment = pymunk.moment_for_box(1.0, (CUBE_SIZE, CUBE_SIZE))
        for i in range(4):
            body = pymunk.Body(1.0, moment)
            body.position = (float(cube_pos[i, 0]), float(cube_pos[i, 1]))
            body.angle = float(cube_angle[i])
            box = pymunk.Poly.create_box(body, (CUBE_SIZE, CUBE_SIZE))
            box.collision_type = _CUBE_TYPE0 + i
            space.add(body, box)
            space.on_collision(_AGENT_TYPE, _CUBE_TYPE0 + i, begin=self._on_touch, data=i)
            cubes.append(body)
            boxes.append(box)

        self._space, self._agent, self._cubes = space, agent, cubes
        self._boxes = boxes
        self._cube_xy = [(float(x), float(y)) for x, y in cube_pos]
        # The fast path assumes the cubes stay at rest until the agent touches one: true unless
        # a cube starts touching another cube or a wall (no layout draws such states).
        gaps = np.linalg.norm(cube_pos[:, None] - cube_pos[None], axis=-1)[np.triu_indices(4, 1)]
        self._cubes_at_rest = bool(
            gaps.min() >= CUBE_CUBE_CLEARANCE
            and cube_pos.min() >= CUBE_MARGIN
            and cube_pos.max() <= WORLD - CUBE_MARGIN
        )
        self._state_cache = None
        self._touched = -1
        self._contact_began = False

    def _on_touch(self, arbiter: pymunk.Arbiter, space: pymunk.Space, index: int) -> None:
        self._contact_began = True
        if self._touched < 0 and self.contact == "substep":
            self._touched = index

    def _touching(self) -> int:
        """The cube the agent's disc overlaps now, the deepest if several; -1 for none.

        DynaGuide asks ``shapes_collide``; pymunk 7.4's raises an AssertionError when the
        shapes do not touch, so the same test is made with the box's signed distance to the
        disc's centre (overlap when it is below the radius; the two agree on every one of
        20,000 random placements)."""
        assert self._agent is not None
        centre = self._agent.position
        best, depth = -1, 0.0
        for i, box in enumerate(self._boxes):
            d = box.point_query(centre).distance - AGENT_RADIUS
            if d < 0 and (best < 0 or d < depth):
                best, depth = i, d
        return best

    def _simulate(self, target_px: tuple[float, float]) -> None:
        """One control step: SUBSTEPS PD substeps toward ``target_px``. With ``contact=
        "substep"`` it stops after the substep of the episode's first agent-cube contact
        (stepping on after termination runs full steps; gymnasium leaves that undefined); with
        "control_step" it runs all substeps and then tests for an overlap.

        Free flight is computed without pymunk: before any contact the cubes are at rest, and a
        kinematic body's substep is exactly ``p += v dt``, so when no substep position comes
        within reach of a cube the agent is integrated here in plain floats (the same double
        arithmetic chipmunk does) and only the final state is handed to pymunk. Otherwise the
        step is run in pymunk, substep by substep, from its start. (Once a contact has begun
        without ending the episode, possible only with "control_step", the pushed cubes may
        move, and every later step runs in pymunk.)
        """
        agent, space = self._agent, self._space
        assert agent is not None and space is not None
        tx, ty = target_px
        if self.fast_free_flight and self._touched < 0 and self._cubes_at_rest:
            px, py = agent.position
            vx, vy = agent.velocity
            reach = self._reach2
            clear = True
            for _ in range(SUBSTEPS):
                ax = KP * (tx - px) - KD * vx
                ay = KP * (ty - py) - KD * vy
                ax = ACC_LIMIT if ax > ACC_LIMIT else (-ACC_LIMIT if ax < -ACC_LIMIT else ax)
                ay = ACC_LIMIT if ay > ACC_LIMIT else (-ACC_LIMIT if ay < -ACC_LIMIT else ay)
                vx = vx + ax * DT
                vy = vy + ay * DT
                px = px + vx * DT
                py = py + vy * DT
                for cx, cy in self._cube_xy:
                    if (px - cx) * (px - cx) + (py - cy) * (py - cy) < reach:
                        clear = False
                        break
                if not clear:
                    break
            if clear:
                agent.position = (px, py)
                agent.velocity = (vx, vy)
                return
        untouched = self._touched < 0
        for _ in range(SUBSTEPS):
            px, py = agent.position
            vx, vy = agent.velocity
            ax = KP * (tx - px) - KD * vx
            ay = KP * (ty - py) - KD * vy
            ax = ACC_LIMIT if ax > ACC_LIMIT else (-ACC_LIMIT if ax < -ACC_LIMIT else ax)
            ay = ACC_LIMIT if ay > ACC_LIMIT else (-ACC_LIMIT if ay < -ACC_LIMIT else ay)
            agent.velocity = (vx + ax * DT, vy + ay * DT)
            space.step(DT)
            if untouched and self._touched >= 0:
                break
        if self.contact == "control_step":
            if untouched:
                self._touched = self._touching()
            if self._contact_began:
                self._cubes_at_rest = False

    # ------------------------------------------------------------------ state access

    def get_full_state(self) -> dict[str, np.ndarray]:
        """The physical state: ``agent_pos`` (2,), ``agent_vel`` (2,), ``cube_pos`` (4, 2) in px
        (px/s for the velocity) and ``cube_angle`` (4,) in radians, float64 copies."""
        return {k: v.copy() for k, v in self._read_state().items()}

    def _read_state(self) -> dict[str, np.ndarray]:
        # Read from pymunk once per step (cached until the next step or reset).
        if self._state_cache is None:
            if self._agent is None:
                raise RuntimeError("call reset() first")
            self._state_cache = {
                "agent_pos": np.array(self._agent.position, dtype=np.float64),
                "agent_vel": np.array(self._agent.velocity, dtype=np.float64),
                "cube_pos": np.array([c.position for c in self._cubes], dtype=np.float64),
                "cube_angle": np.array([c.angle for c in self._cubes], dtype=np.float64),
            }
        return self._state_cache

    def set_full_state(self, state: dict[str, Any]) -> None:
        """Put the scene in ``state`` (the keys of :meth:`get_full_state`; ``agent_vel``
        defaults to zero, cubes start at rest). Resets the step counter."""
        agent_pos = np.asarray(state["agent_pos"], np.float64).reshape(2)
        agent_vel = np.asarray(state.get("agent_vel", np.zeros(2)), np.float64).reshape(2)
        cube_pos = np.asarray(state["cube_pos"], np.float64).reshape(4, 2)
        cube_angle = np.asarray(state["cube_angle"], np.float64).reshape(4)
        self._build(agent_pos, agent_vel, cube_pos, cube_angle)
        self._steps = 0

    # ------------------------------------------------------------------ gymnasium API

    def _obs(self) -> Any:
        s = self._read_state()
        if self.obs_mode == "state":
            return state_obs(s["agent_pos"], s["cube_pos"])
        image = render_state(s["agent_pos"], s["cube_pos"], s["cube_angle"], self.image_size)
        if self.obs_mode == "image":
            return image
        return {"state": state_obs(s["agent_pos"], s["cube_pos"]), "image": image}

    def _info(self, out_of_bounds: bool = False) -> dict[str, Any]:
        touched = CUBE_NAMES[self._touched] if self._touched >= 0 else None
        return {
            "touched": touched,
            "touched_index": int(self._touched),
            "out_of_bounds": bool(out_of_bounds),
            "is_success": touched == self.layout.target,
            "steps": self._steps,
            "layout": self.layout.name,
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Start an episode. ``options`` may hold ``"layout"`` (a name, path or
        :class:`Layout`; it becomes the active layout) and/or ``"state"`` (a full state as
        :meth:`get_full_state` returns, used instead of a draw from the layout)."""
        super().reset(seed=seed)
        options = options or {}
        if options.get("layout") is not None:
            self.layout = get_layout(options["layout"])
        if options.get("state") is not None:
            self.set_full_state(options["state"])
        else:
            agent, cubes, angles = self.layout.sample(
                self.np_random, redraw=self.layout_redraw, shuffle=self.layout_shuffle
            )
            self._build(agent, np.zeros(2), cubes, angles)
            self._steps = 0
        return self._obs(), self._info()

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self._agent is None:
            raise RuntimeError("call reset() first")
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        target = 0.5 * (a + 1.0) * WORLD
        self._simulate((float(target[0]), float(target[1])))
        self._state_cache = None
        self._steps += 1
        px, py = self._agent.position
        out = not (0.0 <= px <= WORLD and 0.0 <= py <= WORLD)
        touched = self._touched >= 0
        reward = 1.0 if touched else (-1.0 if out else 0.0)
        terminated = touched or out
        truncated = (not terminated) and self._steps >= self.max_episode_steps
        return self._obs(), reward, terminated, truncated, self._info(out_of_bounds=out)

    def render(self) -> np.ndarray | None:
        """With ``render_mode="rgb_array"``: the current frame at the world's full 512 x 512."""
        if self.render_mode is None:
            return None
        s = self._read_state()
        return render_state(s["agent_pos"], s["cube_pos"], s["cube_angle"], WORLD)

    def close(self) -> None:
        self._space = None
        self._agent = None
        self._cubes = []
        self._boxes = []
        self._state_cache = None
