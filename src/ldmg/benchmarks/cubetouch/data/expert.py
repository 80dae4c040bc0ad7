"""The scripted Bezier expert that produces the CubeTouch demonstrations.

Following DynaGuide's collection script: a path from the agent to the target cube's centre,
either a straight line or (50/50) a quadratic Bezier curve bent by one random waypoint (the
curve's control point), resampled to ``int(50 L)`` equally spaced points, one point per
control step, then holding the last point; each action gets uniform noise of +-0.015 per
axis. A demo is kept only if it touches its intended cube at step 8 or later.

Three choices are options (the ``ldmg`` and ``dynaguide`` protocols of
:mod:`ldmg.benchmarks.cubetouch.data.protocol` set them): ``waypoint`` ("arena": uniform over the cube
centres' range; "quadrant": DynaGuide's ``rand(2)`` in the [-1, 1] frame, px [256, 512)^2),
``path_length`` (L is the curve's arc length, "arc", or its control polygon's length,
"polygon", in normalised units of 256 px) and ``plan_checks``: "ldmg" redraws a path (coin
and waypoint both) that passes within 15 px of another cube, would reach the target before
step 9 or is longer than 130 points; "dynaguide" is DynaGuide's clearance check, which
passes as soon as one cube is farther than 20/512 from the waypoint in the [-1, 1] frame;
"none" runs the first draw.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ldmg.benchmarks.cubetouch.data.protocol import ProtocolConfig, get_protocol
from ldmg.benchmarks.cubetouch.sim.constants import (
    AGENT_RADIUS,
    CUBE_MARGIN,
    CUBE_SIZE,
    WORLD,
    action_to_px,
    normalise,
    px_to_action,
)
from ldmg.harness.cli import parse_with_config

__all__ = [
    "ACTION_NOISE",
    "MAX_DEMO_STEPS",
    "MIN_TOUCH_STEP",
    "BezierExpert",
    "Demo",
    "Plan",
    "box_distance",
    "dynaguide_clearance_ok",
    "run_demo",
]

ACTION_NOISE = 0.015  # uniform, per action axis, in normalised action units
POINTS_PER_UNIT = 50  # resampled points per normalised unit of path length
MIN_TOUCH_STEP = 8  # a demo must touch its cube at this step (1-based) or later
MAX_DEMO_STEPS = 150  # the collection horizon
WAYPOINT_PROB = 0.5
WAYPOINT_LAWS = ("arena", "quadrant")
PATH_LENGTHS = ("arc", "polygon")
PLAN_CHECKS = ("ldmg", "dynaguide", "none")

# Plan checks of the "ldmg" protocol (see the module docstring).
CLEARANCE = 15.0  # px kept between the planned agent disc and any other cube
PLAN_TOUCH_STEP = MIN_TOUCH_STEP + 1  # planned first contact, one step of margin
MAX_PLAN_POINTS = MAX_DEMO_STEPS - 20  # leave room for the controller's lag
MAX_PLAN_TRIES = 100
_DENSE = 256  # samples of the curve before resampling
DYNAGUIDE_CLEARANCE = 20.0 / WORLD  # in the [-1, 1] frame (10 px), as DynaGuide compares it


def box_distance(points: np.ndarray, cube_xy: np.ndarray, cube_angle: np.ndarray) -> np.ndarray:
    """Distance (px, negative inside) from ``points`` (P, 2) to each cube's square: (P, C)."""
    d = points[:, None, :] - cube_xy[None, :, :]
    c, s = np.cos(cube_angle)[None, :], np.sin(cube_angle)[None, :]
    # Into each cube's frame: R(-angle) d.
    lx = np.abs(c * d[..., 0] + s * d[..., 1]) - CUBE_SIZE / 2
    ly = np.abs(-s * d[..., 0] + c * d[..., 1]) - CUBE_SIZE / 2
    outside = np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))
    inside = np.minimum(np.maximum(lx, ly), 0.0)
    return outside + inside


def dynaguide_clearance_ok(point: np.ndarray, cube_xy: np.ndarray) -> bool:
    """DynaGuide's clearance check of ``point`` (2,) px against ``cube_xy`` (C, 2) px, quirk
    included: in the [-1, 1] frame, it returns True as soon as one cube centre is farther
    than 20/512 (so it fails only when every cube lies within 10 px of the point)."""
    p = normalise(np.asarray(point, np.float64))
    for c in normalise(np.asarray(cube_xy, np.float64)):
        if np.linalg.norm(p - c) > DYNAGUIDE_CLEARANCE:
            return True
    return False


