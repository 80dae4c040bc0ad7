"""Scripted IK skills for every articulated task of CALVIN's table D.

A skill is a list of phases, each a TCP target (position and Euler angles, world frame) and a
gripper command, placed relative to the landmarks of
:func:`ldmg.benchmarks.calvin.sim.scene.landmarks` at
the demonstration's start. A proportional controller turns the error into CALVIN's relative
actions (clipped to [-1, 1]); Gaussian noise is added to the six motion dimensions. A phase
ends when the TCP is within its tolerance or after its step budget; the demonstration ends at
the oracle's first completed task (or after ``max_steps``) and is labelled by the oracle.

Skills and their starts (:func:`sample_scene`): ``slide_left`` / ``slide_right`` grasp the
door's handle from above and slide it (door starting low / high), ``open_drawer`` hooks the
closed fingers behind the drawer's handle and pulls, ``close_drawer`` pushes the open drawer
in, ``switch_on`` pushes the switch's lever up from below, ``switch_off`` pushes it down from
above, ``press_button`` presses the button (``turn_on_led`` or ``turn_off_led`` by the LED's
state).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ldmg.benchmarks.calvin.sim.env import ACTION_SCALE, CalvinTableEnv
from ldmg.benchmarks.calvin.sim.scene import INITIAL_JOINTS, JOINT_RANGES
from ldmg.benchmarks.calvin.sim.tasks import NONE

__all__ = ["SKILLS", "Demo", "Phase", "expected_task", "plan", "run_skill", "sample_scene"]

SKILLS = (
    "slide_left",
    "slide_right",
    "open_drawer",
    "close_drawer",
    "switch_on",
    "switch_off",
    "press_button",
)
DOWN_X = np.array([np.pi, 0.0, np.pi / 2])  # TCP pointing down, fingers apart along world x
# DOWN_X tilted by 0.7 rad toward +y (reaches the raised switch, at the arm's limit)
TILTED_X = np.array([np.pi, -0.7, np.pi / 2])
SWITCH_AXIS = np.array([0.0, 0.5, np.sqrt(3) / 2])  # the switch's motion for +q (world)


@dataclass(frozen=True)
class Phase:
    """Drive the TCP to ``pos`` (3,) / ``euler`` (3,) with gripper ``grip`` (+1 open, -1
    closed); done within ``tol`` m or after ``steps`` steps (``hold``: always ``steps``)."""

    pos: np.ndarray
    euler: np.ndarray
    grip: float
    tol: float = 0.01
    steps: int = 40
    hold: bool = False


@dataclass
class Demo:
    """One demonstration: per-step ``robot_obs`` (T, 15), ``scene_obs`` (T, 6) (the
    observation before each action), ``action`` (T, 7); its ``outcome`` (a task or none)."""

    skill: str
    robot_obs: np.ndarray
    scene_obs: np.ndarray
    action: np.ndarray
    outcome: str
    start_scene: np.ndarray
    start_joints: np.ndarray
    final_robot_obs: np.ndarray | None = None
    """the observation after the last action (15,) (the demo's last frame)"""
    final_scene_obs: np.ndarray | None = None
    """the scene state after the last action (6,)"""

    @property
    def length(self) -> int:
        return len(self.action)

    @property
    def success(self) -> bool:
        return self.outcome == expected_task(self.skill, self.start_scene)


def expected_task(skill: str, scene_obs: np.ndarray) -> str:
    """The oracle task that ``skill`` is meant to complete from the scene state (6,)."""
    return {
        "slide_left": "move_slider_left",
        "slide_right": "move_slider_right",
        "open_drawer": "open_drawer",
        "close_drawer": "close_drawer",
        "switch_on": "turn_on_lightbulb",
        "switch_off": "turn_off_lightbulb",
        "press_button": "turn_off_led" if scene_obs[5] > 0.5 else "turn_on_led",
    }[skill]


def sample_scene(skill: str, rng: np.random.Generator) -> np.ndarray:
    """A start scene state (6,) from which ``skill`` can complete its task; the other
    articulations are drawn at random (the lightbulb follows the switch)."""
    door_hi, drawer_hi = JOINT_RANGES["base__slide"][1], JOINT_RANGES["base__drawer"][1]
    switch_hi = JOINT_RANGES["base__switch"][1]
    door = {
        "slide_left": rng.uniform(0.0, 0.10),
        "slide_right": rng.uniform(0.18, door_hi),
    }.get(skill, rng.uniform(0.0, door_hi))
    drawer = {
        "open_drawer": rng.uniform(0.0, 0.06),
        "close_drawer": rng.uniform(0.16, drawer_hi),
    }.get(skill, rng.uniform(0.0, drawer_hi))
    on = {"switch_on": False, "switch_off": True}.get(skill, bool(rng.integers(2)))
    switch = switch_hi if on else 0.0
    led = float(rng.integers(2))
    return np.array([door, drawer, 0.0, switch, float(on), led])


def plan(skill: str, marks: dict[str, np.ndarray]) -> list[Phase]:
    """The phases of ``skill`` given the landmarks (world (3,) each) at the start."""
    up = np.array([0.0, 0.0, 1.0])
    if skill in ("slide_left", "slide_right"):
        # the grasp point: up the (tilted) handle bar, fingers either side of it along x
        g = marks["door_handle"] + np.array([0.0, 0.02, 0.035])
        dx = -0.22 if skill == "slide_left" else 0.22
        return [
            Phase(g + 0.08 * up, DOWN_X, 1.0, tol=0.015),
            Phase(g, DOWN_X, 1.0, tol=0.006),
            Phase(g, DOWN_X, -1.0, steps=6, hold=True),
            Phase(g + np.array([dx, 0.0, 0.0]), DOWN_X, -1.0, steps=60),
        ]
    if skill == "open_drawer":
        # closed fingers in the gap between the handle bar and the drawer's front, then pull
        h = marks["drawer_handle"] + np.array([0.0, 0.04, 0.0])
        return [
            Phase(h + 0.10 * up, DOWN_X, -1.0, tol=0.015),
            Phase(h - 0.005 * up, DOWN_X, -1.0, tol=0.006),
            Phase(h + np.array([0.0, -0.25, 0.0]), DOWN_X, -1.0, steps=60),
        ]
    if skill == "close_drawer":
        h = marks["drawer_handle"] + np.array([0.0, -0.05, 0.0])
        return [
            Phase(h + 0.08 * up, DOWN_X, -1.0, tol=0.015),
            Phase(h, DOWN_X, -1.0, tol=0.008),
            Phase(h + np.array([0.0, 0.25, 0.0]), DOWN_X, -1.0, steps=60),
        ]
    if skill == "switch_on":
        # the lever's left end: its middle is at the edge of the arm's reach
        s = marks["switch"] + np.array([-0.045, 0.0, 0.0])
        start = s + np.array([0.0, -0.03, -0.035])
        return [
            Phase(start + np.array([0.0, -0.04, 0.0]), DOWN_X, -1.0, tol=0.01),
            Phase(start, DOWN_X, -1.0, tol=0.006),
            Phase(start + 0.12 * SWITCH_AXIS, DOWN_X, -1.0, steps=40),
        ]
    if skill == "switch_off":
        s = marks["switch"] + np.array([-0.045, 0.0, 0.0])
        start = s + np.array([0.0, 0.025, 0.022])
        return [
            Phase(start + 0.04 * up, TILTED_X, -1.0, tol=0.01),
            Phase(start, TILTED_X, -1.0, tol=0.006),
            Phase(start - 0.12 * SWITCH_AXIS, TILTED_X, -1.0, steps=40),
        ]
    if skill == "press_button":
        b = marks["button"]
        return [
            Phase(b + 0.08 * up, DOWN_X, -1.0, tol=0.01),
            Phase(b - 0.004 * up, DOWN_X, -1.0, steps=30),
        ]
    raise ValueError(f"skill: expected one of {SKILLS}, got {skill!r}")


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def run_skill(
    env: CalvinTableEnv,
    skill: str,
    rng: np.random.Generator,
    scene_obs: np.ndarray | None = None,
    joints: np.ndarray | None = None,
    noise: float = 0.1,
    max_steps: int = 120,
) -> Demo:
    """Run ``skill`` once from ``scene_obs`` (6,) and arm ``joints`` (7,) (the nominal
    start when None) with action noise of std ``noise``; see the module doc."""
    scene_obs = sample_scene(skill, rng) if scene_obs is None else np.asarray(scene_obs, float)
    joints = np.asarray(INITIAL_JOINTS if joints is None else joints, float)
    obs, _ = env.reset(
        options={"scene_obs": scene_obs, "robot_joints": joints, "horizon": max_steps}
    )
    start = env.start_scene_obs
    phases = plan(skill, env.landmarks())
    robot, scene, actions = [], [], []
    k, in_phase, outcome = 0, 0, NONE
    for _ in range(max_steps):
        ph = phases[k]
        pos, eul = obs["robot_obs"][:3], obs["robot_obs"][3:6]
        a = np.empty(7)
        a[:3] = (ph.pos - pos) / ACTION_SCALE[0]
        a[3:6] = _wrap(ph.euler - eul) / ACTION_SCALE[1]
        a[:6] = np.clip(a[:6], -1, 1) + noise * rng.standard_normal(6)
        a[6] = ph.grip
        a = np.clip(a, -1.0, 1.0)
        robot.append(obs["robot_obs"])
        scene.append(obs["scene_obs"])
        actions.append(a)
        obs, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            outcome = info["outcome"]
            break
        in_phase += 1
        reached = not ph.hold and np.linalg.norm(ph.pos - obs["robot_obs"][:3]) < ph.tol
        if (reached or in_phase >= ph.steps) and k + 1 < len(phases):
            k, in_phase = k + 1, 0
    return Demo(
        skill=skill,
        robot_obs=np.asarray(robot),
        scene_obs=np.asarray(scene),
        action=np.asarray(actions, np.float32),
        outcome=outcome,
        start_scene=start,
        start_joints=joints,
        final_robot_obs=np.asarray(obs["robot_obs"]),
        final_scene_obs=np.asarray(obs["scene_obs"]),
    )
