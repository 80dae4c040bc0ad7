"""A small collection run end to end: workers, determinism, resuming, reading back."""

from __future__ import annotations

import os

import numpy as np
import pytest

from ldmg.benchmarks.cubetouch.data import collect as collect_mod
from ldmg.benchmarks.cubetouch.data.collect import collect, shard_sizes
from ldmg.benchmarks.cubetouch.data.store import CubeDataset, CubeWindows
from ldmg.benchmarks.cubetouch.sim.env import CubeTouchEnv, state_obs

EPISODES, SHARD = 32, 16  # two shards of four layouts each


def _arrays(ds):
    return [
        ds.agent_pos,
        ds.agent_vel,
        ds.cube_pos,
        ds.cube_angle,
        ds.action,
        ds.episode_ends,
        ds.labels,
        ds.layout_ids,
    ]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "cubes.zarr"
    stats = collect(
        out, EPISODES, seed=3, workers=2, shard_size=SHARD, progress=False, keep_shards=True
    )
    return out, stats


def test_store_read_back(run):
    out, stats = run
    ds = CubeDataset(out)
    assert ds.n_episodes == EPISODES
    np.testing.assert_array_equal(np.bincount(ds.labels), [8, 8, 8, 8])
    np.testing.assert_array_equal(ds.layout_ids, np.repeat(np.arange(8), 4))
    np.testing.assert_array_equal(ds.labels, np.tile(np.arange(4), 8))
    assert ds.attrs["seed"] == 3 and ds.attrs["episodes"] == EPISODES and ds.attrs["version"] == 1
    assert stats["label_counts"] == [8, 8, 8, 8] and stats["steps"] == ds.n_steps
    assert np.all(ds.episode_lengths >= 8) and np.all(np.abs(ds.action) <= 1)
    assert out.with_name("cubes.paths.png").stat().st_size > 1000
    # The four demos of a layout share their start state.
    for lid in range(8):
        starts = ds.episode_starts[ds.layout_ids == lid]
        assert np.all(ds.cube_pos[starts] == ds.cube_pos[starts[0]])
    # Windows come out of the real store too.
    b = CubeWindows(ds).gather(np.arange(10))
    assert b["obs"].shape == (10, 2, 10)


def test_replaying_a_demo_reproduces_it(run):
    ds = CubeDataset(run[0])
    env = CubeTouchEnv(max_episode_steps=150)
    for e in (0, 5, 30):
        ep = ds.episode(e)
        obs, _ = env.reset(
            options={
                "state": {k: ep[k][0] for k in ("agent_pos", "agent_vel", "cube_pos", "cube_angle")}
            }
        )
        np.testing.assert_allclose(obs, ds.state_obs()[ds.episode_slice(e)][0], atol=1e-6)
        for t, a in enumerate(ep["action"]):
            np.testing.assert_allclose(
                obs, state_obs(ep["agent_pos"][t], ep["cube_pos"][t]), atol=1e-4
            )
            obs, _, term, _, info = env.step(a)
        assert term and info["touched_index"] == ep["label"]


def test_deterministic_and_resumable(run, tmp_path):
    out, _ = run
    ref = CubeDataset(out)
    shard_dir = out.with_name(out.name + ".shards")
    shards = sorted(shard_dir.glob("shard_*.npz"))
    assert len(shards) == 2
    # Kill-and-rerun: drop one shard and the store; only that shard is redone.
    mtime = shards[0].stat().st_mtime_ns
    os.remove(shards[1])
    import shutil

    shutil.rmtree(out)
    collect(out, EPISODES, seed=3, workers=2, shard_size=SHARD, progress=False, keep_shards=True)
    assert shards[0].stat().st_mtime_ns == mtime and shards[1].exists()
    for a, b in zip(_arrays(ref), _arrays(CubeDataset(out)), strict=True):
        np.testing.assert_array_equal(a, b)
    # One worker, same seed: the same data.
    other = tmp_path / "one.zarr"
    collect(other, EPISODES, seed=3, workers=1, shard_size=SHARD, progress=False, paths_png=None)
    for a, b in zip(_arrays(ref), _arrays(CubeDataset(other)), strict=True):
        np.testing.assert_array_equal(a, b)
    assert not other.with_name("one.zarr.shards").exists()
    # A complete store is left alone; other arguments need --overwrite.
    assert (
        collect(other, EPISODES, seed=3, workers=1, shard_size=SHARD, progress=False)["seconds"]
        == 0
    )
    with pytest.raises(FileExistsError):
        collect(other, EPISODES, seed=4, workers=1, shard_size=SHARD, progress=False)


def test_arguments_and_errors(tmp_path, capsys):
    assert shard_sizes(1000, 400) == [400, 400, 200]
    with pytest.raises(ValueError, match="multiple of 4"):
        shard_sizes(30, 16)
    args = collect_mod.parse(["--episodes", "8", "--out", str(tmp_path / "x.zarr")])
    assert args.workers == 2 and args.seed == 0 and args.shard_size == 500
    # A bad size is refused while parsing, before any work.
    assert collect_mod.main(["--episodes", "6", "--out", str(tmp_path / "x.zarr")]) == 2
    assert "--episodes: episodes must be a multiple of 4" in capsys.readouterr().err
    assert not (tmp_path / "x.zarr.shards").exists()
    # Shards of another run are not mixed in.
    (tmp_path / "y.zarr.shards").mkdir()
    (tmp_path / "y.zarr.shards" / "manifest.json").write_text('{"seed": 9}')
    with pytest.raises(ValueError, match="another run"):
        collect(tmp_path / "y.zarr", 8, seed=0, workers=1, shard_size=8, progress=False)
