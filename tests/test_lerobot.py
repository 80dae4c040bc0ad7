"""ldmg.lerobot: steering a LeRobot DiffusionPolicy through its own select_action.

Runs in the LeRobot environment (Python >= 3.12, ``make test-lerobot``); skipped where
lerobot is not installed (the main .venv). The policies are tiny, randomly initialised,
on a state-only config (robot state + environment state, no images).
"""

from __future__ import annotations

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
from ldmg.lerobot import LeRobotCond, action_unnormalizer, load_policy, steer

ROOT = Path(__file__).resolve().parents[1]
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


def guided_minus_unguided(cfg, target, obstacle, seeds, scheduler="DDPM"):
    """Per seed: distance of the executed chunk's last action to the target and to the
    obstacle, unguided and steered (8 actions = the whole horizon per chunk)."""
    rows = []
    for seed in seeds:
        policy, pre, post = tiny(scheduler, seed=seed, n_action_steps=7)
        unnorm = action_unnormalizer(post)
        scorer = end_point_scorer(target, obstacle, unnorm)
        base = rollout(policy, pre, post, seed, steps=7)[:, -1]
        with steer(policy, scorer, cfg, unnormalize=unnorm):
            steered = rollout(policy, pre, post, seed, steps=7)[:, -1]
        tgt, obs = torch.tensor(target), torch.tensor(obstacle)
        rows.append(
            (
                (base - tgt).norm(dim=-1).mean().item(),
                (steered - tgt).norm(dim=-1).mean().item(),
                (base - obs).norm(dim=-1).mean().item(),
                (steered - obs).norm(dim=-1).mean().item(),
            )
        )
    return torch.tensor(rows)


@pytest.mark.parametrize("scheduler", ["DDPM", "DDIM"])
def test_positive_guidance_moves_the_actions_to_the_target(scheduler):
    cfg = GuidanceConfig(rule="positive", scale=1.0, repeats=1)
    d = guided_minus_unguided(cfg, [1.5, 2.5], [-1.5, -0.5], range(4), scheduler)
    print(scheduler, d)
    assert (d[:, 1] < d[:, 0] - 0.5).all()


@pytest.mark.parametrize("rule", ["ldmg", "additive"])
def test_obstacle_rules_move_the_actions_away_from_the_obstacle(rule):
    cfg = GuidanceConfig(rule=rule, scale=1.0, repeats=1)
    d = guided_minus_unguided(cfg, [1.5, 2.5], [0.0, 1.0], range(4))
    print(rule, d)
    assert (d[:, 3] > d[:, 2] + 0.1).all()
    assert (d[:, 1] < d[:, 0]).all()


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


def test_readme_steer_a_lerobot_policy_example_runs():
    text = (ROOT / "README.md").read_text()
    section = text.split("## Steer a LeRobot policy", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env
    )
    assert out.returncode == 0, out.stderr
    assert "steered closer to the target: True" in out.stdout
