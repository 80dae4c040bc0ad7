"""The vectorised CubeTouch backend against the pymunk env: bit-identical episodes."""

from __future__ import annotations

import numpy as np
import pytest

from ldmg.bench.backends import compare_backends, main
from ldmg.benchmarks.cubetouch.sim.env import CubeTouchEnv
from ldmg.benchmarks.cubetouch.sim.vector import (
    BatchStep,
    PymunkBatch,
    VectorCubeTouch,
    make_batch_env,
)


def _actions(rng, obs, seek, goal, offset, prev):
    """Random-walk targets or goal-seeking ones (cube ``goal`` plus ``offset``), (m, 2)."""
    m = len(obs)
    walk = np.clip(prev + rng.normal(0.0, 0.12, (m, 2)), -1.0, 1.0)
    cube = obs[np.arange(m)[:, None], 2 + 2 * goal[:, None] + np.arange(2)]
    toward = cube + offset + rng.uniform(-0.02, 0.02, (m, 2))
    return np.where(seek[:, None], toward, walk).astype(np.float32)


@pytest.mark.parametrize(
    ("layout", "n", "horizon"),
    [
        ("random", 100, 150),
        ("cube_blockade", 60, 300),
        ("diagonal", 60, 60),
        ("late_decision", 60, 100),  # a tight cluster: contacts with two cubes at once
    ],
)
def test_vector_equals_env_step_by_step(layout, n, horizon):
    rng = np.random.default_rng(len(layout))
    seeds = [int(s) for s in rng.integers(0, 2**31, n)]
    envs = [CubeTouchEnv("state", layout, max_episode_steps=horizon) for _ in range(n)]
    vec = VectorCubeTouch(layout, n, horizon)
    obs = vec.reset(seeds)
    ref = np.stack([e.reset(seed=s)[0] for e, s in zip(envs, seeds, strict=True)])
    np.testing.assert_array_equal(obs, ref)
    seek = rng.random(n) < 0.6
    goal = rng.integers(0, 4, n)
    offset = rng.uniform(-0.22, 0.22, (n, 2))  # touches, near misses and lingering in reach
    prev = obs[:, :2].astype(np.float64)
    live = np.ones(n, dtype=bool)
    outcome = np.full(n, -2)
    while live.any():
        rows = np.flatnonzero(live)
        rows = rows[rng.random(len(rows)) < 0.8]  # a random subset of the live envs
        act = _actions(rng, obs[rows], seek[rows], goal[rows], offset[rows], prev[rows])
        prev[rows] = act
        res = vec.step(act, rows)
        for k, i in enumerate(rows):
            o, _, term, trunc, info = envs[i].step(act[k])
            np.testing.assert_array_equal(res.obs[k], o)
            assert (res.terminated[k], res.truncated[k]) == (term, trunc)
            assert res.out_of_bounds[k] == info["out_of_bounds"]
            assert (res.outcome[k], res.steps[k]) == (info["touched_index"], info["steps"])
            if term or trunc:  # the whole state, velocities included, bit for bit
                s = envs[i].get_full_state()
                got = vec.full_states([i])[0]
                for key in s:
                    np.testing.assert_array_equal(got[key], s[key])
                    assert got[key].dtype == s[key].dtype
                live[i] = False
                outcome[i] = info["touched_index"]
        obs[rows] = res.obs
    # The episodes covered what matters: touches (of several cubes), no touch, many lengths,
    # and steps that went to pymunk without ending in a contact.
    assert len(set(outcome[outcome >= 0].tolist())) >= 2 and (outcome == -1).any()
    assert vec.reference_steps > (outcome >= 0).sum()


