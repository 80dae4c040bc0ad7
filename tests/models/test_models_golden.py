"""Golden regression tests: the SHIPPED checkpoints' outputs for a fixed seed and input must
not drift. The expected numbers were generated once from the shipped checkpoints by running
this file (``python tests/test_models_golden.py``); regenerate them only when the shipped
weights are deliberately replaced, and say so in the commit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ldmg.benchmarks.cubetouch.sim.env import state_obs
from ldmg.models import default_classifier_path, default_policy_path, load_classifier, load_policy

# Two observation histories (agent moving left, then a still agent), px -> state obs.
AGENT = [[(400.0, 300.0), (396.0, 300.0)], [(120.0, 420.0), (120.0, 420.0)]]
CUBES = [
    [(100.0, 100.0), (100.0, 400.0), (400.0, 100.0), (250.0, 250.0)],
    [(300.0, 80.0), (450.0, 450.0), (60.0, 200.0), (260.0, 330.0)],
]

EXPECTED_POLICY = [
    [
        [0.49602, 0.1609],
        [0.4789, 0.16151],
        [0.46299, 0.16414],
        [0.43951, 0.1528],
        [0.42097, 0.15334],
        [0.40114, 0.15751],
        [0.3816, 0.15853],
        [0.3642, 0.1529],
        [0.33881, 0.14728],
        [0.32348, 0.15336],
        [0.30435, 0.14543],
        [0.28177, 0.15319],
        [0.26532, 0.147],
        [0.24388, 0.14889],
        [0.23046, 0.1506],
        [0.21182, 0.14318],
    ],
    [
        [-0.5024, 0.64317],
        [-0.484, 0.64428],
        [-0.46146, 0.64153],
        [-0.44036, 0.64322],
        [-0.42164, 0.64337],
        [-0.40117, 0.641],
        [-0.37745, 0.64774],
        [-0.36295, 0.6344],
        [-0.34068, 0.64],
        [-0.31568, 0.63746],
        [-0.30023, 0.63377],
        [-0.27709, 0.63329],
        [-0.26019, 0.63604],
        [-0.23353, 0.64349],
        [-0.22439, 0.62467],
        [-0.19467, 0.62642],
    ],
]
EXPECTED_LOGITS = {
    "ce": [[-4.99146, -2.25962, -0.29897, 2.10297], [-0.68812, 1.35307, -0.96866, 0.90131]],
    "softmax_ce": [
        [-9.45571, 1.89036, -4.53635, 7.30083],
        [-5.18202, 14.71091, -10.27971, -4.17589],
    ],
}


def golden_obs() -> torch.Tensor:
    obs = [
        [state_obs(np.array(a), np.array(c)) for a in hist]
        for hist, c in zip(AGENT, CUBES, strict=True)
    ]
    return torch.tensor(np.array(obs), dtype=torch.float32)  # (2, 2, 10)


def policy_chunk() -> torch.Tensor:
    policy = load_policy(default_policy_path())
    out = policy.predict_action(golden_obs(), generator=torch.Generator().manual_seed(0))
    return out["action_pred"]


def classifier_logits(variant: str) -> torch.Tensor:
    clf = load_classifier(default_classifier_path(variant))
    x = torch.linspace(-1, 1, 64, dtype=torch.float32).reshape(2, 16, 2)
    return clf(golden_obs(), x, torch.tensor([0, 60]))


def test_shipped_policy_chunk_does_not_drift():
    got = policy_chunk()
    assert got.shape == (2, 16, 2)
    torch.testing.assert_close(got, torch.tensor(EXPECTED_POLICY), rtol=0, atol=1e-3)


@pytest.mark.parametrize("variant", ["ce", "softmax_ce"])
def test_shipped_classifier_logits_do_not_drift(variant):
    got = classifier_logits(variant)
    torch.testing.assert_close(got, torch.tensor(EXPECTED_LOGITS[variant]), rtol=0, atol=1e-3)


if __name__ == "__main__":
    torch.set_num_threads(1)
    np.set_printoptions(precision=5, suppress=True)
    print("EXPECTED_POLICY =", np.round(policy_chunk().double().numpy(), 5).tolist())
    print(
        "EXPECTED_LOGITS =",
        {
            v: np.round(classifier_logits(v).detach().double().numpy(), 5).tolist()
            for v in ("ce", "softmax_ce")
        },
    )
