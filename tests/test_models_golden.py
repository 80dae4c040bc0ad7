"""Golden regression tests: the SHIPPED checkpoints' outputs for a fixed seed and input must
not drift. The expected numbers were generated once from the shipped checkpoints by running
this file (``python tests/test_models_golden.py``); regenerate them only when the shipped
weights are deliberately replaced, and say so in the commit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ldmg.cubes.env import state_obs
from ldmg.models import default_classifier_path, default_policy_path, load_classifier, load_policy

# Two observation histories (agent moving left, then a still agent), px -> state obs.
AGENT = [[(400.0, 300.0), (396.0, 300.0)], [(120.0, 420.0), (120.0, 420.0)]]
CUBES = [
    [(100.0, 100.0), (100.0, 400.0), (400.0, 100.0), (250.0, 250.0)],
    [(300.0, 80.0), (450.0, 450.0), (60.0, 200.0), (260.0, 330.0)],
]

EXPECTED_POLICY = [
    [
        [0.50799, 0.14532],
        [0.49463, 0.13779],
        [0.48262, 0.13306],
        [0.4635, 0.11313],
        [0.44779, 0.10651],
        [0.43088, 0.09957],
        [0.41418, 0.09458],
        [0.40393, 0.0828],
        [0.38488, 0.06975],
        [0.37669, 0.07015],
        [0.36528, 0.06032],
        [0.35485, 0.0655],
        [0.34668, 0.05636],
        [0.33669, 0.05512],
        [0.33387, 0.05704],
        [0.32362, 0.04568],
    ],
    [
        [-0.49502, 0.64881],
        [-0.47616, 0.65314],
        [-0.44954, 0.65451],
        [-0.43217, 0.65449],
        [-0.41121, 0.657],
        [-0.39293, 0.65291],
        [-0.37187, 0.66445],
        [-0.36013, 0.64596],
        [-0.33671, 0.65478],
        [-0.30901, 0.65146],
        [-0.29484, 0.6458],
        [-0.27248, 0.64664],
        [-0.25829, 0.65221],
        [-0.23427, 0.66087],
        [-0.22001, 0.63374],
        [-0.19236, 0.63572],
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
