"""ldmg.integrations.lerobot: steering a LeRobot DiffusionPolicy through its own select_action.

Runs in the LeRobot environment (Python >= 3.12, ``make test-lerobot``); skipped where
lerobot is not installed (the main .venv). The policies are tiny, randomly initialised,
on a state-only config (robot state + environment state, no images).
"""

from __future__ import annotations

import functools
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("lerobot")

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.diffusion.processor_diffusion import (
    make_diffusion_pre_post_processors,
)

from ldmg import GuidanceConfig, GuidedDDIMSampler, LatentDynamicsScorer
from ldmg.integrations.lerobot import LeRobotCond, action_unnormalizer, load_policy, steer

ROOT = Path(__file__).resolve().parents[2]
STATE, ENV, DA = 3, 4, 2
STATS = {
    "observation.state": {"min": torch.full((STATE,), -1.0), "max": torch.full((STATE,), 1.0)},
    "observation.environment_state": {"min": torch.zeros(ENV), "max": torch.full((ENV,), 2.0)},
    "action": {"min": torch.tensor([-2.0, -1.0]), "max": torch.tensor([2.0, 3.0])},
}


def tiny(scheduler: str = "DDPM", seed: int = 0, n_action_steps: int = 4):
    """A random tiny DiffusionPolicy (horizon 8, UNet 16/32) and its pre/postprocessors."""
    torch.manual_seed(seed)
    cfg = DiffusionConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(ENV,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(DA,))},
        n_obs_steps=2,
        horizon=8,
        n_action_steps=n_action_steps,
        down_dims=(16, 32),
        kernel_size=3,
        n_groups=4,
        diffusion_step_embed_dim=16,
        noise_scheduler_type=scheduler,
        num_inference_steps=10,
        device="cpu",
    )
    policy = DiffusionPolicy(cfg).eval()
    pre, post = make_diffusion_pre_post_processors(cfg, dataset_stats=STATS)
    return policy, pre, post


def observation(b: int, t: int) -> dict:
    g = torch.Generator().manual_seed(1000 + t)
    return {
        "observation.state": torch.rand(b, STATE, generator=g) * 2 - 1,
        "observation.environment_state": torch.rand(b, ENV, generator=g) * 2,
    }


def rollout(policy, pre, post, seed: int, steps: int = 8, b: int = 3) -> torch.Tensor:
    """``steps`` select_action calls from a fixed observation stream: (B, steps, Da) in
    action units (LeRobot's pre- and postprocessor around the policy)."""
    torch.manual_seed(seed)
    policy.reset()
    out = []
    for t in range(steps):
        out.append(post(policy.select_action(pre(observation(b, t)))))
    return torch.stack(out, dim=1)


class NeverCalled:
    def __call__(self, x, k, cond):
        raise AssertionError("an unguided steering called the scorer")


def end_point_scorer(target, obstacle, unnormalize, sigma: float = 1.0):
    """Analytic scorer: the last action of the chunk in action units, to a target point
    (d+) and an obstacle point (d_1), squared distances over sigma."""

    def last_action(z_t, x, k):
        return unnormalize(x)[:, -1]

    return LatentDynamicsScorer(
        last_action,
        positives=torch.tensor([target]),
        obstacles=[torch.tensor([obstacle])],
        sigma=sigma,
    )


@pytest.mark.parametrize("scheduler", ["DDPM", "DDIM"])
@pytest.mark.parametrize(
    "cfg",
    [GuidanceConfig(rule="ldmg", scale=0.0, repeats=1), GuidanceConfig(rule="none", repeats=1)],
    ids=["s0", "none"],
)
def test_unguided_steering_is_bit_identical_to_lerobot(scheduler, cfg):
    policy, pre, post = tiny(scheduler)
    for seed in (0, 1):
        ref = rollout(policy, pre, post, seed)
        with steer(policy, NeverCalled(), cfg) as st:
            steered = rollout(policy, pre, post, seed)
        after = rollout(policy, pre, post, seed)
        assert torch.equal(steered, ref)
        assert torch.equal(after, ref)
        assert st.scorer_calls == 0 and st.denoiser_calls == 2 * 10  # 2 chunks x 10 steps


