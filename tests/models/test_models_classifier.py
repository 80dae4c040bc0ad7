"""NoisyChunkClassifier: the losses use log-softmax correctly, the noise augmentation, the
obs-only baseline, config validation."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from ldmg.models.classifier import ClassifierConfig, NoisyChunkClassifier, classification_loss
from ldmg.scorers import ClassifierScorer


def test_ce_is_negative_log_softmax_of_the_logits():
    logits = torch.tensor([[2.0, 0.0, -1.0, 0.5], [0.0, 0.0, 0.0, 0.0]])
    labels = torch.tensor([0, 3])
    expected = -(torch.log_softmax(logits, -1)[torch.arange(2), labels]).mean()
    torch.testing.assert_close(classification_loss(logits, labels, "ce"), expected)
    # by hand for the uniform row: -log(1/4)
    row = classification_loss(logits[1:], labels[1:], "ce")
    assert math.isclose(row.item(), math.log(4), rel_tol=1e-6)


def test_softmax_ce_is_the_dynaguide_defect():
    logits = torch.tensor([[20.0, -20.0, -20.0, -20.0]])
    labels = torch.tensor([0])
    p = logits.softmax(-1)
    expected = -torch.log_softmax(p, -1)[0, 0]
    torch.testing.assert_close(classification_loss(logits, labels, "softmax_ce"), expected)
    # even a perfectly confident, correct prediction keeps a loss of log(1 + 3/e) > 0
    assert math.isclose(expected.item(), math.log(1 + 3 / math.e), rel_tol=1e-5)
    assert classification_loss(logits, labels, "ce").item() < 1e-6
    with pytest.raises(ValueError, match="loss"):
        classification_loss(logits, labels, "mse")


def test_log_probs_are_log_softmax_and_match_the_scorer():
    torch.manual_seed(0)
    clf = NoisyChunkClassifier(ClassifierConfig(hidden_dim=16)).eval()
    obs, x, k = torch.rand(3, 2, 10), torch.randn(3, 16, 2), torch.tensor([0, 10, 90])
    logp = clf.log_probs(obs, x, k)
    torch.testing.assert_close(logp.exp().sum(-1), torch.ones(3))
    torch.testing.assert_close(logp, F.log_softmax(clf(obs, x, k), -1))
    scorer = ClassifierScorer(lambda xx, kk, cond: clf(cond["obs"], xx, kk), 0, [1, 2, 3])
    s = scorer(x, k, {"obs": obs})
    torch.testing.assert_close(s.d_pos, logp[:, 0])
    torch.testing.assert_close(s.dist, -logp[:, 1:])
    assert s.f.shape == (3, 32) and s.f.abs().sum() > 0


def test_noise_levels_geometric_on_half_the_batch():
    clf = NoisyChunkClassifier(ClassifierConfig(hidden_dim=8))
    k, noised = clf.sample_noise_levels(200_000, torch.Generator().manual_seed(0))
    assert abs(noised.float().mean().item() - 0.5) < 0.01
    assert (k[~noised] == 0).all() and k.min() >= 0 and k.max() <= 99
    kn = k[noised].float()
    # failures before the first success, p = 0.05, clipped at 99: E = (1-p)/p (1 - (1-p)^99)
    mean = 0.95 / 0.05 * (1 - 0.95**99)
    assert abs(kn.mean().item() - mean) < 0.3
    assert abs((kn == 0).float().mean().item() - 0.05) < 0.005
    assert abs((kn == 99).float().mean().item() - 0.95**99) < 0.002


def test_noisy_chunk_keeps_clean_rows():
    clf = NoisyChunkClassifier(ClassifierConfig(hidden_dim=8))
    a = torch.rand(4, 16, 2)
    k = torch.tensor([0, 50, 99, 0])
    noised = torch.tensor([False, True, True, True])
    x = clf.noisy_chunk(a, k, noised, torch.Generator().manual_seed(0))
    assert torch.equal(x[0], a[0])
    assert not torch.allclose(x[2], a[2])


def test_obs_only_baseline_ignores_the_chunk():
    torch.manual_seed(0)
    clf = NoisyChunkClassifier(ClassifierConfig(hidden_dim=16, use_chunk=False))
    obs, k = torch.rand(2, 2, 10), torch.tensor([0, 0])
    torch.testing.assert_close(
        clf(obs, torch.randn(2, 16, 2), k), clf(obs, torch.randn(2, 16, 2), k)
    )


def test_uses_the_latest_observation():
    torch.manual_seed(0)
    clf = NoisyChunkClassifier(ClassifierConfig(hidden_dim=16))
    obs, x, k = torch.rand(2, 2, 10), torch.randn(2, 16, 2), torch.tensor([5, 5])
    torch.testing.assert_close(clf(obs, x, k), clf(obs[:, -1], x, k))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"loss": "bce"}, "loss"), ({"noise_p": 0.0}, "noise_p"), ({"n_layers": 0}, "n_layers")],
)
def test_config_rejects_bad_values(kwargs, field):
    with pytest.raises(ValueError, match=f"^{field}"):
        ClassifierConfig(**kwargs)
