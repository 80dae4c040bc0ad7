"""A flow-matching base policy on CubeTouch: trained by ``ldmg cubes train policy --objective
flow``, evaluated by ``ldmg cubes eval --sampler flow`` (guided by the same rules and the
shipped classifier), and refused by the sampler of the other kind."""

from __future__ import annotations

import json

import pytest
import torch

from ldmg import cli
from ldmg.models import load_policy
from ldmg.models.policy import DiffusionPolicy, PolicyConfig


def test_flow_loss_is_the_velocity_mse_on_the_linear_path():
    policy = DiffusionPolicy(PolicyConfig(down_dims=(16, 32), objective="flow"))
    batch = {"obs": torch.rand(4, 2, 10), "action": torch.rand(4, 16, 2) * 2 - 1}
    gen = torch.Generator().manual_seed(0)
    loss = policy.compute_loss(batch, gen)
    gen = torch.Generator().manual_seed(0)
    t = torch.rand((4,), generator=gen)
    noise = torch.randn((4, 16, 2), generator=gen)
    tt = t[:, None, None]
    x_t = tt * batch["action"] + (1 - tt) * noise
    cond = {"global_cond": policy.encode_obs(batch["obs"])}
    pred = policy.velocity(x_t, t, cond)
    assert torch.equal(loss, torch.nn.functional.mse_loss(pred, batch["action"] - noise))
    with pytest.raises(ValueError, match="objective"):
        PolicyConfig(objective="score")


def test_train_and_eval_a_tiny_flow_policy(tmp_path, capsys):
    from ldmg.benchmarks.cubetouch.data.collect import collect

    store = tmp_path / "cubes.zarr"
    collect(store, 16, seed=3, workers=1, shard_size=16, progress=False, paths_png=None)
    run = tmp_path / "flow"
    argv = ["cubes", "train", "policy", "--data", str(store), "--out", str(run)]
    argv += ["--steps", "6", "--batch-size", "16", "--down-dims", "16,32", "--objective", "flow"]
    argv += ["--log-every", "3", "--checkpoint-every", "3", "--eval-every", "3"]
    argv += ["--val-fraction", "0.25"]
    argv += ["--val-windows", "32", "--no-progress"]
    assert cli.main(argv) == 0
    policy = load_policy(run / "model")
    assert policy.config.objective == "flow"
    out = policy.predict_action(torch.rand(3, 2, 10), generator=torch.Generator().manual_seed(0))
    assert out["action"].shape == (3, 14, 2) and out["denoiser_calls"] == 10
    capsys.readouterr()

    ev = ["cubes", "eval", "--policy", str(run / "model"), "--layout", "cube_blockade"]
    ev += ["--methods", "none,ldmg", "--runs", "2", "--horizon", "5", "--no-progress"]
    assert cli.main([*ev, "--sampler", "flow", "--out", str(tmp_path / "e")]) == 0
    res = json.loads((tmp_path / "e" / "results.json").read_text())
    assert [c["method"] for c in res["cells"]] == ["none", "ldmg"]
    assert res["config"]["settings"]["sampler"] == "flow"
    capsys.readouterr()
    # the sampler of the other kind is refused in one line, before any cell runs
    assert cli.main([*ev, "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "ldmg cubes eval: error: --sampler ddim: the policy is a flow-matching checkpoint; "
        "use --sampler flow"
    ]
    assert not (tmp_path / "d" / "results.json").exists()
    shipped = ["cubes", "eval", "--layout", "cube_blockade", "--sampler", "flow"]
    assert cli.main([*shipped, "--out", str(tmp_path / "s")]) == 2
    assert "is an epsilon (DDPM) checkpoint; use --sampler ddim" in capsys.readouterr().err
