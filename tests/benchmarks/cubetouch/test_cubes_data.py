"""Reading the store back: state obs, window padding at episode starts and ends, splits."""

from __future__ import annotations

import numpy as np
import pytest

from ldmg.benchmarks.cubetouch.data.store import (
    CubeDataset,
    CubeWindows,
    split_by_layout,
    write_store,
)
from ldmg.benchmarks.cubetouch.sim.env import state_obs

LENGTHS = [3, 20, 1, 5, 7, 4]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A synthetic store whose values encode (episode, step)."""
    path = tmp_path_factory.mktemp("data") / "tiny.zarr"
    n = sum(LENGTHS)
    ep = np.repeat(np.arange(len(LENGTHS)), LENGTHS)
    step = np.concatenate([np.arange(k) for k in LENGTHS])
    code = (100 * ep + step).astype(np.float32)
    data = {
        "agent_pos": np.stack([code, -code], 1),
        "agent_vel": np.ones((n, 2)),
        "cube_pos": np.tile(code[:, None, None], (1, 4, 2)),
        "cube_angle": np.zeros((n, 4)),
        "action": np.stack([code / 1000, step / 100.0], 1),
    }
    write_store(
        path,
        data,
        np.cumsum(LENGTHS),
        labels=np.arange(len(LENGTHS)) % 4,
        layout_ids=np.arange(len(LENGTHS)) // 2,
        attrs={"seed": 0},
    )
    return CubeDataset(path)


def test_dataset_fields(store):
    assert store.n_episodes == 6 and store.n_steps == sum(LENGTHS)
    np.testing.assert_array_equal(store.episode_lengths, LENGTHS)
    np.testing.assert_array_equal(store.labels, [0, 1, 2, 3, 0, 1])
    np.testing.assert_array_equal(store.layout_ids, [0, 0, 1, 1, 2, 2])
    assert store.attrs["seed"] == 0 and store.attrs["format"] == "ldmg-cubes"
    obs = store.state_obs()
    assert obs.shape == (store.n_steps, 10) and obs.dtype == np.float32
    np.testing.assert_allclose(obs, state_obs(store.agent_pos, store.cube_pos), atol=1e-6)


def test_window_padding(store):
    w = CubeWindows(store, obs_horizon=2, action_horizon=16)
    assert len(w) == store.n_steps
    b = w.gather(np.arange(len(w)))
    assert b["obs"].shape == (len(w), 2, 10) and b["action"].shape == (len(w), 16, 2)
    assert b["obs"].dtype == np.float32 and b["label"].dtype == np.int64
    obs = store.state_obs()
    for i in range(len(w)):
        e, t = int(b["episode"][i]), int(b["step"][i])
        s0, length = int(store.episode_starts[e]), LENGTHS[e]
        assert b["label"][i] == e % 4 and b["layout_id"][i] == e // 2
        # Observation history: steps t-1, t, repeating step 0 before the start.
        np.testing.assert_array_equal(b["obs"][i, 0], obs[s0 + max(t - 1, 0)])
        np.testing.assert_array_equal(b["obs"][i, 1], obs[s0 + t])
        # Action chunk: a[t : t+16], repeating the last action past the end.
        want = store.action[s0 + np.minimum(np.arange(t, t + 16), length - 1)]
        np.testing.assert_array_equal(b["action"][i], want)
        np.testing.assert_array_equal(b["full_state"]["agent_pos"][i], store.agent_pos[s0 + t])
    # The one-step episode: everything repeats its only step.
    i = int(np.flatnonzero(b["episode"] == 2)[0])
    assert np.all(b["action"][i] == b["action"][i, 0]) and np.all(b["obs"][i] == b["obs"][i, 0])


def test_window_subset_and_horizons(store):
    w = CubeWindows(store, episodes=np.array([4, 1]), obs_horizon=3, action_horizon=4)
    assert len(w) == LENGTHS[4] + LENGTHS[1]
    b = w.gather(np.array([0, 1, len(w) - 1]))
    assert b["obs"].shape == (3, 3, 10) and b["action"].shape == (3, 4, 2)
    assert set(b["episode"].tolist()) <= {1, 4}
    fs = store.full_state(b["obs_index"])
    assert fs["cube_pos"].shape == (3, 3, 4, 2)


def test_split_by_layout(store):
    train, val = split_by_layout(store, 0.34, seed=0)
    assert len(val) and len(train)
    assert not set(store.layout_ids[train]) & set(store.layout_ids[val])
    np.testing.assert_array_equal(np.sort(np.concatenate([train, val])), np.arange(6))
    again = split_by_layout(store, 0.34, seed=0)
    np.testing.assert_array_equal(again[1], val)
    assert len(split_by_layout(store, 0.0)[1]) == 0
