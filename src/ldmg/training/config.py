"""Typed training configs, validated at construction (a bad value raises ValueError naming
the field and the allowed range). Both are saved as JSON next to every checkpoint."""

from __future__ import annotations

from dataclasses import dataclass, field

from ldmg.models.classifier import ClassifierConfig
from ldmg.models.config import check_choice, check_float, check_int, from_dict, to_dict
from ldmg.models.policy import PolicyConfig


@dataclass(frozen=True)
class TrainCommon:
    """Fields shared by both loops.

    data: the CubeTouch zarr store. out: the run directory (checkpoints, metrics.jsonl).
    steps: optimiser steps; the LR schedule is linear warm-up then cosine decay to 0.
    val_fraction / split_seed: the held-out share of layouts (``split_by_layout``).
    max_episodes: use only the first N episodes (quick runs); None uses all.
    num_threads: torch CPU threads.
    protocol: the name of the protocol preset the config was built from (``--protocol``;
        None: none named). A record only: the protocol's choices are the model config's
        fields (see :mod:`ldmg.benchmarks.cubetouch.data.protocol`).
    """

    # The comments after the fields are ``ldmg cubes train``'s help text (tyro reads them).
    data: str = "data/cubes.zarr"
    """the CubeTouch zarr store"""
    out: str = "runs/run"
    """the run directory (checkpoints, metrics.jsonl); one holding a checkpoint is resumed"""
    steps: int = 20_000
    """optimiser steps (linear warm-up, then cosine decay to 0)"""
    batch_size: int = 256
    lr: float = 1e-3
    """peak learning rate (AdamW)"""
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    seed: int = 0
    val_fraction: float = 0.1
    """held-out share of the layouts"""
    split_seed: int = 0
    """seed of the layout split"""
    max_episodes: int | None = None
    """use only the first N episodes (None: all)"""
    log_every: int = 100
    eval_every: int = 1000
    checkpoint_every: int = 1000
    """a multiple of --log-every"""
    use_ema: bool = True
    """keep EMA weights (--no-ema: none)"""
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    num_threads: int = 1
    """torch CPU threads (also --threads)"""
    progress: bool = True
    """show a progress bar"""
    protocol: str | None = None
    """a protocol preset (ldmg or dynaguide): sets the model's protocol choices (chunk
    alignment; classifier: k input and loss) and is recorded; flags given override them"""

    def _validate_common(self) -> None:
        check_int("steps", self.steps, 1)
        check_int("batch_size", self.batch_size, 1, 1 << 16)
        check_float("lr", self.lr, 0.0, 1.0, lo_open=True)
        check_float("weight_decay", self.weight_decay, 0.0, 1.0)
        check_int("warmup_steps", self.warmup_steps, 0)
        check_int("seed", self.seed, 0)
        check_float("val_fraction", self.val_fraction, 0.0, 0.9, lo_open=True)
        check_int("split_seed", self.split_seed, 0)
        if self.max_episodes is not None:
            check_int("max_episodes", self.max_episodes, 2)
        check_int("log_every", self.log_every, 1)
        check_int("eval_every", self.eval_every, 1)
        check_int("checkpoint_every", self.checkpoint_every, 1)
        if self.checkpoint_every % self.log_every:
            raise ValueError(
                f"checkpoint_every must be a multiple of log_every={self.log_every} (so a "
                f"resumed run logs the same rows), got {self.checkpoint_every}"
            )
        check_choice("use_ema", self.use_ema, (True, False))
        check_float("ema_power", self.ema_power, 0.0, 10.0, lo_open=True)
        check_float("ema_max_decay", self.ema_max_decay, 0.0, 1.0)
        check_int("num_threads", self.num_threads, 1, 256)
        check_choice("progress", self.progress, (True, False))
        if self.protocol is not None and not (
            isinstance(self.protocol, str) and self.protocol.isidentifier()
        ):
            raise ValueError(f"protocol must be None or a preset's name, got {self.protocol!r}")

    def _validate_selection(self, num_train_timesteps: int) -> None:
        """The held-out selection fields of the noisy-chunk models (classifier, h_theta):
        ``val_windows``, ``eval_ks`` (noise levels in [0, K - 1]) and ``patience``."""
        check_int("val_windows", self.val_windows, 1)
        if not isinstance(self.eval_ks, tuple) or not self.eval_ks:
            raise ValueError(f"eval_ks must be a non-empty tuple of ints, got {self.eval_ks!r}")
        for i, k in enumerate(self.eval_ks):
            check_int(f"eval_ks[{i}]", k, 0, num_train_timesteps - 1)
        check_int("patience", self.patience, 1)

    def to_dict(self) -> dict:
        return to_dict(self)


@dataclass(frozen=True)
class TrainPolicyConfig(TrainCommon):
    """The base policy's training run. ``policy`` is the architecture."""

    out: str = "runs/policy"
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    val_windows: int = 4096
    permute_cubes: bool = False
    """CubeTouch state policies: permute the four cubes' slots of each training window's
    observation at random (the demos are colour-symmetric: one per cube and layout)"""

    def __post_init__(self) -> None:
        self._validate_common()
        if not isinstance(self.policy, PolicyConfig):
            raise ValueError(f"policy must be a PolicyConfig, got {self.policy!r}")
        check_int("val_windows", self.val_windows, 1)
        check_choice("permute_cubes", self.permute_cubes, (True, False))
        if self.permute_cubes and (self.policy.obs_type, self.policy.obs_dim) != ("state", 10):
            raise ValueError(
                "permute_cubes needs the CubeTouch state observation (obs_type 'state', "
                f"obs_dim 10), got {self.policy.obs_type!r} / {self.policy.obs_dim}"
            )

    @classmethod
    def from_dict(cls, data: dict) -> TrainPolicyConfig:
        data = dict(data)
        data["policy"] = from_dict(PolicyConfig, data.get("policy", {}))
        return from_dict(cls, data)


@dataclass(frozen=True)
class TrainClassifierConfig(TrainCommon):
    """The classifier's training run. The checkpoint kept is the one with the best held-out
    layout accuracy averaged over the sampler's noise levels ``eval_ks``; training stops
    early after ``patience`` evaluations without improvement."""

    out: str = "runs/classifier"
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    use_ema: bool = False
    val_windows: int = 20_000
    eval_ks: tuple[int, ...] = (0, 10, 20, 30, 40, 50, 60, 70, 80, 90)
    patience: int = 10

    def __post_init__(self) -> None:
        self._validate_common()
        if not isinstance(self.classifier, ClassifierConfig):
            raise ValueError(f"classifier must be a ClassifierConfig, got {self.classifier!r}")
        self._validate_selection(self.classifier.schedule.num_train_timesteps)

    @classmethod
    def from_dict(cls, data: dict) -> TrainClassifierConfig:
        data = dict(data)
        data["classifier"] = from_dict(ClassifierConfig, data.get("classifier", {}))
        return from_dict(cls, data)
