"""DiffusionPolicy: config validation, shapes, the sampler interface, the image path."""

from __future__ import annotations

import re

import pytest
import torch

from ldmg.models.policy import DiffusionPolicy, PolicyConfig
from ldmg.sampler import GuidanceConfig, GuidedDDIMSampler

TINY = {"down_dims": (16, 32), "n_groups": 4, "step_embed_dim": 16}


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"n_action_steps": 17}, "n_action_steps"),
        ({"n_action_steps": 0}, "n_action_steps"),
        ({"obs_type": "pixels"}, "obs_type"),
        ({"down_dims": (30, 60)}, "down_dims[0]"),
        ({"horizon": 10, "n_action_steps": 8, "down_dims": (8, 16, 32)}, "horizon"),
        ({"kernel_size": 4}, "kernel_size"),
        ({"obs_horizon": 0}, "obs_horizon"),
        ({"down_dims": [32, 64]}, "down_dims"),
    ],
)
def test_config_rejects_bad_values_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match="^" + re.escape(field)):
        PolicyConfig(**kwargs)


def test_defaults_are_the_reference_horizons():
    cfg = PolicyConfig()
    assert (cfg.obs_horizon, cfg.horizon, cfg.n_action_steps) == (2, 16, 14)
    assert cfg.schedule.num_train_timesteps == 100
    assert cfg.schedule.beta_schedule == "squaredcos_cap_v2"


def test_denoise_and_loss_shapes():
    torch.manual_seed(0)
    policy = DiffusionPolicy(PolicyConfig(**TINY))
    obs = torch.rand(3, 2, 10) * 2 - 1
    cond = policy.make_cond(obs)
    assert cond["obs"] is obs and cond["global_cond"].shape == (3, 20)
    x = torch.randn(3, 16, 2)
    eps = policy.denoise(x, torch.tensor([0, 50, 99]), cond)
    assert eps.shape == (3, 16, 2)
    loss = policy.compute_loss({"obs": obs, "action": torch.rand(3, 16, 2) * 2 - 1})
    assert loss.ndim == 0 and torch.isfinite(loss)


def test_predict_action_uses_the_sampler_and_is_seeded():
    torch.manual_seed(0)
    policy = DiffusionPolicy(PolicyConfig(**TINY, n_action_steps=8)).eval()
    obs = torch.rand(4, 2, 10) * 2 - 1
    out = policy.predict_action(obs, generator=torch.Generator().manual_seed(3))
    assert out["action"].shape == (4, 8, 2) and out["action_pred"].shape == (4, 16, 2)
    torch.testing.assert_close(out["action"], out["action_pred"][:, :8])
    again = policy.predict_action(obs, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(out["action_pred"], again["action_pred"], rtol=0, atol=0)
    assert out["action_pred"].abs().max() <= 1.0  # clip_sample
    # the default sampler is a plain DDIM loop on the policy's schedule
    plain = GuidedDDIMSampler(policy.config.schedule, GuidanceConfig(rule="none", repeats=1))
    same = policy.predict_action(obs, sampler=plain, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(out["action_pred"], same["action_pred"], rtol=0, atol=0)


def test_obs_normaliser_is_in_the_state_dict_and_actions_are_not_normalised():
    policy = DiffusionPolicy(PolicyConfig(**TINY))
    policy.obs_normalizer.fit(torch.tensor([[0.0] * 10, [0.5] * 10]))
    sd = policy.state_dict()
    assert torch.equal(sd["obs_normalizer.max"], torch.full((10,), 0.5))
    assert not any("action" in k and "normal" in k for k in sd)
    y = policy.obs_normalizer(torch.full((10,), 0.25))
    torch.testing.assert_close(y, torch.zeros(10))


def test_image_path_trains_on_tiny_data():
    from ldmg.benchmarks.cubetouch.sim.render import render_batch

    torch.manual_seed(0)
    cfg = PolicyConfig(**TINY, obs_type="image", obs_dim=2, image_feature_dim=8)
    policy = DiffusionPolicy(cfg)
    rng = torch.Generator().manual_seed(0)
    b = 4
    agent = torch.rand(b * 2, 2, generator=rng) * 400 + 50
    cubes = torch.rand(b * 2, 4, 2, generator=rng) * 400 + 50
    images = render_batch(agent.numpy(), cubes.numpy(), torch.zeros(b * 2, 4).numpy(), 32)
    image = torch.as_tensor(images).permute(0, 3, 1, 2).reshape(b, 2, 3, 32, 32)
    obs = {"image": image, "agent_pos": (agent / 256 - 1).reshape(b, 2, 2)}
    batch = {"obs": obs, "action": torch.rand(b, 16, 2, generator=rng) * 2 - 1}
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    losses = []
    for _ in range(8):
        loss = policy.compute_loss(batch, torch.Generator().manual_seed(1))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]
    assert any(
        p.grad is not None and p.grad.abs().sum() > 0 for p in policy.image_encoder.parameters()
    )
    out = policy.eval().predict_action(obs, generator=torch.Generator().manual_seed(0))
    assert out["action"].shape == (b, 14, 2)


def test_guided_predict_action_gets_gradients_through_the_scorer():
    from ldmg.models.classifier import ClassifierConfig, NoisyChunkClassifier
    from ldmg.scorers import ClassifierScorer

    torch.manual_seed(0)
    policy = DiffusionPolicy(PolicyConfig(**TINY)).eval()
    clf = NoisyChunkClassifier(ClassifierConfig(hidden_dim=16)).eval().requires_grad_(False)
    scorer = ClassifierScorer(lambda x, k, cond: clf(cond["obs"], x, k), 0, [1, 2, 3])
    obs = torch.rand(3, 2, 10) * 2 - 1
    guided = GuidedDDIMSampler(policy.config.schedule, GuidanceConfig("ldmg", 1.0, repeats=2))
    plain = GuidedDDIMSampler(policy.config.schedule, GuidanceConfig("none", repeats=2))
    out = policy.predict_action(
        obs, guided, scorer, torch.Generator().manual_seed(0), return_diagnostics=True
    )
    ref = policy.predict_action(obs, plain, None, torch.Generator().manual_seed(0))
    assert len(out["diagnostics"]) == 10 * 2
    assert all(float(d.f_norm.min()) > 0 for d in out["diagnostics"])
    assert not torch.allclose(out["action_pred"], ref["action_pred"])
    assert not torch.is_grad_enabled() or out["action_pred"].grad_fn is None
