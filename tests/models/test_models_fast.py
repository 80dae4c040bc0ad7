"""The opt-in fast forward (ldmg.models.fast) against the UNet's own: the same function
within float32 rounding on the shipped policy and on other shapes, and the default path
untouched (bit for bit) by building or using it."""

from __future__ import annotations

import pytest
import torch

from ldmg.models import DiffusionPolicy, PolicyConfig, default_policy_path, load_policy
from ldmg.models.fast import FastUnet1D, accelerate


def _inputs(policy, b, seed=0):
    g = torch.Generator().manual_seed(seed)
    cfg = policy.config
    x = torch.randn(b, cfg.horizon, cfg.action_dim, generator=g)
    k = torch.randint(0, cfg.schedule.num_train_timesteps, (b,), generator=g)
    obs = torch.rand(b, cfg.obs_horizon, cfg.obs_dim, generator=g) * 2 - 1
    return x, k, policy.make_cond(obs)


@pytest.fixture(scope="module")
def shipped():
    return load_policy(default_policy_path())


@pytest.mark.parametrize("b", [1, 7, 64])
def test_fast_unet_matches_the_shipped_unet(shipped, b):
    x, k, cond = _inputs(shipped, b)
    with torch.no_grad():
        ref = shipped.unet(x, k, cond["global_cond"])
        got = FastUnet1D(shipped.unet)(x, k, cond["global_cond"])
    assert got.shape == ref.shape
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=2e-5)


@pytest.mark.parametrize(
    "cfg",
    [
        PolicyConfig(down_dims=(8, 16), step_embed_dim=8, n_groups=4, kernel_size=3),
        PolicyConfig(down_dims=(16, 32, 64, 64), horizon=16, n_groups=8, kernel_size=5),
        PolicyConfig(
            down_dims=(8,), horizon=6, n_action_steps=4, action_dim=3, obs_dim=4, n_groups=2
        ),
    ],
    ids=["k3-two-levels", "four-levels", "one-level"],
)
def test_fast_unet_matches_on_other_shapes(cfg):
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg).eval()
    for p in policy.unet.parameters():  # non-trivial norms and biases
        p.data.add_(0.1 * torch.randn_like(p))
    x, k, cond = _inputs(policy, 5)
    with torch.no_grad():
        ref = policy.unet(x, k, cond["global_cond"])
        got = FastUnet1D(policy.unet)(x, k, cond["global_cond"])
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=2e-5)


def test_accelerate_is_opt_in_and_leaves_the_default_bit_identical():
    plain, fast = load_policy(default_policy_path()), load_policy(default_policy_path())
    x, k, cond = _inputs(plain, 50)
    with torch.no_grad():
        before = plain.denoise(x, k, cond)
        FastUnet1D(plain.unet)  # building a fast path over it changes nothing
        assert torch.equal(plain.denoise(x, k, cond), before)
        accelerate(fast)
        got = fast.denoise(x, k, cond)
        assert torch.equal(plain.denoise(x, k, cond), before)
        assert torch.equal(fast.unet(x, k, cond["global_cond"]), before)  # its UNet untouched
    torch.testing.assert_close(got, before, rtol=1e-5, atol=2e-5)
    assert not torch.equal(got, before)  # it is another order of float operations


def test_accelerated_policy_samples_close_to_the_default(shipped):
    fast = accelerate(load_policy(default_policy_path()))
    obs = torch.rand(8, 2, shipped.config.obs_dim) * 2 - 1
    ref = shipped.predict_action(obs, generator=torch.Generator().manual_seed(3))
    got = fast.predict_action(obs, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(got["action_pred"], ref["action_pred"], rtol=1e-4, atol=1e-4)