def test_leaving_restores_the_policy():
    policy, _, _ = tiny("DDIM")
    sched, unet = policy.diffusion.noise_scheduler, policy.diffusion.unet
    keys = list(policy.state_dict())
    with steer(policy, NeverCalled(), GuidanceConfig(rule="none", repeats=3)):
        assert policy.diffusion.noise_scheduler is not sched
        assert list(policy.state_dict()) == keys
    assert policy.diffusion.noise_scheduler is sched and policy.diffusion.unet is unet
    assert not unet._forward_hooks


@pytest.mark.parametrize(
    "cfg",
    [
        GuidanceConfig(rule="ldmg", scale=1.5, repeats=2, repeat_mode="same_k"),
        GuidanceConfig(rule="additive", scale=2.0, repeats=3, repeat_mode="renoise"),
        GuidanceConfig(rule="perp_neg", scale=1.0, repeats=1, start=0.2, stop=0.7),
        GuidanceConfig(rule="ldmg", scale=3.0, repeats=2, max_grad_norm=0.5),
    ],
    ids=["same_k", "renoise", "window", "clip"],
)
def test_steered_ddim_policy_equals_ldmg_sampler(cfg):
    """With LeRobot's DDIM scheduler (100 train steps, 10 inference, squaredcos_cap_v2, clip
    1: ldmg's default schedule) the steered loop is ldmg's GuidedDDIMSampler on its UNet."""
    policy, _, post = tiny("DDIM")
    model = policy.diffusion
    unnorm = action_unnormalizer(post)
    scorer = end_point_scorer([1.5, 2.0], [0.0, 1.0], unnorm)
    b = 4
    state = torch.rand(b, 2, STATE + ENV, generator=torch.Generator().manual_seed(3))
    gc = state.flatten(1)
    noise = torch.randn(b, 8, DA, generator=torch.Generator().manual_seed(4))

    def unet(x, k, cond):
        return model.unet(x, k, global_cond=cond.global_cond)

    cond = LeRobotCond(gc, 2, STATE, unnorm)
    torch.manual_seed(5)
    want = GuidedDDIMSampler(guidance=cfg).sample(unet, cond, noise.shape, scorer, x_init=noise)
    with steer(policy, scorer, cfg, unnormalize=unnorm) as st, torch.no_grad():
        torch.manual_seed(5)
        got = model.conditional_sample(b, global_cond=gc, noise=noise)
    assert torch.allclose(got, want.actions, atol=1e-6, rtol=0)
    assert st.denoiser_calls == want.denoiser_calls
    assert st.scorer_calls == want.scorer_calls


def test_the_scorer_sees_normalised_chunks_and_lerobots_cond():
    policy, pre, post = tiny("DDIM")
    seen = []
    inner = end_point_scorer([0.0, 0.0], [1.0, 1.0], action_unnormalizer(post))

    def spy(x, k, cond):
        seen.append((x.detach().clone(), k.clone(), cond))
        return inner(x, k, cond)

    obs = pre(observation(2, 0))
    with steer(policy, spy, GuidanceConfig(rule="ldmg", repeats=1), action_unnormalizer(post)):
        torch.manual_seed(0)
        policy.select_action(obs)
    assert len(seen) == 10
    x, k, cond = seen[-1]
    assert x.shape == (2, 8, DA) and k.tolist() == [0, 0]
    assert isinstance(cond, LeRobotCond)
    # the queue holds the first observation twice: the state part of the conditioning
    assert torch.equal(cond.state, obs["observation.state"][:, None].expand(2, 2, STATE))
    assert torch.allclose(cond.actions(x), post(x))


def test_action_unnormalizer_is_the_postprocessor_and_differentiable():
    _, _, post = tiny()
    unnorm = action_unnormalizer(post)
    x = (torch.rand(5, 8, DA) * 2 - 1).requires_grad_(True)
    y = unnorm(x)
    assert torch.allclose(y, post(x.detach()))
    y.sum().backward()
    assert torch.allclose(x.grad[0, 0], torch.tensor([2.0, 2.0]))  # (max - min) / 2


TARGET = [1.5, 2.5]
RULES = ("positive", "additive", "perp_neg", "ldmg")


