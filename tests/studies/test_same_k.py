"""The exact mixture denoiser and what the sampling loops do with it."""

import math

import pytest
import torch

from ldmg.schedule import NoiseScheduleConfig
from ldmg.studies.same_k import MixtureDenoiser, chunk_stats, main, mode_means, run_loops


def _alphas() -> torch.Tensor:
    return NoiseScheduleConfig().ddim().alphas_cumprod


def test_one_component_is_the_gaussian_posterior():
    means = mode_means(1, 0.6)
    model = MixtureDenoiser(means, 0.1, _alphas())
    x = torch.randn(5, 16, 2, generator=torch.Generator().manual_seed(0))
    k = torch.tensor([0, 10, 40, 70, 90])
    a = _alphas().double()[k].view(-1, 1, 1)
    var = a * 0.01 + 1 - a
    expected = means[0] + a.sqrt() * 0.01 / var * (x.double() - a.sqrt() * means[0])
    torch.testing.assert_close(model.posterior_mean(x, k), expected)


def test_eps_is_the_mmse_predictor_on_forward_samples():
    """On x_k = sqrt(a) x0 + sqrt(1 - a) eps the exact predictor beats scaled versions."""
    gen = torch.Generator().manual_seed(1)
    means = mode_means(4, 0.6)
    sigma = 0.1
    model = MixtureDenoiser(means, sigma, _alphas())
    n = 4000
    comp = torch.randint(0, 4, (n,), generator=gen)
    x0 = means[comp].float() + sigma * torch.randn(n, 16, 2, generator=gen)
    k = torch.full((n,), 50)
    a = float(_alphas()[50])
    eps = torch.randn(n, 16, 2, generator=gen)
    xk = math.sqrt(a) * x0 + math.sqrt(1 - a) * eps
    pred = model(xk, k)
    mse = ((pred - eps) ** 2).mean()
    for factor in (0.9, 1.1):
        assert mse < ((factor * pred - eps) ** 2).mean()


def test_same_k_collapses_onto_the_modes_and_keeps_their_shares():
    stats = {s.loop: s for s in run_loops(4, 0.1, 0.6, samples=400, seed=0)}
    plain, same4, renoise = (
        stats["plain DDIM (M = 1)"],
        stats["same-k M = 4"],
        stats["re-noise M = 4"],
    )
    assert 0.3 < plain.spread < 1.2 and 0.3 < renoise.spread < 1.2
    assert same4.spread < 0.2  # mode-seeking: the samples sit on the mode means
    for s in (plain, same4, renoise):
        assert abs(s.speed_ratio - 1) < 0.05
        assert s.collapsed == 0.0
        assert all(0.15 < v < 0.35 for v in s.mode_shares)


def test_chunk_stats_counts_a_standing_chunk_as_collapsed():
    means = mode_means(4, 0.6)
    x = torch.zeros(3, 16, 2)
    x[0] = means[2]
    st = chunk_stats(x, means, 0.1, 0.6)
    assert st["collapsed"] == pytest.approx(2 / 3)
    assert st["mode_shares"][2] == pytest.approx(1 / 3, abs=1e-3)


def test_bad_option_is_one_line(capsys):
    assert main(["--speed", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "speed" in err[0]
