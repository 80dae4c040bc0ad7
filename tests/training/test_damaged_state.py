"""A damaged training state is a one-line error naming the file, not a safetensors crash."""

from __future__ import annotations

import pytest

from ldmg.benchmarks.cubetouch.training.recipes import train_policy
from ldmg.models import PolicyConfig
from ldmg.training.config import TrainPolicyConfig
from ldmg.training.synthetic import synthetic_split


def test_a_truncated_train_state_is_named_on_resume(tmp_path):
    cfg = TrainPolicyConfig(
        out=str(tmp_path / "p"),
        policy=PolicyConfig(down_dims=(16, 32), n_groups=4, step_embed_dim=16),
        steps=10,
        batch_size=16,
        eval_every=10,
        checkpoint_every=5,
        val_windows=32,
        warmup_steps=2,
        log_every=5,
        progress=False,
    )
    train_policy(cfg, synthetic_split())
    state = tmp_path / "p" / "state" / "train_state.safetensors"
    state.write_bytes(state.read_bytes()[: state.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"cannot resume: .*train_state\.safetensors.* damaged"):
        train_policy(cfg, synthetic_split())