@functools.cache
def end_distances(scheduler: str, sigma: float, seeds: tuple[int, ...] = (0, 1, 2, 3)) -> dict:
    """Per seed (a fresh random policy each), the mean distance of the executed chunk's last
    action (7 actions: the chunk from the current observation on) to the target and to the
    obstacle, unguided ("none") and steered by each rule at s = 1, M = 1. The obstacle sits
    where that policy's unguided chunks end (their mean), the target away from it."""
    out = {name: [] for name in ("none", *RULES)}
    for seed in seeds:
        policy, pre, post = tiny(scheduler, seed=seed, n_action_steps=7)
        unnorm = action_unnormalizer(post)
        base = rollout(policy, pre, post, seed, steps=7)[:, -1]
        obstacle = base.mean(0)
        tgt = torch.tensor(TARGET)
        ends = {"none": base}
        for rule in RULES:
            scorer = end_point_scorer(TARGET, obstacle.tolist(), unnorm, sigma=sigma)
            with steer(policy, scorer, GuidanceConfig(rule=rule, repeats=1), unnormalize=unnorm):
                ends[rule] = rollout(policy, pre, post, seed, steps=7)[:, -1]
        for name, a in ends.items():
            out[name].append(
                ((a - tgt).norm(dim=-1).mean().item(), (a - obstacle).norm(dim=-1).mean().item())
            )
    return {name: torch.tensor(rows) for name, rows in out.items()}  # (seeds, 2)


@pytest.mark.parametrize("rule", RULES)
def test_every_rule_moves_the_chunk_end_to_the_target(rule):
    # measured (DDPM, sigma 1, 4 seeds): unguided 2.6-3.5 from the target, every rule 0.4-0.9
    d = end_distances("DDPM", 1.0)
    assert (d[rule][:, 0] < d["none"][:, 0] - 1.5).all(), d


@pytest.mark.parametrize("rule", ["additive", "perp_neg"])
def test_repelling_rules_end_farther_from_the_obstacle_than_positive_guidance(rule):
    # measured: additive 0.56-0.91, perp_neg 0.37-0.66 farther than positive-only guidance
    d = end_distances("DDPM", 1.0)
    assert (d[rule][:, 1] > d["positive"][:, 1] + 0.25).all(), d


def test_ldmg_far_from_the_obstacle_is_positive_guidance():
    # LDMG's modulation tends to the identity as d_j grows (Gamma -> inf): at the target the
    # chunk end is far from the obstacle, and LDMG ends where positive guidance does
    # (measured: within 0.16 of it in distance to the obstacle and to the target).
    d = end_distances("DDPM", 1.0)
    assert (d["ldmg"] - d["positive"]).abs().max() < 0.3, d


def test_ddim_policy_moves_to_the_target():
    # LeRobot's DDIM clips x0 but steps with the (guided) eps: a gradient large against
    # the clip range (sigma 1 here) overshoots, so a milder scorer (sigma 16); measured:
    # 0.7-1.9 closer than unguided over the 4 seeds.
    d = end_distances("DDIM", 16.0)
    assert (d["positive"][:, 0] < d["none"][:, 0] - 0.5).all(), d


def test_ddim_strong_gradient_overshoots_and_max_grad_norm_fixes_it():
    # sigma 1 under DDIM: every seed ends farther from the target than unguided (measured
    # +0.2 to +2.5); clipping g to norm 1 brings every seed closer (measured 0.33 to 2.0).
    far, clipped = [], []
    for seed in range(4):
        policy, pre, post = tiny("DDIM", seed=seed, n_action_steps=7)
        unnorm = action_unnormalizer(post)
        base = rollout(policy, pre, post, seed, steps=7)[:, -1]
        scorer = end_point_scorer(TARGET, base.mean(0).tolist(), unnorm, sigma=1.0)
        dist = []
        for clip in (None, 1.0):
            cfg = GuidanceConfig(rule="positive", repeats=1, max_grad_norm=clip)
            with steer(policy, scorer, cfg, unnormalize=unnorm):
                a = rollout(policy, pre, post, seed, steps=7)[:, -1]
            dist.append((a - torch.tensor(TARGET)).norm(dim=-1).mean().item())
        d0 = (base - torch.tensor(TARGET)).norm(dim=-1).mean().item()
        far.append(dist[0] - d0)
        clipped.append(d0 - dist[1])
    assert min(far) > 0.1 and min(clipped) > 0.2, (far, clipped)


