"""The scorers: one forward, batched gradients, and the distances of eqs. 1, 3, 4."""

import pytest
import torch

from ldmg.guidance import additive, perp_neg
from ldmg.scorers import ClassifierScorer, LatentDynamicsScorer, batched_gradients

F64 = torch.float64


class CountingNet(torch.nn.Module):
    def __init__(self, d_in: int, d_out: int):
        super().__init__()
        self.net = torch.nn.Sequential(
            torch.nn.Linear(d_in + 1, 32), torch.nn.Tanh(), torch.nn.Linear(32, d_out)
        ).double()
        self.calls = 0

    def forward(self, x, k, cond=None):
        self.calls += 1
        return self.net(torch.cat([x.flatten(1), k[:, None].to(x.dtype) / 100], 1))


def _x(b=5, t=4, da=2, seed=0):
    return torch.randn(b, t, da, generator=torch.Generator().manual_seed(seed), dtype=F64)


def test_classifier_scorer_matches_separate_backward_passes_with_one_forward():
    net = CountingNet(8, 4)
    scorer = ClassifierScorer(net, target=0, obstacles=[1, 2, 3])
    x, k = _x(), torch.full((5,), 30)
    s = scorer(x, k, None)
    assert net.calls == 1
    assert s.f.shape == (5, 8) and s.dist.shape == (5, 3) and s.dist_grad.shape == (5, 3, 8)
    for col, sign in [(0, 1.0), (1, -1.0), (2, -1.0), (3, -1.0)]:
        xx = x.clone().requires_grad_(True)
        logp = torch.log_softmax(net(xx, k), -1)[:, col] * sign
        (g,) = torch.autograd.grad(logp.sum(), xx)
        got = s.f if col == 0 else s.dist_grad[:, col - 1]
        torch.testing.assert_close(got, g.flatten(1))
        val = s.d_pos if col == 0 else s.dist[:, col - 1]
        torch.testing.assert_close(val, logp.detach())


def test_softmax_identity_makes_additive_a_rescaled_positive_and_perp_neg_positive():
    # With one softmax over target and all obstacles, sum_c p_c grad log p_c = 0, so under
    # eq. 1's log-sum-exp f- = p_t / (1 - p_t) f.
    net = CountingNet(8, 4)
    s = ClassifierScorer(net, target=2, obstacles=[0, 1, 3])(_x(seed=3), torch.full((5,), 0), None)
    p_t = s.d_pos.exp()
    torch.testing.assert_close(
        additive(s.f, s.dist, s.dist_grad), s.f / (1 - p_t)[:, None], rtol=1e-9, atol=1e-12
    )
    torch.testing.assert_close(perp_neg(s.f, s.dist, s.dist_grad), s.f, rtol=1e-9, atol=1e-12)
    # DynaGuide's mean weighting breaks the identity.
    assert not torch.allclose(perp_neg(s.f, s.dist, s.dist_grad, "mean"), s.f)


def test_classifier_scorer_validates_indices():
    with pytest.raises(ValueError, match="must not also be an obstacle"):
        ClassifierScorer(lambda x, k, c: x, target=1, obstacles=[1, 2])
    with pytest.raises(ValueError, match="distinct"):
        ClassifierScorer(lambda x, k, c: x, target=0, obstacles=[1, 1])


def test_batched_gradients_fall_back_without_changing_values():
    x = torch.randn(3, 5, dtype=F64, requires_grad=True)
    y = torch.stack([x.pow(2).sum(1), x.sin().sum(1)], 1)
    g = batched_gradients(y, x)
    torch.testing.assert_close(g[:, 0], 2 * x.detach())
    torch.testing.assert_close(g[:, 1], x.detach().cos())


