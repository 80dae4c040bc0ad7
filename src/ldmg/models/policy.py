"""The base diffusion policy: a 1-D conditional UNet with FiLM over a 16-step action chunk,
conditioned on the last 2 observations (diffusion_policy's design, DynaGuide's horizons).

Shapes: B batch, To obs horizon (2), Do obs dim (10 for state), T action horizon (16),
Ta executed actions (``n_action_steps``), Da action dim (2).

Normalisation lives in the policy: the observation min-max normaliser (fitted on the
training data, stored as buffers). The action normaliser is the identity, on purpose:
actions are absolute targets in the env's fixed [-1, 1] range, so the noisy chunk the
sampler denoises, the chunk the classifier scores and the action the env executes are one
and the same space.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ldmg.models.config import check_choice, check_int
from ldmg.models.normalizer import MinMaxNormalizer
from ldmg.models.unet import ConditionalUnet1D, ImageEncoder
from ldmg.schedule import NoiseScheduleConfig

Obs = Tensor | dict[str, Tensor]
OBJECTIVES = ("ddpm", "flow")


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture and horizons of :class:`DiffusionPolicy`; validated at construction.

    obs_type: "state" (obs is a (B, To, obs_dim) tensor) or "image" (obs is a dict with
        "image" (B, To, C, H, W) in [0, 1] and "agent_pos" (B, To, obs_dim)).
    obs_dim: low-dim observation size (10 for CubeTouch state: agent xy + 4 cube xy;
        2 for the image path's agent position).
    horizon: the predicted chunk length T.
    chunk_start: where the chunk starts relative to the latest observed step t: it covers
        steps t + chunk_start ... t + chunk_start + T - 1 (training windows are cut so;
        0 here, -1 in DynaGuide's robomimic-style alignment, chunk t-1 ... t+14).
    n_action_steps: how many of the T actions are executed before re-planning.
    action_start: the first executed entry: ``predict_action`` returns entries
        [action_start : action_start + n_action_steps] (0 here, 1 in DynaGuide).
    down_dims: UNet channel widths per level; horizon must divide by 2 ** (levels - 1).
    objective: "ddpm" (the UNet predicts the noise of a DDPM-noised chunk, sampled by
        :class:`ldmg.sampler.GuidedDDIMSampler`) or "flow" (flow matching on the linear path
        x_t = t x1 + (1 - t) x0 with the data at t = 1, x0 ~ N(0, I): the UNet predicts the
        velocity x1 - x0 at the model time t, embedded as t * num_train_timesteps; sampled by
        :class:`ldmg.flow.GuidedFlowSampler` with ``schedule.num_inference_steps`` steps).
    """

    obs_type: str = "state"
    obs_dim: int = 10
    action_dim: int = 2
    obs_horizon: int = 2
    horizon: int = 16
    n_action_steps: int = 14
    chunk_start: int = 0
    action_start: int = 0
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 64
    image_channels: int = 3
    image_feature_dim: int = 64
    schedule: NoiseScheduleConfig = field(default_factory=NoiseScheduleConfig)
    objective: str = "ddpm"

    def __post_init__(self) -> None:
        check_choice("obs_type", self.obs_type, ("state", "image"))
        check_choice("objective", self.objective, OBJECTIVES)
        check_int("obs_dim", self.obs_dim, 1, 4096)
        check_int("action_dim", self.action_dim, 1, 64)
        check_int("obs_horizon", self.obs_horizon, 1, 16)
        check_int("horizon", self.horizon, 1, 1024)
        check_int("n_action_steps", self.n_action_steps, 1, self.horizon)
        check_int("chunk_start", self.chunk_start, -(self.horizon - 1), 0)
        check_int("action_start", self.action_start, 0, self.horizon - self.n_action_steps)
        check_int("n_groups", self.n_groups, 1, 64)  # before the widths are divided by it
        if not isinstance(self.down_dims, tuple) or not 1 <= len(self.down_dims) <= 5:
            raise ValueError(f"down_dims must be a tuple of 1 to 5 widths, got {self.down_dims!r}")
        for i, d in enumerate(self.down_dims):
            check_int(f"down_dims[{i}]", d, 8, 4096)
            if d % self.n_groups:
                raise ValueError(
                    f"down_dims[{i}] must be a multiple of n_groups={self.n_groups}, got {d}"
                )
        if self.horizon % 2 ** (len(self.down_dims) - 1):
            raise ValueError(
                f"horizon must be divisible by 2 ** (len(down_dims) - 1) = "
                f"{2 ** (len(self.down_dims) - 1)}, got {self.horizon}"
            )
        check_int("kernel_size", self.kernel_size, 1, 15)
        if self.kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd, got {self.kernel_size}")
        check_int("n_groups", self.n_groups, 1, 64)
        check_int("step_embed_dim", self.step_embed_dim, 4, 4096)
        if self.step_embed_dim % 2:
            raise ValueError(f"step_embed_dim must be even, got {self.step_embed_dim}")
        check_int("image_channels", self.image_channels, 1, 16)
        check_int("image_feature_dim", self.image_feature_dim, 1, 4096)
        if not isinstance(self.schedule, NoiseScheduleConfig):
            raise ValueError(f"schedule must be a NoiseScheduleConfig, got {self.schedule!r}")


