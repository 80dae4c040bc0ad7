"""The CALVIN recipes: the base policy and the dynamics model h_theta on play data, through
the shared training loop (:mod:`ldmg.training`). The command is
:mod:`~ldmg.benchmarks.calvin.training.train`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from ldmg.benchmarks.calvin.data.windows import EE_UNIT, OBS_DIM, PHI_DIM, PHI_KEYS, load_split
from ldmg.models.config import from_dict
from ldmg.models.dynamics import DynamicsConfig, LatentDynamics
from ldmg.models.io import register_model_kind
from ldmg.models.policy import PolicyConfig
from ldmg.training.config import TrainCommon, TrainPolicyConfig
from ldmg.training.data import Split, fixed_indices, to_batch
from ldmg.training.loop import Task, Trainer
from ldmg.training.tasks import VAL_SEED, torch_threads, train_policy_on

__all__ = [
    "DYNAMICS_KIND",
    "EVAL_KS",
    "CalvinTrainDynamicsConfig",
    "CalvinTrainPolicyConfig",
    "default_dynamics_config",
    "default_policy_config",
    "dynamics_mse",
    "dynamics_task",
    "train_dynamics",
    "train_policy",
]

DYNAMICS_KIND = "latent_dynamics"  # the same kind (and classes) as the cubes' latent path
register_model_kind(DYNAMICS_KIND, DynamicsConfig, LatentDynamics)
EVAL_KS = (0, 10, 20, 30, 40, 50, 60, 70, 80, 90)


def default_policy_config() -> PolicyConfig:
    """The CALVIN base policy's architecture (small enough for ~30 min on one CPU core)."""
    return PolicyConfig(
        obs_dim=OBS_DIM,
        action_dim=7,
        obs_horizon=2,
        horizon=16,
        n_action_steps=8,
        down_dims=(32, 64, 128),
    )


def default_dynamics_config() -> DynamicsConfig:
    return DynamicsConfig(latent_dim=PHI_DIM, action_dim=7, horizon=16, hidden_dim=256)


@dataclass(frozen=True)
class CalvinTrainPolicyConfig(TrainPolicyConfig):
    """The CALVIN base policy's training run (``data``: a ``ldmg calvin collect`` store;
    ``val_fraction``: the held-out share of its episodes)."""

    data: str = "data/calvin_play.zarr"
    """the play data store (``ldmg calvin collect``)"""
    out: str = "runs/calvin/policy"
    """the run directory (checkpoints, metrics.jsonl); one holding a checkpoint is resumed"""
    policy: PolicyConfig = field(default_factory=default_policy_config)
    steps: int = 4000
    batch_size: int = 128
    warmup_steps: int = 200
    val_fraction: float = 0.05
    """held-out share of the episodes"""
    log_every: int = 50
    eval_every: int = 500
    checkpoint_every: int = 250
    val_windows: int = 2048


@dataclass(frozen=True)
class CalvinTrainDynamicsConfig(TrainCommon):
    """h_theta's training run on the scene-state phi (see the module doc)."""

    data: str = "data/calvin_play.zarr"
    """the play data store (``ldmg calvin collect``)"""
    out: str = "runs/calvin/dynamics"
    """the run directory (checkpoints, metrics.jsonl); one holding a checkpoint is resumed"""
    dynamics: DynamicsConfig = field(default_factory=default_dynamics_config)
    steps: int = 12_000
    batch_size: int = 256
    warmup_steps: int = 200
    val_fraction: float = 0.05
    use_ema: bool = False
    log_every: int = 100
    eval_every: int = 500
    checkpoint_every: int = 500
    val_windows: int = 4096
    eval_ks: tuple[int, ...] = EVAL_KS
    patience: int = 8

    def __post_init__(self) -> None:
        self._validate_common()
        if not isinstance(self.dynamics, DynamicsConfig):
            raise ValueError(f"dynamics must be a DynamicsConfig, got {self.dynamics!r}")
        if self.dynamics.latent_dim != PHI_DIM:
            raise ValueError(
                f"latent_dim must be {PHI_DIM} (phi's size), got {self.dynamics.latent_dim}"
            )
        self._validate_selection(self.dynamics.schedule.num_train_timesteps)

    @classmethod
    def from_dict(cls, data: dict) -> CalvinTrainDynamicsConfig:
        data = dict(data)
        data["dynamics"] = from_dict(DynamicsConfig, data.get("dynamics", {}))
        return from_dict(cls, data)


def _split(cfg: Any, obs_horizon: int, horizon: int, split: Split | None) -> Split:
    if split is not None:
        return split
    return load_split(
        cfg.data, cfg.val_fraction, cfg.split_seed, obs_horizon, horizon, cfg.max_episodes
    )


def train_policy(cfg: CalvinTrainPolicyConfig, split: Split | None = None) -> dict[str, Any]:
    """Train the base policy; returns the run summary (``split`` overrides ``cfg.data``)."""
    split = _split(cfg, cfg.policy.obs_horizon, cfg.policy.horizon, split)
    return train_policy_on(cfg, split)


@torch.no_grad()
def dynamics_mse(
    model: LatentDynamics, batch: dict[str, torch.Tensor], ks: tuple[int, ...], seed: int
) -> dict[int, float]:
    """Held-out MSE (summed over phi's dims) of the predicted phi per noise level k (one
    fixed noise draw per k; k = 0 is the clean chunk)."""
    out = {}
    for k in ks:
        gen = torch.Generator().manual_seed(seed + int(k))
        a = batch["action"]
        kk = torch.full((len(a),), int(k), dtype=torch.long)
        if k > 0:
            a = model.noise_scheduler.add_noise(a, torch.randn(a.shape, generator=gen), kk)
        pred = model(batch["phi_t"], a, kk)
        out[int(k)] = float((pred - batch["target"]).pow(2).sum(-1).mean())
    return out


def dynamics_task(cfg: Any, split: Split, extra: dict | None = None) -> Task:
    """h_theta's task on windows with ``phi_t`` / ``target`` (``cfg``: a dynamics training
    config; ``extra``: what the checkpoint records about phi, default the scene state)."""
    torch.manual_seed(cfg.seed)
    model = LatentDynamics(cfg.dynamics)
    val = to_batch(split.val.gather(fixed_indices(len(split.val), cfg.val_windows, VAL_SEED)))
    still = float((val["phi_t"] - val["target"]).pow(2).sum(-1).mean())

    def step_loss(m: nn.Module, batch: dict, gen: torch.Generator):
        return m.compute_loss(batch["phi_t"], batch["action"], batch["target"][:, None], gen)

    def evaluate(m: nn.Module) -> dict[str, float]:
        res = dynamics_mse(m, val, cfg.eval_ks, VAL_SEED)
        row = {f"mse_k{k}": v for k, v in res.items()}
        row["mse_still"] = still  # predicting "nothing changes" (phi_t), for scale
        row["score"] = -sum(res.values()) / len(res)
        return row

    if extra is None:
        extra = {"phi": {"keys": list(PHI_KEYS), "ee_unit_m": EE_UNIT, "kind": "scene_state"}}
    return Task(model, cfg.dynamics, step_loss, evaluate, select="best", extra=extra)


def train_dynamics(cfg: CalvinTrainDynamicsConfig, split: Split | None = None) -> dict[str, Any]:
    """Train h_theta; returns the run summary (``split`` overrides ``cfg.data``)."""
    with torch_threads(cfg.num_threads):
        split = _split(cfg, 2, cfg.dynamics.horizon, split)
        return Trainer(cfg, dynamics_task(cfg, split), split.train, split.info).run()