def test_latent_scorer_distances_match_equations_by_hand():
    # A dynamics model that is the identity on the (flattened) 2-d chunk: z_hat = x.
    pos = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=F64)
    obs_a = torch.tensor([[-1.0, 0.0]], dtype=F64)
    obs_b = torch.tensor([[0.0, -1.0], [2.0, 2.0]], dtype=F64)
    sigma = 0.5
    scorer = LatentDynamicsScorer(
        dynamics=lambda z, x, k: x.flatten(1),
        positives=pos,
        obstacles=[obs_a, obs_b],
        sigma=sigma,
    )
    x = torch.tensor([[[0.3, -0.2]]], dtype=F64)
    s = scorer(x, torch.zeros(1, dtype=torch.long), None)
    z = x.flatten(1)[0]

    def sq(e):
        return ((e - z) ** 2).sum()

    d_pos = torch.log(sum(torch.exp(-sq(e) / sigma) for e in pos))
    d_a = -torch.log(torch.exp(-sq(obs_a[0]) / sigma))
    d_b = -torch.log(sum(torch.exp(-sq(e) / sigma) for e in obs_b))
    torch.testing.assert_close(s.d_pos[0], d_pos)
    torch.testing.assert_close(s.dist[0], torch.stack([d_a, d_b]))
    # eq. 3: f = grad log sum exp(-||e - z||^2 / sigma) = sum_i w_i 2 (e_i - z) / sigma.
    w = torch.softmax(torch.stack([-sq(e) / sigma for e in pos]), 0)
    f = sum(wi * 2 * (e - z) / sigma for wi, e in zip(w, pos, strict=True))
    torch.testing.assert_close(s.f[0], f)
    # d_a's gradient points away from the single avoid embedding.
    torch.testing.assert_close(s.dist_grad[0, 0], 2 * (z - obs_a[0]) / sigma)


def test_latent_scorer_l2_metric_and_path_frames():
    pos = torch.zeros(1, 2, dtype=F64)
    obstacle = torch.tensor([[3.0, 4.0]], dtype=F64)

    def frames(z, x, k):
        return torch.stack([x.flatten(1), 2 * x.flatten(1)], 1)  # (B, F=2, Z)

    scorer = LatentDynamicsScorer(frames, pos, [obstacle], sigma=2.0, metric="l2")
    x = torch.tensor([[[3.0, 4.0]]], dtype=F64)
    s = scorer(x, torch.zeros(1, dtype=torch.long), None)
    # frames: (3, 4) at distance 5 from pos, 0 from the obstacle; (6, 8): 10 and 5.
    expect_pos = torch.logsumexp(torch.tensor([-5.0 / 2, -10.0 / 2], dtype=F64), 0)
    expect_obs = -torch.logsumexp(torch.tensor([0.0, -5.0 / 2], dtype=F64), 0)
    torch.testing.assert_close(s.d_pos[0], expect_pos)
    torch.testing.assert_close(s.dist[0, 0], expect_obs, atol=1e-6, rtol=1e-6)


def test_latent_scorer_one_forward_and_matches_separate_backwards():
    calls = []
    lin = torch.nn.Linear(9, 3).double()

    def dynamics(z, x, k):
        calls.append(1)
        return lin(torch.cat([x.flatten(1), z], 1))

    g = torch.Generator().manual_seed(1)
    pos = torch.randn(4, 3, generator=g, dtype=F64)
    obstacles = [torch.randn(5, 3, generator=g, dtype=F64) for _ in range(3)]
    encoder = lambda cond: cond * 2  # noqa: E731
    scorer = LatentDynamicsScorer(dynamics, pos, obstacles, encoder=encoder, sigma=1.5)
    x, cond = _x(b=4, t=3, da=2), torch.randn(4, 3, dtype=F64)
    s = scorer(x, torch.zeros(4, dtype=torch.long), cond)
    assert len(calls) == 1
    for c in range(4):
        xx = x.clone().requires_grad_(True)
        v = scorer.distances(dynamics(encoder(cond), xx, None))[:, c]
        (gr,) = torch.autograd.grad(v.sum(), xx)
        got = s.f if c == 0 else s.dist_grad[:, c - 1]
        torch.testing.assert_close(got, gr.flatten(1))


def test_latent_scorer_validates():
    with pytest.raises(ValueError, match="sigma"):
        LatentDynamicsScorer(lambda z, x, k: x, torch.zeros(1, 2), [], sigma=0)
    with pytest.raises(ValueError, match=r"obstacles\[0\]"):
        LatentDynamicsScorer(lambda z, x, k: x, torch.zeros(1, 2), [torch.zeros(1, 3)])
    with pytest.raises(ValueError, match="metric"):
        LatentDynamicsScorer(lambda z, x, k: x, torch.zeros(1, 2), [], metric="l1")