class DiffusionPolicy(nn.Module):
    """Diffusion policy over action chunks: epsilon-predicting (``objective="ddpm"``) or a
    flow-matching velocity model (``objective="flow"``).

    Use :meth:`compute_loss` to train, :meth:`predict_action` to act, :meth:`denoise` as
    the ``model`` callable of :class:`ldmg.sampler.GuidedDDIMSampler` and :meth:`velocity`
    as the one of :class:`ldmg.flow.GuidedFlowSampler`.
    """

    def __init__(self, config: PolicyConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or PolicyConfig()
        self.obs_normalizer = MinMaxNormalizer(config.obs_dim)
        per_step = config.obs_dim
        if config.obs_type == "image":
            self.image_encoder = ImageEncoder(config.image_channels, config.image_feature_dim)
            per_step += config.image_feature_dim
        self.unet = ConditionalUnet1D(
            input_dim=config.action_dim,
            global_cond_dim=per_step * config.obs_horizon,
            down_dims=config.down_dims,
            kernel_size=config.kernel_size,
            n_groups=config.n_groups,
            step_embed_dim=config.step_embed_dim,
        )
        self.noise_scheduler = config.schedule.ddpm()

    # -- conditioning -------------------------------------------------------------------
    def _lowdim(self, obs: Obs) -> Tensor:
        return obs["agent_pos"] if isinstance(obs, dict) else obs

    def encode_obs(self, obs: Obs) -> Tensor:
        """The FiLM global condition, (B, To * per_step_features): the normalised low-dim
        observation (and, for images, the encoded frames) of the last To steps, flattened."""
        lowdim = self._lowdim(obs)
        to = self.config.obs_horizon
        if lowdim.ndim != 3 or lowdim.shape[1] < to or lowdim.shape[2] != self.config.obs_dim:
            raise ValueError(
                f"obs must be (B, To>={to}, {self.config.obs_dim}), got {tuple(lowdim.shape)}"
            )
        feats = [self.obs_normalizer(lowdim[:, -to:].float())]
        if self.config.obs_type == "image":
            if not isinstance(obs, dict) or "image" not in obs:
                raise ValueError("obs_type 'image' needs obs = {'image': ..., 'agent_pos': ...}")
            img = obs["image"][:, -to:]
            img = img.float() / 255.0 if img.dtype == torch.uint8 else img.float()
            b = img.shape[0]
            feats.append(self.image_encoder(img.flatten(0, 1)).view(b, to, -1))
        return torch.cat(feats, dim=-1).flatten(1)

    def make_cond(self, obs: Obs) -> dict[str, Any]:
        """The sampler's opaque ``cond``: the encoded observation, computed once per call,
        plus the raw observation under "obs" (what a classifier scorer reads)."""
        return {"obs": obs, "global_cond": self.encode_obs(obs)}

    # -- the network ----------------------------------------------------------------------
    def denoise(self, x: Tensor, k: Tensor, cond: dict[str, Any]) -> Tensor:
        """eps prediction: x (B, T, Da) noisy chunk, k (B,) long steps -> (B, T, Da)."""
        if k.ndim == 0:
            k = k.expand(x.shape[0])
        return self.unet(x, k.to(x.device), cond["global_cond"])

    def velocity(self, x: Tensor, t: Tensor, cond: dict[str, Any]) -> Tensor:
        """Flow velocity (``objective="flow"``): x (B, T, Da) on the linear path at model time
        t (B,) or () in [0, 1], data at t = 1 -> dx/dt (B, T, Da)."""
        if t.ndim == 0:
            t = t.expand(x.shape[0])
        k = t.to(device=x.device, dtype=torch.float32) * self.config.schedule.num_train_timesteps
        return self.unet(x, k, cond["global_cond"])

    def compute_loss(
        self, batch: dict[str, Any], generator: torch.Generator | None = None
    ) -> Tensor:
        """Training loss on a batch with "obs" (see :class:`PolicyConfig`) and "action"
        (B, T, Da) in [-1, 1]. "ddpm": MSE of the predicted noise (or sample) at k ~
        U{0..K-1}; "flow": MSE of the predicted velocity x1 - x0 at t ~ U[0, 1)."""
        action = batch["action"].float()
        b = action.shape[0]
        dev = action.device
        cond = self.encode_obs(batch["obs"])
        if self.config.objective == "flow":
            t = torch.rand((b,), generator=generator, device=dev)
            noise = torch.randn(action.shape, generator=generator, device=dev)
            tt = t[:, None, None]
            pred = self.velocity(tt * action + (1.0 - tt) * noise, t, {"global_cond": cond})
            return F.mse_loss(pred, action - noise)
        k = torch.randint(
            0, self.config.schedule.num_train_timesteps, (b,), generator=generator, device=dev
        )
        noise = torch.randn(action.shape, generator=generator, device=dev)
        noisy = self.noise_scheduler.add_noise(action, noise, k)
        pred = self.unet(noisy, k, cond)
        target = noise if self.config.schedule.prediction_type == "epsilon" else action
        return F.mse_loss(pred, target)

    # -- acting ---------------------------------------------------------------------------
    def default_sampler(self, guidance: Any = None, score_on: str | None = None) -> Any:
        """The sampler of this policy's objective on its schedule, with ``guidance`` (a
        :class:`ldmg.sampler.GuidanceConfig`; None: unguided); ``score_on`` sets a flow
        sampler's :attr:`ldmg.flow.FlowConfig.score_on` (None: its default)."""
        if self.config.objective == "flow":
            from ldmg.flow import FlowConfig, GuidedFlowSampler

            steps = self.config.schedule.num_inference_steps
            flow = FlowConfig(num_steps=steps, **({"score_on": score_on} if score_on else {}))
            return GuidedFlowSampler(flow, guidance, schedule=self.config.schedule)
        from ldmg.sampler import GuidedDDIMSampler

        return GuidedDDIMSampler(self.config.schedule, guidance)

    @torch.no_grad()
    def predict_action(
        self,
        obs: Obs,
        sampler: Any = None,
        scorer: Any = None,
        generator: torch.Generator | None = None,
        return_diagnostics: bool = False,
    ) -> dict[str, Any]:
        """Sample an action chunk for ``obs`` (B, To, Do) (or the image dict).

        ``sampler`` defaults to an unguided :class:`ldmg.sampler.GuidedDDIMSampler` on the
        policy's schedule (a :class:`ldmg.flow.GuidedFlowSampler` with as many Euler steps for
        a flow policy); ``scorer`` (e.g. a ClassifierScorer) is handed to the sampler,
        which enables grad where it needs it. Returns ``action`` (B, Ta, Da), the executed
        part (entries ``action_start ... action_start + Ta - 1``), and ``action_pred``
        (B, T, Da), the whole chunk, and ``denoiser_calls``, the sampler's count (plus
        ``diagnostics``).
        """
        if sampler is None:
            sampler = self.default_sampler()
        cond = self.make_cond(obs)
        b = cond["global_cond"].shape[0]
        shape = (b, self.config.horizon, self.config.action_dim)
        out = sampler.sample(
            self.velocity if self.config.objective == "flow" else self.denoise,
            cond,
            shape,
            scorer=scorer,
            generator=generator,
            return_diagnostics=return_diagnostics,
        )
        pred = out.actions
        a0 = self.config.action_start
        result: dict[str, Any] = {
            "action": pred[:, a0 : a0 + self.config.n_action_steps],
            "action_pred": pred,
            "denoiser_calls": out.denoiser_calls,
        }
        if return_diagnostics:
            result["diagnostics"] = out.diagnostics
        return result