@dataclass(frozen=True)
class Plan:
    """A planned path: ``points`` (n, 2) px, one per control step, ``waypoint`` (2,) px or None,
    ``tries`` the number of draws it took, ``checked`` whether it passed the plan checks
    (False: every draw failed and this is the last one)."""

    points: np.ndarray
    waypoint: np.ndarray | None
    tries: int
    checked: bool

    @property
    def actions(self) -> np.ndarray:
        """The noiseless actions in [-1, 1]."""
        return px_to_action(self.points)


class BezierExpert:
    """Plans a path to one cube and plays it back with noise. Stateless between demos."""

    def __init__(
        self,
        noise: float = ACTION_NOISE,
        waypoint_prob: float = WAYPOINT_PROB,
        plan_checks: str = "ldmg",
        waypoint: str = "arena",
        path_length: str = "arc",
    ) -> None:
        for name, value, allowed in (
            ("plan_checks", plan_checks, PLAN_CHECKS),
            ("waypoint", waypoint, WAYPOINT_LAWS),
            ("path_length", path_length, PATH_LENGTHS),
        ):
            if value not in allowed:
                raise ValueError(f"{name}: expected one of {allowed}, got {value!r}")
        self.noise = float(noise)
        self.waypoint_prob = float(waypoint_prob)
        self.plan_checks = plan_checks
        self.waypoint = waypoint
        self.path_length = path_length

    def draw_waypoint(self, rng: np.random.Generator) -> np.ndarray:
        """One waypoint (2,) px under the expert's ``waypoint`` law."""
        if self.waypoint == "arena":
            return rng.uniform(CUBE_MARGIN, WORLD - CUBE_MARGIN, size=2)
        return action_to_px(rng.random(2))  # rand(2) in [0, 1)^2 of the [-1, 1] frame

    def draw_path(
        self, agent_xy: np.ndarray, goal_xy: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """One random path: resampled points (n, 2) px and the waypoint or None."""
        t = np.linspace(0.0, 1.0, _DENSE)[:, None]
        if rng.random() < self.waypoint_prob:
            waypoint = self.draw_waypoint(rng)
            curve = (1 - t) ** 2 * agent_xy + 2 * (1 - t) * t * waypoint + t**2 * goal_xy
            corners = np.stack([agent_xy, waypoint, goal_xy])
        else:
            waypoint = None
            curve = agent_xy + t * (goal_xy - agent_xy)
            corners = np.stack([agent_xy, goal_xy])
        seg = np.hypot(*np.diff(curve, axis=0).T)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        length = cum[-1]
        if self.path_length == "arc":
            steps_length = length
        else:
            steps_length = float(np.sum(np.hypot(*np.diff(corners, axis=0).T)))
        n = max(1, int(POINTS_PER_UNIT * steps_length / (WORLD / 2)))
        s = length * np.arange(1, n + 1) / n
        points = np.stack([np.interp(s, cum, curve[:, 0]), np.interp(s, cum, curve[:, 1])], -1)
        return points, waypoint

    def plan_ok(
        self, points: np.ndarray, cube_xy: np.ndarray, cube_angle: np.ndarray, target: int
    ) -> bool:
        """Whether a path reaches ``target`` late enough while keeping clear of the others."""
        if len(points) > MAX_PLAN_POINTS:
            return False
        dist = box_distance(points, cube_xy, cube_angle)
        hits = np.flatnonzero(dist[:, target] < AGENT_RADIUS)
        if len(hits) == 0 or hits[0] + 1 < PLAN_TOUCH_STEP:
            return False
        others = np.delete(dist[: hits[0] + 1], target, axis=1)
        return bool(np.all(others >= AGENT_RADIUS + CLEARANCE))

    def plan(self, state: dict[str, np.ndarray], target: int, rng: np.random.Generator) -> Plan:
        """A path from ``state["agent_pos"]`` to cube ``target``'s centre."""
        agent_xy = np.asarray(state["agent_pos"], np.float64)
        cube_xy = np.asarray(state["cube_pos"], np.float64)
        cube_angle = np.asarray(state["cube_angle"], np.float64)
        goal = cube_xy[target]
        tries = 1 if self.plan_checks == "none" else MAX_PLAN_TRIES
        for k in range(1, tries + 1):
            points, waypoint = self.draw_path(agent_xy, goal, rng)
            if self.plan_checks == "none":
                ok = True
            elif self.plan_checks == "ldmg":
                ok = self.plan_ok(points, cube_xy, cube_angle, target)
            else:
                ok = waypoint is None or dynaguide_clearance_ok(waypoint, cube_xy)
            if ok:
                return Plan(points, waypoint, k, True)
        return Plan(points, waypoint, tries, False)

    def action(self, plan: Plan, step: int, rng: np.random.Generator) -> np.ndarray:
        """The noisy action (2,) float32 for control step ``step`` (0-based) of ``plan``."""
        p = plan.points[min(step, len(plan.points) - 1)]
        a = px_to_action(p) + rng.uniform(-self.noise, self.noise, size=2)
        return np.clip(a, -1.0, 1.0).astype(np.float32)


@dataclass
class Demo:
    """One played-back demonstration. Per step t (before action t): ``agent_pos`` (T, 2),
    ``agent_vel`` (T, 2), ``cube_pos`` (T, 4, 2), ``cube_angle`` (T, 4); ``action`` (T, 2)."""

    agent_pos: np.ndarray
    agent_vel: np.ndarray
    cube_pos: np.ndarray
    cube_angle: np.ndarray
    action: np.ndarray
    target: int
    touched_index: int
    out_of_bounds: bool
    plan: Plan

    @property
    def length(self) -> int:
        return len(self.action)

    @property
    def success(self) -> bool:
        return self.touched_index == self.target and self.length >= MIN_TOUCH_STEP

    @property
    def outcome(self) -> str:
        """``ok``, ``wrong_cube``, ``too_early``, ``out_of_bounds`` or ``timeout``."""
        if self.success:
            return "ok"
        if self.touched_index >= 0:
            return "wrong_cube" if self.touched_index != self.target else "too_early"
        return "out_of_bounds" if self.out_of_bounds else "timeout"


def run_demo(
    env,
    target: int,
    rng: np.random.Generator,
    expert: BezierExpert | None = None,
    start_state: dict[str, np.ndarray] | None = None,
    max_steps: int = MAX_DEMO_STEPS,
) -> Demo:
    """Play the expert toward cube ``target`` in ``env`` (a :class:`CubeTouchEnv`, unwrapped),
    from ``start_state`` (set with ``set_full_state``) or from the env's current state."""
    expert = expert or BezierExpert()
    if start_state is not None:
        env.set_full_state(start_state)
    state = env.get_full_state()
    plan = expert.plan(state, target, rng)
    rec: dict[str, list[np.ndarray]] = {
        k: [] for k in ("agent_pos", "agent_vel", "cube_pos", "cube_angle", "action")
    }
    info: dict = {"touched_index": -1, "out_of_bounds": False}
    for step in range(max_steps):
        a = expert.action(plan, step, rng)
        for k, v in state.items():
            rec[k].append(v)
        rec["action"].append(a)
        _, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            break
        state = env.get_full_state()
    return Demo(
        agent_pos=np.asarray(rec["agent_pos"], np.float32),
        agent_vel=np.asarray(rec["agent_vel"], np.float32),
        cube_pos=np.asarray(rec["cube_pos"], np.float32),
        cube_angle=np.asarray(rec["cube_angle"], np.float32),
        action=np.asarray(rec["action"], np.float32),
        target=int(target),
        touched_index=int(info["touched_index"]),
        out_of_bounds=bool(info["out_of_bounds"]),
        plan=plan,
    )


def measure(
    layouts: int = 500,
    seed: int = 0,
    protocol: str | ProtocolConfig = "ldmg",
    plan_checks: str | None = None,
) -> dict[str, float | int]:
    """The expert's first-attempt outcomes on ``layouts`` draws of the ``random`` layout, one
    attempt toward each of the four cubes per layout (as the collection's first attempts),
    with the expert and contact rule of ``protocol`` (``plan_checks`` overrides its own)."""
    from collections import Counter

    from ldmg.benchmarks.cubetouch.sim.env import CubeTouchEnv
    from ldmg.benchmarks.cubetouch.sim.layouts import LAYOUTS

    proto = get_protocol(protocol)
    if plan_checks is not None:
        proto = proto.replace(plan_checks=plan_checks)
    env = CubeTouchEnv(max_episode_steps=MAX_DEMO_STEPS, **proto.env_kwargs())
    expert = BezierExpert(**proto.expert_options())
    rng = np.random.default_rng(seed)
    outcomes: Counter[str] = Counter()
    lengths = []
    for _ in range(layouts):
        agent, cubes, angles = LAYOUTS["random"].sample(rng)
        start = {
            "agent_pos": agent,
            "agent_vel": np.zeros(2),
            "cube_pos": cubes,
            "cube_angle": angles,
        }
        for target in range(4):
            demo = run_demo(env, target, rng, expert, start_state=start)
            outcomes[demo.outcome] += 1
            if demo.success:
                lengths.append(demo.length)
    n = sum(outcomes.values())
    return {
        "attempts": n,
        "success_rate": outcomes["ok"] / n,
        "mean_kept_length": float(np.mean(lengths)) if lengths else 0.0,
        **{k: outcomes[k] for k in ("ok", "wrong_cube", "too_early", "out_of_bounds", "timeout")},
    }


def blockade_sides(
    draws: int = 1000,
    seed: int = 0,
    protocol: str | ProtocolConfig = "ldmg",
    plan_checks: str | None = None,
) -> dict[str, float | int]:
    """On ``draws`` draws of Cube Blockade (with ``protocol``'s layout draws, contact rule and
    expert, ``plan_checks`` overriding its own), one demo toward Blue through one waypoint
    each: the shares that reach Blue passing Red on the Green side (the agent's y where it
    crosses Red's x is below Red's, y down) or on the Yellow side, and that end elsewhere."""
    from collections import Counter

    from ldmg.benchmarks.cubetouch.sim.env import CubeTouchEnv
    from ldmg.benchmarks.cubetouch.sim.layouts import LAYOUTS

    proto = get_protocol(protocol)
    if plan_checks is not None:
        proto = proto.replace(plan_checks=plan_checks)
    env = CubeTouchEnv(max_episode_steps=MAX_DEMO_STEPS, **proto.env_kwargs())
    expert = BezierExpert(waypoint_prob=1.0, **proto.expert_options())
    rng = np.random.default_rng(seed)
    sides: Counter[str] = Counter()
    for _ in range(draws):
        agent, cubes, angles = LAYOUTS["cube_blockade"].sample(rng, **proto.layout_sample_kwargs())
        start = {"agent_pos": agent, "cube_pos": cubes, "cube_angle": angles}
        demo = run_demo(env, 0, rng, expert, start_state=start)
        if demo.touched_index != 0:
            sides["elsewhere"] += 1
            continue
        x, y = demo.agent_pos[:, 0], demo.agent_pos[:, 1]
        k = int(np.argmax(x <= cubes[1, 0]))  # first step at or past Red's x (x decreases)
        y_cross = np.interp(cubes[1, 0], [x[k], x[k - 1]], [y[k], y[k - 1]]) if k else y[0]
        sides["green" if y_cross > cubes[1, 1] else "yellow"] += 1
    return {
        "draws": draws,
        **{f"{k}_side": sides[k] / draws for k in ("green", "yellow")},
        "elsewhere": sides["elsewhere"] / draws,
    }


PROG = "ldmg cubes expert"


@dataclass(frozen=True)
class ExpertCommand:
    """Measure the expert's first-attempt success rate on random layouts (or, with
    --blockade, which side of Red one-waypoint paths to Blue pass on Cube Blockade).
    --config FILE.json supplies any option."""

    layouts: int = 500
    """layouts (4 demos each); with --blockade, draws"""
    seed: int = 0
    protocol: Literal["dynaguide", "ldmg"] = "ldmg"
    """the protocol whose expert and layout draws apply"""
    checks: bool = True
    """check the planned path (--no-checks: run the first draw unchecked)"""
    blockade: bool = False
    """instead: which side of Red one-waypoint paths to Blue pass on Cube Blockade"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        if isinstance(self.layouts, int) and self.layouts < 1:
            raise ValueError(f"layouts must be >= 1, got {self.layouts}")


def parse(argv: list[str], prog: str = PROG) -> ExpertCommand:
    return parse_with_config(ExpertCommand, argv, prog)


def run(a: ExpertCommand) -> int:
    measure_fn = blockade_sides if a.blockade else measure
    result = measure_fn(a.layouts, a.seed, a.protocol, plan_checks=None if a.checks else "none")
    print(
        ", ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in result.items())
    )
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg cubes expert``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
