"""Typed training configs of the latent path (the shared loop's conventions: validated at
construction, saved as JSON in the run directory, a resumed run must match)."""

from __future__ import annotations

from dataclasses import dataclass, field

from ldmg.benchmarks.cubetouch.scorers.latent.encoder import EncoderConfig
from ldmg.models.config import check_int, from_dict
from ldmg.models.dynamics import DynamicsConfig
from ldmg.training.config import TrainCommon

EVAL_KS = (0, 10, 20, 30, 40, 50, 60, 70, 80, 90)


@dataclass(frozen=True)
class TrainEncoderConfig(TrainCommon):
    """phi's run. For ``encoder.phi == "image"``: ``frames`` random frames of the training
    layouts (and ``val_frames`` of the held-out ones) are rendered once and the autoencoder
    is trained on them; the kept model is the one with the lowest held-out reconstruction
    error, whose latent standardiser is then fitted on the training frames. For "state"
    nothing is trained: the standardiser is fitted and the model saved."""

    out: str = "runs/latent/encoder_image"
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    steps: int = 6000
    batch_size: int = 128
    warmup_steps: int = 200
    use_ema: bool = False
    log_every: int = 50
    eval_every: int = 500
    checkpoint_every: int = 500
    frames: int = 60_000
    val_frames: int = 4096
    patience: int = 20

    def __post_init__(self) -> None:
        self._validate_common()
        if not isinstance(self.encoder, EncoderConfig):
            raise ValueError(f"encoder must be an EncoderConfig, got {self.encoder!r}")
        check_int("frames", self.frames, 1)
        check_int("val_frames", self.val_frames, 1)
        check_int("patience", self.patience, 1)

    @classmethod
    def from_dict(cls, data: dict) -> TrainEncoderConfig:
        data = dict(data)
        data["encoder"] = from_dict(EncoderConfig, data.get("encoder", {}))
        return from_dict(cls, data)


@dataclass(frozen=True)
class TrainDynamicsConfig(TrainCommon):
    """h_theta's run on latents of the frozen ``encoder`` (a checkpoint directory).

    max_episodes: the episodes whose frames are encoded (every ``stride``-th step plus the
    touch frame); ``latent_cache``: where that cache is kept ("" = OUT/latents.safetensors;
    runs sharing an encoder can share one). The kept model is the one with the best
    held-out outcome accuracy (predicted final latent nearest to the own demo's touch frame
    among the four demos of its layout) averaged over the noise levels ``eval_ks``.
    """

    out: str = "runs/latent/dynamics_image_endpoint"
    encoder: str = "runs/latent/encoder_image/model"
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    steps: int = 20_000
    batch_size: int = 256
    use_ema: bool = False
    max_episodes: int | None = 12_000
    stride: int = 2
    latent_cache: str = ""
    val_windows: int = 20_000
    eval_ks: tuple[int, ...] = EVAL_KS
    patience: int = 10

    def __post_init__(self) -> None:
        self._validate_common()
        if not isinstance(self.dynamics, DynamicsConfig):
            raise ValueError(f"dynamics must be a DynamicsConfig, got {self.dynamics!r}")
        if not isinstance(self.encoder, str) or not self.encoder:
            raise ValueError(f"encoder must be a checkpoint directory, got {self.encoder!r}")
        check_int("stride", self.stride, 1, 64)
        self._validate_selection(self.dynamics.schedule.num_train_timesteps)

    @classmethod
    def from_dict(cls, data: dict) -> TrainDynamicsConfig:
        data = dict(data)
        data["dynamics"] = from_dict(DynamicsConfig, data.get("dynamics", {}))
        return from_dict(cls, data)
