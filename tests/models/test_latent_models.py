"""The latent path's models on their own: phi's kinds and standardiser, h_theta's shapes and
its noise augmentation (the classifier's), the path-frame rule, config validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ldmg.benchmarks.cubetouch.scorers.latent.encoder import (
    EncoderConfig,
    ObservationEncoder,
    render_frames,
)
from ldmg.benchmarks.cubetouch.sim.env import state_obs
from ldmg.benchmarks.cubetouch.sim.layouts import get_layout
from ldmg.benchmarks.cubetouch.sim.render import render_batch
from ldmg.benchmarks.cubetouch.training.latent_data import path_offsets
from ldmg.models.classifier import ClassifierConfig, NoisyChunkClassifier
from ldmg.models.dynamics import DynamicsConfig, LatentDynamics


def _states(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    lay = get_layout("random")
    draws = [lay.sample(rng) for _ in range(n)]
    return {
        "agent_pos": np.stack([d[0] for d in draws]),
        "cube_pos": np.stack([d[1] for d in draws]),
        "cube_angle": np.stack([d[2] for d in draws]),
    }


def test_state_phi_is_the_standardised_state_observation():
    enc = ObservationEncoder(EncoderConfig(phi="state", latent_dim=10))
    st = _states(64)
    raw = torch.from_numpy(state_obs(st["agent_pos"], st["cube_pos"]))
    torch.testing.assert_close(enc.encode_states(st), raw)  # identity before fitting
    summary = enc.fit_standardizer(raw)
    z = enc.encode_states(st)
    torch.testing.assert_close(z, (raw - raw.mean(0)) / summary["scale"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(z.mean(0), torch.zeros(10), atol=1e-5, rtol=0)
    assert float(z.pow(2).sum(-1).mean()) == pytest.approx(1.0, rel=1e-4)


def test_image_phi_renders_encodes_and_reconstructs():
    torch.manual_seed(0)
    enc = ObservationEncoder(EncoderConfig(image_size=32, latent_dim=6, width=8))
    st = _states(5)
    x = enc.preprocess(st)
    assert x.dtype == torch.uint8 and x.shape == (5, 3, 32, 32)
    expect = render_batch(st["agent_pos"], st["cube_pos"], st["cube_angle"], 32)
    np.testing.assert_array_equal(x.numpy(), expect.transpose(0, 3, 1, 2))
    assert enc.encode_states(st).shape == (5, 6)
    assert enc.reconstruct(x).shape == (5, 3, 32, 32)
    loss = enc.reconstruction_loss(x)
    loss.backward()
    assert loss.item() > 0 and enc.autoencoder.to_latent.weight.grad is not None
    big = ObservationEncoder(EncoderConfig(image_size=64, latent_dim=4, width=4, fg_weight=5.0))
    assert big.encode_states(st).shape == (5, 4)
    assert big.reconstruction_loss(big.preprocess(st)).item() > 0


def test_parallel_rendering_matches_serial():
    st = _states(300, seed=1)
    args = (st["agent_pos"], st["cube_pos"], st["cube_angle"], 32)
    np.testing.assert_array_equal(render_frames(*args, workers=2), render_frames(*args))


def test_encoder_config_validation():
    with pytest.raises(ValueError, match="latent_dim must be 10"):
        EncoderConfig(phi="state")
    with pytest.raises(ValueError, match="power of two"):
        EncoderConfig(image_size=48)
    with pytest.raises(ValueError, match="phi must be one of"):
        EncoderConfig(phi="dino")
    with pytest.raises(ValueError, match="only phi='image'"):
        ObservationEncoder(EncoderConfig(phi="state", latent_dim=10)).reconstruction_loss(
            torch.zeros(1, 10)
        )


@pytest.mark.parametrize("n_frames", [1, 3])
def test_dynamics_shapes_residual_and_batch_check(n_frames):
    torch.manual_seed(0)
    dyn = LatentDynamics(DynamicsConfig(latent_dim=5, n_frames=n_frames, hidden_dim=16))
    z, x, k = torch.randn(4, 5), torch.randn(4, 16, 2), torch.full((4,), 30)
    out = dyn(z, x, k)
    assert out.shape == ((4, 5) if n_frames == 1 else (4, n_frames, 5))
    assert dyn(z, x, torch.tensor(30)).shape == out.shape  # scalar k
    torch.nn.init.zeros_(dyn.mlp[-1].weight)
    torch.nn.init.zeros_(dyn.mlp[-1].bias)
    torch.testing.assert_close(dyn.frames(z, x, k), z[:, None].expand(4, n_frames, 5))
    assert dyn.config.variant == ("endpoint" if n_frames == 1 else "path")
    with pytest.raises(ValueError, match="rows"):
        dyn(z, x[:3], k[:3])


def test_dynamics_noise_augmentation_is_the_classifiers():
    dyn = LatentDynamics(DynamicsConfig(latent_dim=3, hidden_dim=8))
    clf = NoisyChunkClassifier(ClassifierConfig(hidden_dim=8))
    k1, m1 = dyn.sample_noise_levels(4096, torch.Generator().manual_seed(5))
    k2, m2 = clf.sample_noise_levels(4096, torch.Generator().manual_seed(5))
    assert torch.equal(k1, k2) and torch.equal(m1, m2)
    assert 0.4 < m1.float().mean() < 0.6 and k1.max() <= 99 and (k1[~m1] == 0).all()
    a = torch.rand(4096, 16, 2) * 2 - 1
    x1 = dyn.noisy_chunk(a, k1, m1, torch.Generator().manual_seed(1))
    x2 = clf.noisy_chunk(a, k2, m2, torch.Generator().manual_seed(1))
    assert torch.equal(x1, x2) and torch.equal(x1[~m1], a[~m1])


def test_dynamics_loss_is_squared_latent_error():
    dyn = LatentDynamics(DynamicsConfig(latent_dim=2, n_frames=2, hidden_dim=8, noised_fraction=0))
    z, a = torch.randn(3, 2), torch.rand(3, 16, 2)
    target = torch.randn(3, 2, 2)
    loss, logs = dyn.compute_loss(z, a, target)
    with torch.no_grad():
        pred = dyn.frames(z, a, torch.zeros(3, dtype=torch.long))
    torch.testing.assert_close(loss, (pred - target).pow(2).sum(-1).mean())
    assert logs["mse_end"] == pytest.approx(
        float((pred[:, 1] - target[:, 1]).pow(2).sum(-1).mean())
    )


def test_path_offsets_by_hand():
    # t = 0, T = 8, F = 4: 2, 4, 6, 8; t = 5, T = 8: 5.75 -> 6, 6.5 -> 6 (rint), 7.25 -> 7, 8.
    got = path_offsets(np.array([0, 5]), np.array([8, 8]), 4)
    np.testing.assert_array_equal(got, [[2, 4, 6, 8], [6, 6, 7, 8]])
    np.testing.assert_array_equal(path_offsets(np.array([3]), np.array([10]), 1), [[10]])


def test_dynamics_config_validation():
    with pytest.raises(ValueError, match="n_frames"):
        DynamicsConfig(n_frames=0)
    with pytest.raises(ValueError, match="k_embed_dim must be even"):
        DynamicsConfig(k_embed_dim=7)
    with pytest.raises(ValueError, match="noise_p"):
        DynamicsConfig(noise_p=0.0)
