"""ldmg.studies.sensitivity.loop on a tiny store and an untrained policy."""

from __future__ import annotations

import json

import numpy as np
import torch

from ldmg.benchmarks.cubetouch.data.store import write_store
from ldmg.models.policy import DiffusionPolicy, PolicyConfig
from ldmg.studies.sensitivity import loop


def _store(path):
    rng = np.random.default_rng(0)
    lengths = np.full(40, 15)
    n = int(lengths.sum())
    data = {
        "agent_pos": rng.uniform(40, 470, (n, 2)),
        "agent_vel": rng.normal(0, 10, (n, 2)),
        "cube_pos": rng.uniform(40, 470, (n, 4, 2)),
        "cube_angle": rng.uniform(-3, 3, (n, 4)),
        "action": rng.uniform(-1, 1, (n, 2)),
    }
    ids = np.arange(40)
    write_store(path, data, np.cumsum(lengths), labels=ids % 4, layout_ids=ids, attrs={})


def test_loop_command_writes_every_loop_and_the_untouched_episodes(tmp_path, monkeypatch):
    torch.manual_seed(0)
    policy = DiffusionPolicy(PolicyConfig(down_dims=(8, 16), step_embed_dim=8, n_groups=4))
    monkeypatch.setattr(loop, "load_policy", lambda path=None: policy)
    _store(tmp_path / "s.zarr")
    out = tmp_path / "loop.json"
    argv = ["--data", str(tmp_path / "s.zarr"), "--windows", "8", "--out", str(out)]
    argv += ["--rollouts", "3", "--rollout-horizon", "12"]
    assert loop.main(argv) == 0
    rec = json.loads(out.read_text())
    for group in rec["groups"].values():
        assert set(group["loops"]) == set(loop.LOOPS)
        for row in group["loops"].values():
            assert row["norm_ratio"] > 0 and row["rms_to_demo"] >= 0
    for r in rec["rollouts"].values():
        assert r["untouched"] == len(r["episodes"]) <= 3
        assert r["counts"]["none"] == r["untouched"] and sum(r["counts"].values()) == 3
        assert r["touching_paths"]["paths"] == 3 - r["untouched"]
        for e in r["episodes"]:
            assert 0 <= e["to_nearest_wall"] <= 256 and e["to_nearest_cube"] >= 0
    assert rec["demo_paths"]["paths"] == 40


def test_path_stats_of_known_paths():
    line = np.stack([np.arange(11.0) * 3, np.zeros(11)], axis=1)  # 10 steps of 3 px, straight
    there_and_back = np.concatenate([line, line[::-1][1:]])  # 20 steps, ends where it began
    st = loop.path_stats([line, there_and_back])
    assert st["paths"] == 2 and st["mean_steps"] == 15.0
    assert st["median_px_per_step"] == 3.0
    assert st["median_straightness"] == 0.5  # median of 1.0 and 0.0
    assert loop.path_stats([]) == {"paths": 0}


def test_missing_data_is_one_line(tmp_path, capsys):
    assert loop.main(["--data", str(tmp_path / "nope.zarr")]) == 2
    assert "--data" in capsys.readouterr().err