def test_refusals():
    policy, _, _ = tiny()
    with pytest.raises(ValueError, match="strategy"):
        steer(policy, NeverCalled(), GuidanceConfig(strategy="best_of_n"))
    with pytest.raises(ValueError, match="needs a scorer"):
        steer(policy, None, GuidanceConfig(rule="ldmg", scale=1.0))
    with pytest.raises(ValueError, match="DiffusionPolicy"):
        steer(object(), None, GuidanceConfig(rule="none"))
    with (
        steer(policy, None, GuidanceConfig(rule="none")),
        pytest.raises(ValueError, match="already"),
    ):
        steer(policy, None, GuidanceConfig(rule="none")).attach()
    cfg = policy.config
    cfg.prediction_type = "sample"
    with pytest.raises(ValueError, match="prediction_type"):
        steer(DiffusionPolicy(cfg), None, GuidanceConfig(rule="none"))


def test_load_policy_round_trip(tmp_path):
    policy, pre, post = tiny("DDIM")
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    loaded, pre2, post2 = load_policy(tmp_path)
    assert torch.equal(rollout(loaded, pre2, post2, 0), rollout(policy, pre, post, 0))
    with pytest.raises(ValueError, match=r"config\.json"):
        load_policy(tmp_path / "missing")


def test_docs_steer_a_lerobot_policy_example_runs():
    text = (ROOT / "docs" / "guides" / "lerobot.md").read_text()  # the README links it
    section = text.split("# Steer a LeRobot policy", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env
    )
    assert out.returncode == 0, out.stderr
    assert "steered closer to the target: True" in out.stdout


# --- ldmg cubes eval --policy lerobot:DIR (the CubeTouch evaluation adapter) --------------------

CUBE_STATS = {
    "observation.state": {"min": torch.full((2,), -1.0), "max": torch.full((2,), 1.0)},
    "observation.environment_state": {"min": torch.full((8,), -1.0), "max": torch.full((8,), 1.0)},
    # not the identity: the adapter's unnormalisation and its chained gradient matter
    "action": {"min": torch.tensor([-0.9, -0.8]), "max": torch.tensor([0.95, 0.7])},
}


def tiny_cube_policy(path: Path | None = None, seed: int = 0):
    """A random tiny DiffusionPolicy on CubeTouch's state observations (agent xy as
    observation.state, the four cubes' xy as observation.environment_state), DDIM 10 of 100
    steps, horizon 16 (the classifier's), 4 executed actions; saved to ``path`` when given."""
    torch.manual_seed(seed)
    cfg = DiffusionConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(2,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(8,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
        n_obs_steps=2,
        horizon=16,
        n_action_steps=4,
        down_dims=(16, 32),
        kernel_size=3,
        n_groups=4,
        diffusion_step_embed_dim=16,
        noise_scheduler_type="DDIM",
        num_inference_steps=10,
        device="cpu",
        push_to_hub=False,
    )
    policy = DiffusionPolicy(cfg).eval()
    pre, post = make_diffusion_pre_post_processors(cfg, dataset_stats=CUBE_STATS)
    if path is not None:
        for obj in (policy, pre, post):
            obj.save_pretrained(path)
    return policy, pre, post


def cube_obs(b: int, seed: int = 0) -> torch.Tensor:
    """(B, 2, 10) observation histories in the env's [-1, 1] frame."""
    return torch.rand(b, 2, 10, generator=torch.Generator().manual_seed(seed)) * 1.6 - 0.8


def test_eval_adapter_at_s0_is_lerobots_own_select_action(tmp_path):
    """Unguided through the adapter (s = 0, M = 1) = LeRobot's select_action from the same
    prior noise: the actions the env would execute, bit for bit."""
    from ldmg.integrations.lerobot.eval_policy import load_lerobot_policy

    tiny_cube_policy(tmp_path)
    adapter = load_lerobot_policy(f"lerobot:{tmp_path}")
    policy, pre, post = adapter.policy, adapter.pre, adapter.post
    b = 5
    first = cube_obs(b)[:, :1].expand(b, 2, 10).contiguous()  # the runner's first history
    sampler = GuidedDDIMSampler(guidance=GuidanceConfig(rule="ldmg", scale=0.0, repeats=1))
    out = adapter.predict_action(
        first, sampler=sampler, scorer=NeverCalled(), generator=torch.Generator().manual_seed(7)
    )
    assert out["action_pred"].shape == (b, 4, 2) and out["denoiser_calls"] == 10
    noise = torch.randn(b, 16, 2, generator=torch.Generator().manual_seed(7))
    policy.reset()
    step = {
        "observation.state": first[:, -1, :2],
        "observation.environment_state": first[:, -1, 2:],
    }
    own = torch.stack(
        [post(policy.select_action(pre(dict(step)), noise=noise)) for _ in range(4)], dim=1
    )
    assert torch.equal(out["action_pred"], own)
    # and the eval's unguided default (M = 4 same-k repeats at s = 0) makes 40 UNet calls
    none4 = GuidedDDIMSampler(guidance=GuidanceConfig(rule="none", repeats=4))
    assert adapter.predict_action(first, sampler=none4)["denoiser_calls"] == 40


def test_action_units_scorer_chains_the_gradient_through_the_unnormaliser():
    """ActionUnitsScorer(classifier scorer in action units) on the normalised chunk = the
    classifier scorer of classifier(obs, unnormalize(x), k) differentiated in x."""
    from ldmg import ClassifierScorer
    from ldmg.integrations.lerobot import ActionUnitsScorer

    _, _, post = tiny_cube_policy()
    unnorm = action_unnormalizer(post)
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(16 * 2 + 20 + 1, 32), torch.nn.Tanh())
    head = torch.nn.Linear(32, 4)

    def classifier(obs, x, k):
        return head(net(torch.cat([obs.flatten(1), x.flatten(1), k[:, None].float()], 1)))

    obs = cube_obs(3)
    inner = ClassifierScorer(lambda x, k, cond: classifier(cond["obs"], x, k), 0, [1, 2, 3])
    direct = ClassifierScorer(lambda x, k, cond: classifier(obs, unnorm(x), k), 0, [1, 2, 3])
    x = torch.randn(3, 16, 2)
    k = torch.full((3,), 40)
    cond = LeRobotCond(torch.zeros(3, 20), 2, 2, unnorm)
    got = ActionUnitsScorer(inner, {"obs": obs})(x, k, cond)
    want = direct(x, k, cond)
    for name in ("d_pos", "f", "dist", "dist_grad", "posterior"):
        assert torch.allclose(getattr(got, name), getattr(want, name), atol=1e-6), name
    # the unnormaliser is not the identity here: the chain rule changed f
    plain = inner(unnorm(x), k, {"obs": obs})
    assert not torch.allclose(got.f, plain.f, atol=1e-4)


