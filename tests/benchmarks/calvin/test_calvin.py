"""The CALVIN table D benchmark: env shapes and determinism, the oracle, the scripted skills,
collection through zarr with resume, and CALVIN's own files when they are on this machine."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")

from ldmg.benchmarks.calvin.sim.scene import JOINT_RANGES
from ldmg.benchmarks.calvin.sim.tasks import OUTCOMES, TASKS, completed_tasks, first_task

DATA_DIR = "/work/shared/calvin/scene_D"


@pytest.fixture(scope="module")
def env():
    from ldmg.benchmarks.calvin.sim.env import CalvinTableEnv

    e = CalvinTableEnv()
    yield e
    e.close()


def test_registered_env_shapes():
    import gymnasium as gym

    import ldmg.benchmarks.calvin  # noqa: F401

    e = gym.make("ldmg/CalvinTable-v0").unwrapped
    obs, _ = e.reset(seed=0)
    assert obs["robot_obs"].shape == (15,) and obs["scene_obs"].shape == (6,)
    assert e.observation_space.contains(obs)
    assert e.action_space.shape == (7,)
    open_ = np.zeros(7, np.float32)
    open_[6] = 1.0  # gripper open (<= 0 closes)
    obs, _, term, trunc, _ = e.step(open_)
    assert obs["robot_obs"].shape == (15,) and not term and not trunc
    np.testing.assert_allclose(obs["scene_obs"], np.zeros(6), atol=1e-3)
    assert obs["robot_obs"][6] == pytest.approx(0.08, abs=2e-3)  # both fingers open
    e.close()


def test_deterministic_for_a_seed(env):
    rng = np.random.default_rng(3)
    actions = rng.uniform(-1, 1, (12, 7))
    runs = []
    for _ in range(2):
        env.reset(seed=5, options={"scene_obs": [0.1, 0.05, 0, 0, 0, 1]})
        runs.append(np.stack([env.step(a)[0]["robot_obs"] for a in actions]))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.abs(runs[0][-1, :3] - runs[0][0, :3]).max() > 0.01  # the arm moved


def test_truncated_at_horizon(env):
    env.reset(options={"horizon": 3})
    outs = [env.step(np.zeros(7)) for _ in range(3)]
    assert [o[3] for o in outs] == [False, False, True]
    assert outs[-1][4]["outcome"] == "none"


@pytest.mark.parametrize(
    ("now", "task"),
    [
        ([0.16, 0, 0, 0, 0, 0], "move_slider_left"),
        ([0.14, 0, 0, 0, 0, 0], None),
        ([0, 0.13, 0, 0, 0, 0], "open_drawer"),
        ([0, 0.11, 0, 0, 0, 0], None),
        ([0, 0, 0, 0.088, 1, 0], "turn_on_lightbulb"),
        ([0, 0, 0.02, 0, 0, 1], "turn_on_led"),
    ],
)
def test_oracle_from_zero(now, task):
    assert first_task(np.zeros(6), np.array(now, float)) == task


def test_oracle_reverse_tasks():
    start = np.array([0.25, 0.2, 0, 0.088, 1, 1])
    assert completed_tasks(start, np.array([0.09, 0.2, 0, 0.088, 1, 1])) == ["move_slider_right"]
    assert completed_tasks(start, np.array([0.25, 0.07, 0, 0.088, 1, 1])) == ["close_drawer"]
    assert completed_tasks(start, np.array([0.25, 0.2, 0, 0, 0, 0])) == [
        "turn_off_lightbulb",
        "turn_off_led",
    ]
    assert set(OUTCOMES) == {*TASKS, "none"}


def test_oracle_on_forced_joint_states(env):
    """Joint states forced in the simulator end the episode with the oracle's task."""
    import pybullet as p

    sc = env.scene
    cases = [
        ("base__slide", 0.2, "move_slider_left"),
        ("base__drawer", 0.15, "open_drawer"),
        ("base__switch", JOINT_RANGES["base__switch"][1], "turn_on_lightbulb"),
        ("base__button", JOINT_RANGES["base__button"][1], "turn_on_led"),
    ]
    for joint, q, task in cases:
        env.reset()
        p.resetJointState(sc.table, sc.joints[joint], q, physicsClientId=sc.client)
        p.setJointMotorControl2(
            sc.table,
            sc.joints[joint],
            p.POSITION_CONTROL,
            targetPosition=q,
            force=1e3,
            physicsClientId=sc.client,
        )
        _, _, term, _, info = env.step(np.zeros(7))
        assert term and info["outcome"] == task, (joint, info)


