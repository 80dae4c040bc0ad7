"""The noise schedule shared by training (DDPM) and guided sampling (DDIM).

One typed config builds both diffusers schedulers, so that a policy, a noise-augmented
classifier and the guided sampler always agree on ``alpha_bar_k``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from diffusers import DDIMScheduler, DDPMScheduler

_BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
_PREDICTION_TYPES = ("epsilon", "sample")


@dataclass(frozen=True)
class NoiseScheduleConfig:
    """Diffusion schedule. Defaults are DynaGuide's toy setup (and diffusion_policy's).

    num_train_timesteps: K, the number of training noise levels (k in 0..K-1).
    num_inference_steps: DDIM steps at sampling time (10 gives k = 90, 80, ..., 0).
    """

    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    set_alpha_to_one: bool = True
    prediction_type: str = "epsilon"

    def __post_init__(self) -> None:
        if not 1 <= self.num_train_timesteps <= 10_000:
            raise ValueError(
                f"num_train_timesteps must be in [1, 10000], got {self.num_train_timesteps}"
            )
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(
                "num_inference_steps must be in [1, num_train_timesteps="
                f"{self.num_train_timesteps}], got {self.num_inference_steps}"
            )
        if self.beta_schedule not in _BETA_SCHEDULES:
            raise ValueError(
                f"beta_schedule must be one of {_BETA_SCHEDULES}, got {self.beta_schedule!r}"
            )
        if self.prediction_type not in _PREDICTION_TYPES:
            raise ValueError(
                f"prediction_type must be one of {_PREDICTION_TYPES}, got {self.prediction_type!r}"
            )

    def to_dict(self) -> dict:
        return asdict(self)

    def ddpm(self) -> Any:  # a diffusers DDPMScheduler
        """The training scheduler (``add_noise`` with the same alpha_bar as sampling)."""
        return DDPMScheduler(
            num_train_timesteps=self.num_train_timesteps,
            beta_schedule=self.beta_schedule,
            clip_sample=self.clip_sample,
            prediction_type=self.prediction_type,
        )

    def ddim(self) -> Any:  # a diffusers DDIMScheduler
        """The sampling scheduler, with its inference timesteps already set."""
        sched: Any = DDIMScheduler(
            num_train_timesteps=self.num_train_timesteps,
            beta_schedule=self.beta_schedule,
            clip_sample=self.clip_sample,
            set_alpha_to_one=self.set_alpha_to_one,
            prediction_type=self.prediction_type,
        )
        sched.set_timesteps(self.num_inference_steps)
        return sched