def test_eval_adapter_guided_moves_the_chunk_with_the_scorer(tmp_path):
    """Guided through the adapter: the scorer sees each call's raw obs history and the chunk
    in action units; the positive rule raises d+ of the executed chunk over unguided."""
    from ldmg import LatentDynamicsScorer
    from ldmg.integrations.lerobot.eval_policy import load_lerobot_policy

    tiny_cube_policy(tmp_path)
    adapter = load_lerobot_policy(f"lerobot:{tmp_path}")
    obs = cube_obs(6, seed=2)
    seen = []
    target = torch.tensor([0.6, -0.5])

    def last_action(z_t, x, k):  # the last executed action: entry 1 + 3 of the chunk
        seen.append(z_t)
        return x[:, 4]

    scorer = LatentDynamicsScorer(
        last_action, positives=target[None], obstacles=[torch.tensor([[-0.6, 0.5]])], sigma=16.0
    )
    ends = {}
    for rule in ("none", "positive"):
        sampler = GuidedDDIMSampler(guidance=GuidanceConfig(rule=rule, scale=1.0, repeats=2))
        out = adapter.predict_action(
            obs, sampler=sampler, scorer=scorer, generator=torch.Generator().manual_seed(3)
        )
        ends[rule] = (out["action_pred"][:, -1] - target).norm(dim=-1)
        assert out["denoiser_calls"] == 20
    assert seen and all(s["obs"] is obs for s in seen)  # the inner cond: the raw history
    assert ends["positive"].mean() < ends["none"].mean() - 0.1, ends


