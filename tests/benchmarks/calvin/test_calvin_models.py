"""The CALVIN benchmark's models and evaluation on tiny data: the training windows, policy and
h_theta training (a few steps, then loaded back), the latent scorer's shapes and gradient
signs, a tiny evaluation cell (results.json schema, resume), and the commands' one-line
errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytest.importorskip("pybullet")

from ldmg.benchmarks.calvin.data.windows import EE_UNIT, PHI_DIM, phi_of_obs, policy_obs
from ldmg.benchmarks.calvin.sim.tasks import OUTCOMES


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """7 scripted demos (one per skill), a policy and an h_theta trained 3 steps each."""
    from ldmg.benchmarks.calvin.data.collect import CollectConfig, collect
    from ldmg.benchmarks.calvin.training.recipes import (
        CalvinTrainDynamicsConfig,
        CalvinTrainPolicyConfig,
        train_dynamics,
        train_policy,
    )

    root = tmp_path_factory.mktemp("calvin_models")
    data = root / "play.zarr"
    collect(CollectConfig(episodes=7, shard_size=7, workers=1, out=data, progress=False))
    common = {
        "data": str(data),
        "steps": 3,
        "batch_size": 8,
        "log_every": 1,
        "eval_every": 1,
        "checkpoint_every": 1,
        "val_fraction": 0.3,
        "val_windows": 16,
        "progress": False,
        "warmup_steps": 1,
    }
    p = train_policy(CalvinTrainPolicyConfig(out=str(root / "policy"), **common))
    d = train_dynamics(CalvinTrainDynamicsConfig(out=str(root / "dynamics"), **common))
    return {"root": root, "data": data, "policy_summary": p, "dynamics_summary": d}


def test_windows_shapes_and_targets(tiny):
    from ldmg.benchmarks.calvin.data.windows import load_play, load_split

    split = load_split(tiny["data"], 0.3)
    play = load_play(tiny["data"])
    b = split.train.gather(np.arange(len(split.train)))
    n = len(split.train)
    assert b["obs"].shape == (n, 2, 21) and b["action"].shape == (n, 16, 7)
    assert b["phi_t"].shape == b["target"].shape == (n, PHI_DIM)
    assert np.abs(b["action"]).max() <= 1.0
    # the roll is wrapped into [0, 2 pi)
    assert (b["obs"][..., 3] >= 0).all() and (b["obs"][..., 3] < 2 * np.pi).all()
    # a window whose chunk runs past the episode's end targets the episode's last frame
    last = b["obs"].shape[0] - 1  # the last step of the last training episode
    ep = split.train.ep[last]
    np.testing.assert_allclose(b["target"][last], phi_of_obs(play["final_obs"][ep]), atol=1e-6)
    # a window well inside an episode targets the frame 16 steps later
    i = int(np.flatnonzero((split.train.t == 0) & (split.train.length > 20))[0])
    np.testing.assert_allclose(
        b["target"][i], phi_of_obs(play["obs"][split.train.start[i] + 16]), atol=1e-6
    )


def test_policy_and_dynamics_train_and_load(tiny):
    from ldmg.benchmarks.calvin.training.recipes import DYNAMICS_KIND
    from ldmg.models.io import load_checkpoint, load_policy

    assert tiny["policy_summary"]["steps"] == 3 and tiny["dynamics_summary"]["steps"] == 3
    policy = load_policy(tiny["root"] / "policy" / "model")
    assert policy.config.obs_dim == 21 and policy.config.action_dim == 7
    out = policy.predict_action(torch.zeros(2, 2, 21))
    assert out["action"].shape == (2, 8, 7) and out["action_pred"].shape == (2, 16, 7)
    dyn = load_checkpoint(tiny["root"] / "dynamics" / "model", DYNAMICS_KIND)
    assert dyn(torch.zeros(3, PHI_DIM), torch.zeros(3, 16, 7), torch.zeros(3)).shape == (
        3,
        PHI_DIM,
    )
    assert dyn.checkpoint["extra"]["phi"]["keys"][0] == "door"
    # a resumed run with the same config does no more steps
    from ldmg.benchmarks.calvin.training.recipes import CalvinTrainPolicyConfig, train_policy

    cfg = json.loads((tiny["root"] / "policy" / "config.json").read_text())
    again = train_policy(CalvinTrainPolicyConfig.from_dict(cfg))
    assert again["steps"] == 3


class _KinematicDynamics(torch.nn.Module):
    """A known h_theta: the TCP moves by the summed position actions (0.02 m each)."""

    def forward(self, z, x, k):
        shift = torch.zeros_like(z)
        shift[:, 6:9] = x[..., :3].sum(1) * 0.02 / EE_UNIT
        return z + shift


def _sets(start_phi):
    def at(dx, dy, extra=None):
        e = start_phi.clone().repeat(10, 1)
        e[:, 6] += dx / EE_UNIT
        e[:, 7] += dy / EE_UNIT
        e[:, 6:8] += 0.01 * torch.randn(10, 2, generator=torch.Generator().manual_seed(0))
        return e

    return {
        "door_open": at(-0.15, 0.0),
        "door_close": at(-0.12, 0.0),
        "switch_on": at(0.15, 0.0),
        "button_on": at(0.0, 0.15),
    }


def test_scorer_shapes_and_gradient_signs():
    from ldmg.benchmarks.calvin.evaluation.rollout import make_scorer

    obs = np.zeros((2, 21), np.float32)
    obs[:, :3] = [0.02, -0.23, 0.6]
    phi0 = torch.as_tensor(phi_of_obs(obs[0]))
    sets = _sets(phi0)
    dyn = _KinematicDynamics()
    scorer = make_scorer(dyn, sets, alpha=1.0)
    cond = {"obs": torch.as_tensor(np.stack([obs, obs], axis=1))}  # (B=2, To=2, 21)
    x = 0.1 * torch.randn(2, 16, 7, generator=torch.Generator().manual_seed(1))
    s = scorer(x, torch.tensor([50, 50]), cond)
    assert s.d_pos.shape == (2,) and s.f.shape == (2, 112)
    assert s.dist.shape == (2, 2) and s.dist_grad.shape == (2, 2, 112)

    def d(xx):
        z = dyn(phi_of_obs(cond["obs"][:, -1]), xx, None)
        return scorer.distances(z)

    h = 1e-2
    base = d(x)
    up = d(x + h * s.f.view(2, 16, 7))
    assert (up[:, 0] > base[:, 0]).all()  # along f the prediction nears the door frames
    # f moves the TCP toward -x (where the door frames are)
    assert (s.f.view(2, 16, 7)[..., 0].sum(1) < 0).all()
    for j in range(2):  # along grad d_j the prediction leaves obstacle j
        away = d(x + h * s.dist_grad[:, j].view(2, 16, 7))
        assert (away[:, 1 + j] > base[:, 1 + j]).all()
    # switch-on lies at +x: moving away from it is -x; button-on at +y: away is -y
    assert (s.dist_grad[:, 0].view(2, 16, 7)[..., 0].sum(1) < 0).all()
    assert (s.dist_grad[:, 1].view(2, 16, 7)[..., 1].sum(1) < 0).all()


def test_policy_obs_and_phi():
    r = np.zeros(15)
    r[3] = -3.1
    o = policy_obs(r, np.array([0.14, 0.11, 0.01, 0.044, 1.0, 0.0]))
    assert o.shape == (21,) and 0 <= o[3] < 2 * np.pi
    phi = phi_of_obs(o)
    np.testing.assert_allclose(phi[:6], [0.5, 0.5, 0.5, 0.5, 1.0, 0.0], atol=1e-5)
    t = phi_of_obs(torch.as_tensor(o)[None])
    np.testing.assert_allclose(t[0].numpy(), phi, atol=1e-6)


def test_eval_tiny_cell_schema_and_resume(tiny, tmp_path):
    from ldmg.benchmarks.calvin.evaluation.evaluate import EvalConfig, format_table_ii, run_eval
    from ldmg.benchmarks.calvin.evaluation.rollout import build_guidance_sets

    sets = tmp_path / "sets.json"
    sets.write_text(json.dumps(build_guidance_sets(n=1, seed=3)))
    cfg = EvalConfig(
        methods=("none", "ldmg"),
        runs=2,
        seeds=(0,),
        out=tmp_path / "ev",
        horizon=4,
        repeats=1,
        policy=tiny["root"] / "policy" / "model",
        dynamics=tiny["root"] / "dynamics" / "model",
        sets=sets,
        figure=False,
        progress=False,
    )
    res = run_eval(cfg)
    assert res["complete"] and res["cells"] == 2
    data = json.loads((cfg.out / "results.json").read_text())
    assert data["config"]["runs"] == 2 and len(data["cells"]) == 2
    for c in data["cells"]:
        assert set(c["counts"]) == set(OUTCOMES)
        assert sum(c["counts"].values()) == 2 and c["seed"] == 0
        assert set(c["rates"]) == set(c["ci95"]) == set(OUTCOMES)
        assert c["counts"]["none"] == 2  # nothing is done within 4 steps
    assert (cfg.out / "paths" / "ldmg_seed0.npz").exists()
    mtimes = {p.name: p.stat().st_mtime_ns for p in (cfg.out / "cells").iterdir()}
    run_eval(cfg)  # resumed: no cell is run again
    assert mtimes == {p.name: p.stat().st_mtime_ns for p in (cfg.out / "cells").iterdir()}
    table = format_table_ii(data["cells"], cfg.methods)
    assert "| LDMG | 0.0 ± 0.0 |" in table and "100.0 [" in table


@pytest.mark.parametrize(
    "argv, expect",
    [
        (["calvin", "eval", "--runs", "0"], "runs must be in [1, 1000], got 0"),
        (["calvin", "eval", "--methods", "none,bogus"], "unknown method 'bogus'"),
        (["calvin", "eval", "--policy", "/nonexistent"], "--policy: no checkpoint"),
        (["calvin", "train", "policy", "--steps", "0"], "steps must be an integer >= 1"),
        (["calvin", "train", "bogus"], "choose one of policy, dynamics"),
        (["calvin", "sets", "--n", "0"], "n must be in [1, 1000], got 0"),
        (["calvin", "eval", "--source", "calvin"], "source calvin needs CALVIN's data directory"),
        (["calvin", "eval", "--seeds", "0,0"], "seeds must be distinct"),
    ],
)
def test_cli_bad_input_is_one_line(capsys, argv, expect):
    from ldmg import cli

    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error:" in err[0] and expect in err[0], err


def test_a_cell_is_named_by_its_models_sha256_not_their_paths(tiny, tmp_path):
    """The same models copied elsewhere (another checkout) make the same cell; other models
    make another one; the identity records no machine path."""
    import shutil

    from ldmg.benchmarks.calvin.evaluation import evaluate as cli_eval
    from ldmg.benchmarks.calvin.evaluation.rollout import build_guidance_sets

    sets = tmp_path / "sets.json"
    sets.write_text(json.dumps(build_guidance_sets(n=1, seed=3)))
    here = {k: tiny["root"] / k / "model" for k in ("policy", "dynamics")}
    there = {}
    for k, v in here.items():
        there[k] = tmp_path / "elsewhere" / k
        shutil.copytree(v, there[k])
    a = cli_eval.cells_of(cli_eval.EvalConfig(out=tmp_path / "a", sets=sets, **here))
    b = cli_eval.cells_of(cli_eval.EvalConfig(out=tmp_path / "b", sets=sets, threads=2, **there))
    assert [c.spec.identity() for c in a] == [c.spec.identity() for c in b]
    assert str(tmp_path) not in json.dumps([c.spec.identity() for c in a])
    other = {**here, "dynamics": here["policy"]}  # another file, another sha256
    c = cli_eval.cells_of(cli_eval.EvalConfig(out=tmp_path / "a", sets=sets, **other))
    assert c[0].spec.identity() != a[0].spec.identity()


def test_a_cell_does_not_depend_on_the_cells_run_before_it(tiny, tmp_path):
    """Fresh pybullet clients per cell: a cell run again after other cells in the same
    process gives the same rollouts, path for path."""
    from ldmg.benchmarks.calvin.evaluation.rollout import (
        build_guidance_sets,
        load_guidance_sets,
        run_cell,
    )
    from ldmg.models.io import load_checkpoint

    sets = tmp_path / "sets.json"
    sets.write_text(json.dumps(build_guidance_sets(n=1, seed=3)))
    policy = load_checkpoint(tiny["root"] / "policy" / "model", "policy")
    from ldmg.benchmarks.calvin.training.recipes import DYNAMICS_KIND

    dynamics = load_checkpoint(tiny["root"] / "dynamics" / "model", DYNAMICS_KIND)
    s = load_guidance_sets(sets)
    kw = {"horizon": 16, "repeats": 1}
    first, p1 = run_cell(policy, dynamics, s, "ldmg", 2, 1, **kw)
    run_cell(policy, dynamics, s, "none", 3, 0, **kw)
    again, p2 = run_cell(policy, dynamics, s, "ldmg", 2, 1, **kw)
    assert first.to_dict()["counts"] == again.to_dict()["counts"]
    assert all(np.array_equal(a, b) for a, b in zip(p1, p2, strict=True))


def test_the_shipped_models_are_where_eval_looks_for_them():
    from ldmg.benchmarks.calvin.evaluation.rollout import default_paths

    for phi in ("state", "image"):
        for k, p in default_paths(phi).items():
            assert (p / "config.json").is_file() if k != "sets" else p.is_file(), (phi, k, p)
