"""Checkpoints: safetensors + JSON round trips, the weights' sha256, kind checks."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from ldmg.models import (
    ClassifierConfig,
    DiffusionPolicy,
    NoisyChunkClassifier,
    PolicyConfig,
    default_classifier_path,
    default_policy_path,
    load_classifier,
    load_policy,
    save_checkpoint,
)
from ldmg.models.io import file_sha256


def test_policy_round_trip(tmp_path):
    torch.manual_seed(0)
    cfg = PolicyConfig(down_dims=(16, 32), n_groups=4, step_embed_dim=16, n_action_steps=8)
    policy = DiffusionPolicy(cfg)
    policy.obs_normalizer.fit(torch.rand(50, 10))
    save_checkpoint(tmp_path / "p", policy, cfg, {"note": "test"})
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == [
        "config.json",
        "model.safetensors",
    ]
    loaded = load_policy(tmp_path / "p")
    assert loaded.config == cfg and not loaded.training
    assert loaded.checkpoint["sha256"] == file_sha256(tmp_path / "p" / "model.safetensors")
    assert loaded.checkpoint["extra"] == {"note": "test"}
    for key, value in policy.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[key]), key
    obs = torch.rand(2, 2, 10)
    a = policy.eval().predict_action(obs, generator=torch.Generator().manual_seed(0))
    b = loaded.predict_action(obs, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a["action_pred"], b["action_pred"])


def test_classifier_round_trip_and_kind_check(tmp_path):
    torch.manual_seed(0)
    cfg = ClassifierConfig(hidden_dim=16, loss="softmax_ce")
    clf = NoisyChunkClassifier(cfg)
    save_checkpoint(tmp_path / "c", clf, cfg)
    loaded = load_classifier(tmp_path / "c")
    assert loaded.config == cfg
    assert all(not p.requires_grad for p in loaded.parameters())
    obs, x, k = torch.rand(3, 2, 10), torch.randn(3, 16, 2), torch.tensor([0, 5, 99])
    assert torch.equal(clf(obs, x, k), loaded(obs, x, k))
    with pytest.raises(ValueError, match="classifier"):
        load_policy(tmp_path / "c")
    meta = json.loads((tmp_path / "c" / "config.json").read_text())
    assert meta["kind"] == "classifier" and meta["config"]["loss"] == "softmax_ce"
    # plain safetensors: readable without ldmg, no pickle involved
    assert set(load_file(str(tmp_path / "c" / "model.safetensors"))) == set(clf.state_dict())


def test_missing_checkpoint_and_bad_variant(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_policy(tmp_path / "nothing")
    with pytest.raises(ValueError, match="variant"):
        default_classifier_path("mse")


def test_default_paths_point_into_the_package():
    assert default_policy_path().parts[-3:] == ("assets", "checkpoints", "policy")
    assert default_classifier_path().name == "classifier"
    assert default_classifier_path("softmax_ce").name == "classifier_softmax_ce"