def test_ldmg_eval_runs_a_lerobot_checkpoint_end_to_end(tmp_path):
    """``ldmg cubes eval --policy lerobot:DIR``: a tiny cell per method with the shipped classifier
    as scorer; results.json records the LeRobot checkpoint."""
    import json

    from ldmg.cli import main

    ckpt = tmp_path / "pretrained_model"
    tiny_cube_policy(ckpt)
    out = tmp_path / "eval"
    argv = ["cubes", "eval", "--layout", "cube_blockade", "--methods", "none,ldmg", "--runs", "3"]
    argv += ["--horizon", "10", "--policy", f"lerobot:{ckpt}", "--out", str(out)]
    assert main([*argv, "--no-progress", "--threads", "1"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert [c["method"] for c in res["cells"]] == ["none", "ldmg"]
    for c in res["cells"]:
        assert c["runs"] == 3 and sum(c["counts"].values()) == 3
    pol = res["config"]["checkpoints"]["policy"]
    assert pol["kind"] == "lerobot" and pol["path"] == str(ckpt)
    assert pol["config"]["type"] == "diffusion" and pol["config"]["n_action_steps"] == 4
    assert res["config"]["n_action_steps"] == 4
    assert (out / "table.md").read_text().count("LDMG") >= 1


def test_ldmg_eval_lerobot_errors_are_one_line(tmp_path, capsys):
    from ldmg.cli import main

    (tmp_path / "config.json").write_text('{"type": "act"}')
    tiny_cube_policy(tmp_path / "ok")
    cases = [
        ([f"lerobot:{tmp_path / 'missing'}"], "config.json"),
        ([f"lerobot:{tmp_path}"], "DiffusionPolicy"),
        ([f"lerobot:{tmp_path / 'ok'}", "--methods", "best_of_n"], "guidance rules only"),
        ([f"lerobot:{tmp_path / 'ok'}", "--scorer", "oracle"], "--scorer classifier only"),
    ]
    for spec, word in cases:
        argv = [
            "cubes",
            "eval",
            "--layout",
            "cube_blockade",
            "--out",
            str(tmp_path / "o"),
            "--runs",
            "1",
        ]
        assert main([*argv, "--policy", *spec]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1, err
        assert err.startswith("ldmg cubes eval: error: --policy lerobot:") and word in err, err
    assert not (tmp_path / "o").exists()


def test_lerobot_train_writes_a_checkpoint_ldmg_eval_loads(tmp_path):
    """``ldmg cubes train-lerobot`` on a tiny synthetic store: a few
    steps, then
    the saved pretrained_model loads as ``lerobot:DIR`` and acts; the batches follow
    LeRobot's alignment (chunk t-1 ... t+14, pads marked)."""
    import json

    import numpy as np

    from ldmg.benchmarks.cubetouch.data.store import CubeDataset, CubeWindows, write_store
    from ldmg.benchmarks.cubetouch.training import lerobot as lerobot_train
    from ldmg.integrations.lerobot.eval_policy import load_lerobot_policy

    rng = np.random.default_rng(0)
    lengths = [30, 25, 40, 35]
    n = sum(lengths)
    data = {
        "agent_pos": rng.uniform(50, 460, (n, 2)),
        "agent_vel": rng.normal(size=(n, 2)),
        "cube_pos": rng.uniform(50, 460, (n, 4, 2)),
        "cube_angle": np.zeros((n, 4)),
        "action": rng.uniform(-0.8, 0.8, (n, 2)),
    }
    store = tmp_path / "tiny.zarr"
    write_store(store, data, np.cumsum(lengths), np.arange(4), np.arange(4))
    w = CubeWindows(CubeDataset(store), obs_horizon=2, action_horizon=16, action_offset=-1)
    b = lerobot_train.lerobot_batch(w, np.array([0, 29]))  # the first and last step of ep 0
    assert b["observation.state"].shape == (2, 2, 2)
    assert b["observation.environment_state"].shape == (2, 2, 8)
    assert b["action_is_pad"][0].tolist() == [True] + [False] * 15
    assert b["action_is_pad"][1].tolist() == [False, False] + [True] * 14
    assert torch.equal(b["action"][1, 1], torch.from_numpy(data["action"][29]).float())
    out = tmp_path / "run"
    argv = ["--data", str(store), "--out", str(out), "--steps", "3", "--batch-size", "8"]
    argv += ["--log-every", "1", "--checkpoint-every", "2", "--val-fraction", "0.25"]
    assert lerobot_train.main(argv) == 0
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["steps"] == 3 and summary["stopped_by"] == "steps"
    assert len((out / "train_log.jsonl").read_text().splitlines()) == 3
    adapter = load_lerobot_policy(f"lerobot:{out / 'pretrained_model'}")
    assert adapter.checkpoint["extra"]["step"] == 3
    cfg = adapter.policy.config
    assert (cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps) == (16, 2, 14)
    assert (cfg.noise_scheduler_type, cfg.num_inference_steps) == ("DDIM", 10)
    act = adapter.predict_action(cube_obs(2), generator=torch.Generator().manual_seed(0))
    assert act["action_pred"].shape == (2, 14, 2)