def test_reset_options_rows_and_pinned_rows():
    layout = "early_decision"
    seeds = [11, 12, 13, 14]
    # Row 2 starts from a given state with two cubes in contact (not at rest), row 3 from a
    # state with a velocity.
    crowded = {
        "agent_pos": np.array([300.0, 300.0]),
        "cube_pos": np.array([[100.0, 100.0], [140.0, 100.0], [400.0, 400.0], [100.0, 400.0]]),
        "cube_angle": np.array([0.0, 0.3, 0.0, 0.0]),
    }
    moving = {**crowded, "cube_pos": crowded["cube_pos"] + [[0, 0], [80, 0], [0, 0], [0, 0]]}
    moving["agent_vel"] = np.array([-300.0, -250.0])
    options = [None, {}, {"state": crowded}, {"state": moving}]
    vec = VectorCubeTouch(layout, 4, 40)
    envs = [CubeTouchEnv("state", layout, max_episode_steps=40) for _ in range(4)]
    obs = vec.reset(seeds, options)
    for i, e in enumerate(envs):
        np.testing.assert_array_equal(obs[i], e.reset(seed=seeds[i], options=options[i])[0])
    target = np.array([[-0.6, -0.6]], np.float32)
    for _ in range(40):
        for i in range(4):
            res = vec.step(target, [i])
            o, _, term, trunc, info = envs[i].step(target[0])
            np.testing.assert_array_equal(res.obs[0], o)
            assert res.outcome[0] == info["touched_index"] and res.terminated[0] == term
            assert res.truncated[0] == trunc
    # Re-start rows 1 and 3 only; the others keep their state.
    before = vec.batch_state([0, 2])
    obs = vec.reset([99, 98], rows=[1, 3])
    np.testing.assert_array_equal(obs[0], envs[1].reset(seed=99)[0])
    np.testing.assert_array_equal(obs[1], envs[3].reset(seed=98)[0])
    after = vec.batch_state([0, 2])
    for k in before:
        np.testing.assert_array_equal(before[k], after[k])
    assert vec.step(target, [3]).steps[0] == 1 and vec.step(target, [0]).steps[0] == 41


def test_pymunk_batch_equals_env_and_vector():
    n, horizon = 24, 50
    seeds = list(range(100, 100 + n))
    batch = make_batch_env("pymunk", "late_decision", n, horizon)
    vec = make_batch_env("vector", "late_decision", n, horizon)
    envs = [CubeTouchEnv("state", "late_decision", max_episode_steps=horizon) for _ in seeds]
    assert isinstance(batch, PymunkBatch) and isinstance(vec, VectorCubeTouch)
    assert batch.outcome_names == vec.outcome_names == ("blue", "red", "green", "yellow")
    obs = batch.reset(seeds)
    np.testing.assert_array_equal(obs, vec.reset(seeds))
    np.testing.assert_array_equal(
        obs, [e.reset(seed=s)[0] for e, s in zip(envs, seeds, strict=True)]
    )
    rng = np.random.default_rng(0)
    rows = np.arange(n)
    for _ in range(horizon):
        act = rng.uniform(-1, 1, (len(rows), 2)).astype(np.float32)
        a, b = batch.step(act, rows), vec.step(act, rows)
        assert isinstance(a, BatchStep)
        for field in ("obs", "terminated", "truncated", "out_of_bounds", "outcome", "steps"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
        for k, i in enumerate(rows):
            o, _, term, trunc, info = envs[i].step(act[k])
            np.testing.assert_array_equal(a.obs[k], o)
            assert (a.terminated[k], a.truncated[k], a.outcome[k]) == (
                term,
                trunc,
                info["touched_index"],
            )
        rows = rows[~(a.terminated | a.truncated)]
        if len(rows) == 0:
            break
    assert len(rows) == 0
    sa, sb = batch.batch_state(np.arange(n)), vec.batch_state(np.arange(n))
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k])
    batch.close()
    vec.close()


def test_argument_errors():
    with pytest.raises(ValueError, match=r"backend: expected one of \('pymunk', 'vector'\)"):
        make_batch_env("box2d", "random", 2)
    with pytest.raises(ValueError, match="contact: expected one of"):
        VectorCubeTouch("random", 2, contact="never")
    with pytest.raises(ValueError, match="num_envs"):
        VectorCubeTouch("random", 0)
    vec = VectorCubeTouch("random", 3)
    with pytest.raises(ValueError, match="seeds: expected 3"):
        vec.reset([1, 2])
    with pytest.raises(ValueError, match="options\\[0\\]: unknown key 'layout'"):
        vec.reset([1, 2, 3], [{"layout": "diagonal"}, None, None])
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros((1, 2)), [0])
    vec.reset([1, 2, 3])
    with pytest.raises(ValueError, match="actions: expected shape \\(2, 2\\)"):
        vec.step(np.zeros((3, 2)), [0, 1])
    with pytest.raises(ValueError, match="rows: indices"):
        vec.step(np.zeros((1, 2)), [3])
    with pytest.raises(ValueError, match="rows: each env"):
        vec.step(np.zeros((2, 2)), [1, 1])


def test_check_command(capsys):
    report = compare_backends(40, seed=1, num_envs=8, layouts=("random", "cube_blockade"))
    assert [r["episodes"] for r in report] == [20, 20]
    assert all(r["mismatches"] == 0 for r in report)
    assert main(["--episodes", "10", "--num-envs", "2"]) == 0
    out = capsys.readouterr().out
    assert "| **all** | 10 | 0 |" in out and "vector steps/s" in out