@pytest.mark.parametrize(
    "skill",
    [
        "slide_left",
        "slide_right",
        "open_drawer",
        "close_drawer",
        "switch_on",
        "switch_off",
        "press_button",
    ],
)
def test_skill_succeeds_from_nominal_start(env, skill):
    from ldmg.benchmarks.calvin.sim.skills import run_skill

    scenes = {
        "slide_right": [0.25, 0.0, 0, 0, 0, 0],
        "close_drawer": [0.0, 0.2, 0, 0, 0, 0],
        "switch_off": [0.0, 0.0, 0, JOINT_RANGES["base__switch"][1], 1, 0],
    }
    scene = np.array(scenes.get(skill, np.zeros(6)), float)
    demo = run_skill(env, skill, np.random.default_rng(0), scene_obs=scene, noise=0.0)
    assert demo.success, (skill, demo.outcome, demo.length)
    assert demo.length < 80
    assert demo.action.shape == (demo.length, 7) and demo.robot_obs.shape == (demo.length, 15)


def test_collect_roundtrip_and_resume(tmp_path, capsys):
    from ldmg.benchmarks.calvin.data.collect import CollectConfig, collect
    from ldmg.harness.shards import read_replay_store, shard_path

    cfg = CollectConfig(
        episodes=2,
        shard_size=1,
        workers=1,
        out=tmp_path / "p.zarr",
        keep_shards=True,
        progress=False,
    )
    stats = collect(cfg)
    store = read_replay_store(cfg.out)
    ends = store["meta"]["episode_ends"]
    assert len(ends) == stats["episodes"] == 2
    assert store["data"]["robot_obs"].shape == (ends[-1], 15)
    assert store["data"]["action"].shape == (ends[-1], 7)
    labels = [store["attrs"]["outcomes"][i] for i in store["meta"]["label"]]
    assert labels[:2] == ["move_slider_left", "move_slider_right"]
    # resume after a killed run (shards on disk, no store): only the missing shard is redone
    import shutil

    shard_dir = cfg.out.with_name("p.zarr.shards")
    shutil.rmtree(cfg.out)
    shard_path(shard_dir, 1).unlink()
    kept = shard_path(shard_dir, 0).stat().st_mtime_ns
    again = collect(cfg)
    assert shard_path(shard_dir, 0).stat().st_mtime_ns == kept
    store2 = read_replay_store(cfg.out)
    np.testing.assert_array_equal(store["data"]["action"], store2["data"]["action"])
    assert again["episodes"] == 2
    # a complete store with the same arguments is left alone
    assert collect(cfg)["seconds"] == 0.0
    # shards of another run are refused
    with pytest.raises(ValueError, match="another run"):
        collect(CollectConfig(**{**cfg.__dict__, "seed": 1, "overwrite": True}))


def test_collect_config_validation():
    from ldmg.benchmarks.calvin.data.collect import CollectConfig

    with pytest.raises(ValueError, match="noise"):
        CollectConfig(noise=2.0)
    with pytest.raises(ValueError, match="episodes"):
        CollectConfig(episodes=0)


def test_cli_parse():
    from ldmg.benchmarks.calvin.data.collect import parse

    cfg = parse(["--episodes", "8", "--workers", "1", "--seed", "3"])
    assert cfg.episodes == 8 and cfg.seed == 3


@pytest.mark.skipif(not __import__("os").path.isdir(DATA_DIR), reason="CALVIN's files not here")
def test_calvin_files_load_and_match_rebuild():
    from ldmg.benchmarks.calvin.sim.env import CalvinTableEnv
    from ldmg.studies.calvin.compare import compare

    e = CalvinTableEnv(source="calvin", data_dir=DATA_DIR)
    obs, _ = e.reset()
    assert obs["robot_obs"].shape == (15,)
    e.close()
    rows = {name: dist for name, _, _, dist in compare(__import__("pathlib").Path(DATA_DIR))}
    for name, dist in rows.items():
        if "surface" in name or "origin" in name:
            assert dist < 0.01, (name, dist)


def test_cli_errors_are_one_line(capsys):
    from ldmg import cli

    assert cli.main(["calvin", "collect", "--noise", "5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["ldmg calvin collect: error: --noise: noise: expected 0..1, got 5.0"]
    assert cli.main(["calvin", "bogus"]) == 2


def test_render_static_camera():
    from ldmg.benchmarks.calvin.sim.env import CalvinTableEnv

    e = CalvinTableEnv(render_mode="rgb_array", render_size=32)
    e.reset()
    img = e.render()
    e.close()
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8 and img.std() > 0


def test_compare_cli_names_a_missing_directory(capsys, tmp_path):
    from ldmg.studies.calvin.compare import main

    missing = tmp_path / "missing"
    assert main(["--data-dir", str(missing)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"ldmg study calvin-compare: error: --data-dir: no such directory {missing}"]
