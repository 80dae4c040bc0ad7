"""``train_policy`` and ``train_classifier``: build the model, fit its observation
normaliser on the training windows, and run the shared loop (:mod:`ldmg.training.loop`)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from ldmg.benchmarks.cubetouch.data.store import load_split, permute_cube_slots
from ldmg.models.classifier import NoisyChunkClassifier
from ldmg.training.config import TrainClassifierConfig, TrainPolicyConfig
from ldmg.training.data import Split, obs_range
from ldmg.training.loop import Task, Trainer
from ldmg.training.metrics import metrics_by_noise
from ldmg.training.tasks import VAL_SEED, policy_task, torch_threads, val_batch


def _split(cfg: Any, model_cfg: Any, obs_horizon: int, split: Split | None) -> Split:
    """The given split, or ``cfg.data``'s with windows cut to ``model_cfg``'s chunk
    (``horizon`` steps from ``chunk_start``)."""
    if split is not None:
        return split
    return load_split(
        cfg.data,
        cfg.val_fraction,
        cfg.split_seed,
        obs_horizon,
        model_cfg.horizon,
        cfg.max_episodes,
        action_offset=model_cfg.chunk_start,
    )


def classifier_task(cfg: TrainClassifierConfig, split: Split) -> Task:
    torch.manual_seed(cfg.seed)
    model = NoisyChunkClassifier(cfg.classifier)
    model.obs_normalizer.fit(obs_range(split.train))
    val = val_batch(split, cfg.val_windows)

    def step_loss(m: nn.Module, batch: dict, gen: torch.Generator):
        loss, logits = m.compute_loss(batch, gen)
        return loss, {"acc": float((logits.argmax(-1) == batch["label"]).float().mean())}

    def evaluate(m: nn.Module) -> dict[str, float]:
        res = metrics_by_noise(m, val["obs"], val["action"], val["label"], cfg.eval_ks, VAL_SEED)
        row: dict[str, float] = {}
        for k, r in res.items():
            row.update({f"acc_k{k}": r["acc"], f"conf_k{k}": r["mean_conf"], f"ece_k{k}": r["ece"]})
        row["score"] = float(np.mean([r["acc"] for r in res.values()]))
        return row

    return Task(model, cfg.classifier, step_loss, evaluate, select="best")


def train_policy(cfg: TrainPolicyConfig, split: Split | None = None) -> dict[str, Any]:
    """Train the base policy; returns the run summary. ``split`` overrides ``cfg.data``."""
    with torch_threads(cfg.num_threads):
        split = _split(cfg, cfg.policy, cfg.policy.obs_horizon, split)
        augment = permute_cube_slots if cfg.permute_cubes else None
        task = policy_task(cfg, split, augment)
        return Trainer(cfg, task, split.train, split.info).run()


def train_classifier(cfg: TrainClassifierConfig, split: Split | None = None) -> dict[str, Any]:
    """Train a classifier; returns the run summary. ``split`` overrides ``cfg.data``."""
    with torch_threads(cfg.num_threads):
        split = _split(cfg, cfg.classifier, 2, split)
        return Trainer(cfg, classifier_task(cfg, split), split.train, split.info).run()
