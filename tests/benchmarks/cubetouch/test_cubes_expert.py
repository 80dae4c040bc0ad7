"""The scripted Bezier expert: path resampling, noise, the keep rule and its success rate."""

from __future__ import annotations

import numpy as np

from ldmg.benchmarks.cubetouch.data.expert import (
    ACTION_NOISE,
    MIN_TOUCH_STEP,
    BezierExpert,
    box_distance,
    run_demo,
)
from ldmg.benchmarks.cubetouch.sim.env import CubeTouchEnv
from ldmg.benchmarks.cubetouch.sim.layouts import LAYOUTS


def test_box_distance():
    cube = np.array([[100.0, 100.0]])
    pts = np.array([[100.0, 100.0], [130.0, 100.0], [100.0, 70.0], [130.0, 130.0]])
    d = box_distance(pts, cube, np.zeros(1))[:, 0]
    np.testing.assert_allclose(d, [-20, 10, 10, np.hypot(10, 10)])
    d45 = box_distance(
        np.array([[100.0 + 20 * np.sqrt(2) + 5, 100.0]]), cube, np.array([np.pi / 4])
    )
    np.testing.assert_allclose(d45, [[5.0]], atol=1e-9)


def test_path_resampling():
    ex = BezierExpert(waypoint_prob=0.0)
    rng = np.random.default_rng(0)
    start, goal = np.array([100.0, 100.0]), np.array([356.0, 100.0])  # 1 normalised unit
    points, waypoint = ex.draw_path(start, goal, rng)
    assert waypoint is None and len(points) == 50
    steps = np.linalg.norm(np.diff(np.vstack([start, points]), axis=0), axis=1)
    np.testing.assert_allclose(steps, 256 / 50)
    np.testing.assert_allclose(points[-1], goal)
    ex = BezierExpert(waypoint_prob=1.0)
    points, waypoint = ex.draw_path(start, goal, rng)
    assert waypoint is not None and len(points) >= 50
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    assert steps.std() / steps.mean() < 0.02  # equally spaced along the curve


def test_noise_and_hold():
    ex = BezierExpert()
    rng = np.random.default_rng(1)
    state = {
        "agent_pos": np.array([400.0, 400.0]),
        "cube_pos": np.array([[100.0, 100.0], [400.0, 100.0], [100.0, 400.0], [250.0, 250.0]]),
        "cube_angle": np.zeros(4),
    }
    plan = ex.plan(state, 1, rng)
    assert plan.checked
    clean = plan.actions
    for step in (0, len(clean) - 1, len(clean) + 20):
        a = ex.action(plan, step, rng)
        assert a.dtype == np.float32
        assert np.all(np.abs(a - clean[min(step, len(clean) - 1)]) <= ACTION_NOISE + 1e-6)


def test_success_rate_on_random_layouts():
    env = CubeTouchEnv(max_episode_steps=150)
    ex = BezierExpert()
    rng = np.random.default_rng(123)
    outcomes = []
    for _ in range(20):
        agent, cubes, angles = LAYOUTS["random"].sample(rng)
        start = {
            "agent_pos": agent,
            "agent_vel": np.zeros(2),
            "cube_pos": cubes,
            "cube_angle": angles,
        }
        for target in range(4):
            demo = run_demo(env, target, rng, ex, start_state=start)
            outcomes.append(demo.outcome)
            if demo.success:
                assert demo.touched_index == target and demo.length >= MIN_TOUCH_STEP
                assert demo.agent_pos.shape == (demo.length, 2)
                assert demo.cube_pos.shape == (demo.length, 4, 2)
                np.testing.assert_allclose(demo.agent_pos[0], agent, atol=1e-4)
    rate = np.mean([o == "ok" for o in outcomes])
    assert rate >= 0.9, outcomes  # 98% over 100k demos; see docs/cubes.md


def test_keep_rule():
    env = CubeTouchEnv(max_episode_steps=150)
    rng = np.random.default_rng(0)
    # A cube right next to the agent is touched too early without the plan checks.
    start = {
        "agent_pos": np.array([200.0, 200.0]),
        "agent_vel": np.zeros(2),
        "cube_pos": np.array([[260.0, 200.0], [400.0, 400.0], [60.0, 450.0], [450.0, 60.0]]),
        "cube_angle": np.zeros(4),
    }
    demo = run_demo(
        env, 0, rng, BezierExpert(waypoint_prob=0.0, plan_checks="none"), start_state=start
    )
    assert demo.touched_index == 0 and demo.length < MIN_TOUCH_STEP
    assert not demo.success and demo.outcome == "too_early"
    # With the checks the expert detours and touches at step 8 or later.
    demo = run_demo(env, 0, rng, BezierExpert(), start_state=start)
    assert demo.success and demo.plan.waypoint is not None
