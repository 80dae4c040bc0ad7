"""The policy's training task and the helpers every benchmark's training entry point uses
(benchmark-agnostic): a benchmark builds a :class:`~ldmg.training.data.Split` of its own
windows and calls :func:`train_policy_on`."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import torch
from torch import nn

from ldmg.models.policy import DiffusionPolicy
from ldmg.training.config import TrainPolicyConfig
from ldmg.training.data import Split, fixed_indices, obs_range, to_batch
from ldmg.training.loop import Task, Trainer

__all__ = ["VAL_SEED", "Augment", "policy_task", "torch_threads", "train_policy_on", "val_batch"]

# A training-batch transform: (batch, the loop's torch generator) -> batch.
Augment = Callable[[dict[str, torch.Tensor], torch.Generator], dict[str, torch.Tensor]]

# Seed of the fixed validation draws (independent of the training seed, so runs with
# different seeds are scored on the same windows and noise).
VAL_SEED = 1234


def val_batch(split: Split, count: int) -> dict[str, torch.Tensor]:
    """``count`` fixed validation windows of ``split`` as a tensor batch."""
    return to_batch(split.val.gather(fixed_indices(len(split.val), count, VAL_SEED)))


def policy_task(cfg: TrainPolicyConfig, split: Split, augment: Augment | None = None) -> Task:
    """The base policy's task: the denoising loss; the observation normaliser is fitted on
    the training windows; the kept model is the latest (EMA) one. ``augment(batch, gen)``,
    if given, transforms each training batch (not the validation one) with the loop's
    generator."""
    torch.manual_seed(cfg.seed)
    model = DiffusionPolicy(cfg.policy)
    model.obs_normalizer.fit(obs_range(split.train))
    val = val_batch(split, cfg.val_windows)

    def step_loss(m: nn.Module, batch: dict, gen: torch.Generator):
        if augment is not None:
            batch = augment(batch, gen)
        return m.compute_loss(batch, gen), {}

    @torch.no_grad()
    def evaluate(m: nn.Module) -> dict[str, float]:
        gen = torch.Generator().manual_seed(VAL_SEED)
        total, n = 0.0, len(val["action"])
        for s in range(0, n, 1024):
            part = {key: v[s : s + 1024] for key, v in val.items()}
            total += float(m.compute_loss(part, gen)) * len(part["action"])
        return {"val_loss": total / n, "score": -total / n}

    return Task(model, cfg.policy, step_loss, evaluate, select="last")


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch CPU threads (restored after)."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def train_policy_on(cfg: TrainPolicyConfig, split: Split) -> dict[str, Any]:
    """Train the base policy on ``split`` under ``cfg``; returns the run summary."""
    with torch_threads(cfg.num_threads):
        return Trainer(cfg, policy_task(cfg, split), split.train, split.info).run()
