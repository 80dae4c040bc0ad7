"""CubeTouch env: gymnasium API, seeding, termination, the PD law, the fast free-flight path."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ldmg.benchmarks.cubetouch
from ldmg.benchmarks.cubetouch.sim.env import (
    AGENT_RADIUS,
    CONTROL_HZ,
    CUBE_NAMES,
    CUBE_SIZE,
    SUBSTEPS,
    WORLD,
    CubeTouchEnv,
)
from ldmg.benchmarks.cubetouch.sim.layouts import LAYOUTS


def far_state(agent=(400.0, 400.0)):
    """Cubes in the top-left quarter, the agent elsewhere, nothing moving."""
    return {
        "agent_pos": np.array(agent),
        "agent_vel": np.zeros(2),
        "cube_pos": np.array([[60.0, 60.0], [160.0, 60.0], [60.0, 160.0], [160.0, 160.0]]),
        "cube_angle": np.array([0.0, 0.3, -0.5, 1.0]),
    }


def test_constants():
    assert (WORLD, CUBE_SIZE, AGENT_RADIUS, CONTROL_HZ, SUBSTEPS) == (512, 40, 20, 10, 10)
    assert CUBE_NAMES == ("blue", "red", "green", "yellow")


@pytest.mark.parametrize("obs_mode", ["state", "image", "both"])
def test_check_env(obs_mode):
    env = gym.make("ldmg/CubeTouch-v0", obs_mode=obs_mode, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    frame = env.render()
    assert frame.shape == (WORLD, WORLD, 3) and frame.dtype == np.uint8
    env.close()


def test_register_idempotent():
    ldmg.benchmarks.cubetouch.register_envs()
    ldmg.benchmarks.cubetouch.register_envs()
    assert "ldmg/CubeTouch-v0" in gym.registry
    assert (
        gym.registry["ldmg/CubeTouch-v0"].entry_point
        == "ldmg.benchmarks.cubetouch.sim.env:CubeTouchEnv"
    )


def rollout(env, seed, n=30):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs]
    for _ in range(n):
        obs, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        out.append(obs)
        if term or trunc:
            break
    return np.array(out)


def test_seed_reproducible():
    a = rollout(CubeTouchEnv(), 7)
    b = rollout(CubeTouchEnv(), 7)
    c = rollout(CubeTouchEnv(), 8)
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)
    # Seeded resets of one env repeat as well.
    env = CubeTouchEnv(layout="cube_blockade")
    s1 = env.reset(seed=3)[0]
    env.reset(seed=4)
    np.testing.assert_array_equal(env.reset(seed=3)[0], s1)


def test_state_obs_normalisation():
    env = CubeTouchEnv()
    obs, _ = env.reset(options={"state": far_state()})
    assert obs.dtype == np.float32 and obs.shape == (10,)
    expected = (np.array([400, 400, 60, 60, 160, 60, 60, 160, 160, 160]) / 512 - 0.5) * 2
    np.testing.assert_allclose(obs, expected, atol=1e-6)


def test_pd_law_matches_hand_integration():
    env = CubeTouchEnv()
    env.fast_free_flight = False  # run every substep through pymunk
    env.reset(options={"state": far_state()})
    action = np.array([0.9, -0.2])
    target = 0.5 * (action + 1) * 512
    p, v = np.array([400.0, 400.0]), np.zeros(2)
    for _ in range(3):
        env.step(action)
        for _ in range(SUBSTEPS):
            acc = np.clip(100 * (target - p) - 20 * v, -1000, 1000)
            v = v + acc * 0.01
            p = p + v * 0.01
    s = env.get_full_state()
    np.testing.assert_allclose(s["agent_pos"], p, atol=1e-9)
    np.testing.assert_allclose(s["agent_vel"], v, atol=1e-9)


def test_fast_path_is_exact():
    def run(fast, seed):
        env = CubeTouchEnv(max_episode_steps=120)
        env.fast_free_flight = fast
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        goal = rng.uniform(-0.9, 0.9, 2)
        traj = []
        for _ in range(120):
            _, _, term, trunc, info = env.step(goal + rng.uniform(-0.05, 0.05, 2))
            s = env.get_full_state()
            traj.append(np.concatenate([s["agent_pos"], s["agent_vel"], s["cube_pos"].ravel()]))
            if term or trunc:
                break
        return np.array(traj), info["touched"]

    touched = 0
    for seed in range(6):
        a, ta = run(True, seed)
        b, tb = run(False, seed)
        np.testing.assert_array_equal(a, b)
        assert ta == tb
        touched += ta is not None
    assert touched >= 2


def test_touch_terminates_with_cube_name():
    env = CubeTouchEnv()
    env.reset(options={"state": far_state(agent=(160.0, 260.0))})
    # Aim straight at Yellow (160, 160) from below.
    action = np.array([160.0, 160.0]) / 256 - 1
    for _ in range(60):
        _, reward, term, trunc, info = env.step(action)
        if term:
            break
    assert term and not trunc
    assert info["touched"] == "yellow" and info["touched_index"] == 3
    assert reward == 1.0 and not info["out_of_bounds"] and info["is_success"] is False
    # With Yellow as the goal the same touch is a success.
    env.reset(
        options={
            "state": far_state(agent=(160.0, 260.0)),
            "layout": LAYOUTS["diagonal"].with_goal("yellow"),
        }
    )
    for _ in range(60):
        _, _, term, _, info = env.step(action)
        if term:
            break
    assert info["is_success"] is True and env.layout.target == "yellow"


def test_out_of_bounds_and_truncation():
    env = CubeTouchEnv(max_episode_steps=200)
    # A target on the edge (512, 384) is approached without overshoot (critically damped), so
    # leave the arena with some speed instead.
    env.reset(
        options={"state": {**far_state(agent=(500.0, 400.0)), "agent_vel": np.array([400.0, 0])}}
    )
    _, reward, term, _, info = env.step(np.array([1.0, 0.5]))
    assert term and info["out_of_bounds"] and reward == -1.0 and info["touched"] is None

    env = CubeTouchEnv(max_episode_steps=3)
    env.reset(options={"state": far_state()})
    flags = [env.step(np.array([0.56, 0.56]))[3] for _ in range(3)]
    assert flags == [False, False, True]


def test_full_state_round_trip_and_layout_option():
    env = CubeTouchEnv()
    env.reset(seed=1)
    for _ in range(5):
        env.step(np.array([0.2, 0.1]))
    s = env.get_full_state()
    assert s["agent_pos"].shape == (2,) and s["cube_pos"].shape == (4, 2)
    assert s["cube_angle"].shape == (4,) and s["agent_vel"].shape == (2,)
    other = CubeTouchEnv()
    other.reset(seed=99)
    other.set_full_state(s)
    for key, value in other.get_full_state().items():
        np.testing.assert_array_equal(value, s[key])
    a = [env.step(np.array([-0.3, 0.4]))[0] for _ in range(5)]
    b = [other.step(np.array([-0.3, 0.4]))[0] for _ in range(5)]
    np.testing.assert_array_equal(np.array(a), np.array(b))

    env.reset(seed=0, options={"layout": "cube_blockade"})
    assert env.layout.name == "cube_blockade" and env.layout.target == "blue"
    assert env.layout.avoid == ("red", "green", "yellow")
    with pytest.raises(ValueError, match="obs_mode"):
        CubeTouchEnv(obs_mode="pixels")
