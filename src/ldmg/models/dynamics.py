"""The latent dynamics model h_theta: (phi(o_t), noisy action chunk, k) -> future latent
(benchmark-agnostic; the cubes' latent path and CALVIN's both train it).

As DynaGuide builds it: z_hat = h_theta(phi(o_t), a) predicts a future frame's latent (the
cubes: the segment's final frame, where the demonstration touched its cube; CALVIN: the
frame after the chunk's last action), and is trained with MSE
on latents cached once from the frozen encoder. Like the classifier, the chunk is
noise-augmented during training (k ~ Geometric(0.05) clipped to [0, K - 1] on half of each
batch, the DDPM forward process of the policy's schedule) and k is an input, so the model is
usable at every noise level the guided sampler visits.

**Path variant** (an ablation beyond the paper): with ``n_frames = F > 1`` the model
predicts F latents along the rest of the segment, at fractions 1/F, 2/F, ..., 1 of the
remaining steps (the last one is the touch frame), and the scorer soft-mins every distance
over those frames too, so that an obstacle passed on the way counts even when the endpoint
is elsewhere. ``n_frames = 1`` is the paper's endpoint model.

Shapes: B batch, Z latent, T horizon (16), Da action dim (2), F frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from ldmg.models.classifier import NoisyChunkClassifier, k_embedding, mlp_head
from ldmg.models.config import check_choice, check_int, check_noisy_chunk_head
from ldmg.schedule import NoiseScheduleConfig


@dataclass(frozen=True)
class DynamicsConfig:
    """Architecture and noise augmentation of :class:`LatentDynamics`.

    latent_dim: Z, the encoder's. n_frames: 1 (endpoint, the paper) or F > 1 (path).
    residual: predict z_hat = z_t + MLP(...) (the scene's cubes barely move, so most of
    the latent is already in z_t). use_k: the noise level is an input (as the classifier).
    noise_p / noised_fraction / schedule: the classifier's noise augmentation.
    """

    latent_dim: int = 32
    action_dim: int = 2
    horizon: int = 16
    n_frames: int = 1
    hidden_dim: int = 256
    n_layers: int = 3
    k_embed_dim: int = 32
    use_k: bool = True
    residual: bool = True
    noise_p: float = 0.05
    noised_fraction: float = 0.5
    schedule: NoiseScheduleConfig = field(default_factory=NoiseScheduleConfig)

    def __post_init__(self) -> None:
        check_int("latent_dim", self.latent_dim, 1, 4096)
        check_int("n_frames", self.n_frames, 1, 64)
        check_choice("residual", self.residual, (True, False))
        check_noisy_chunk_head(self)

    @property
    def variant(self) -> str:
        return "endpoint" if self.n_frames == 1 else "path"


class LatentDynamics(nn.Module):
    """An MLP on [z_t, flattened noisy chunk, embedding of k] -> F latents.

    ``forward(z_t (B, Z), x (B, T, Da), k (B,) or scalar) -> (B, Z)`` for the endpoint
    model, ``(B, F, Z)`` for the path model: the ``dynamics`` callable of
    :class:`ldmg.scorers.LatentDynamicsScorer`.
    """

    def __init__(self, config: DynamicsConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or DynamicsConfig()
        in_dim = config.latent_dim + config.horizon * config.action_dim
        if config.use_k:
            self.k_encoder = k_embedding(config.k_embed_dim)
            in_dim += config.k_embed_dim
        out_dim = config.n_frames * config.latent_dim
        self.mlp = mlp_head(in_dim, config.hidden_dim, config.n_layers, out_dim)
        self.noise_scheduler = config.schedule.ddpm()

    def frames(self, z_t: Tensor, x: Tensor, k: Tensor) -> Tensor:
        """(B, F, Z) predicted latents, for either variant."""
        b = z_t.shape[0]
        if x.shape[0] != b:
            raise ValueError(f"z_t has {b} rows but the chunk batch has {x.shape[0]}")
        feats = [z_t.float(), x.reshape(b, -1).float()]
        if self.config.use_k:
            k = torch.as_tensor(k, device=z_t.device)
            feats.append(self.k_encoder(k.expand(b) if k.ndim == 0 else k))
        out = self.mlp(torch.cat(feats, dim=-1)).view(b, self.config.n_frames, -1)
        return out + z_t.float()[:, None] if self.config.residual else out

    def forward(self, z_t: Tensor, x: Tensor, k: Tensor) -> Tensor:
        out = self.frames(z_t, x, k)
        return out[:, 0] if self.config.n_frames == 1 else out

    # The classifier's noise augmentation, called on this model (same config fields and a
    # ``noise_scheduler``), so that both models see exactly the same k distribution.
    def sample_noise_levels(
        self, b: int, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """k (B,) and the noised mask, see :meth:`NoisyChunkClassifier.sample_noise_levels`."""
        return NoisyChunkClassifier.sample_noise_levels(self, b, generator)  # type: ignore[arg-type]

    def noisy_chunk(
        self, action: Tensor, k: Tensor, noised: Tensor, generator: torch.Generator | None = None
    ) -> Tensor:
        return NoisyChunkClassifier.noisy_chunk(self, action, k, noised, generator)  # type: ignore[arg-type]

    def compute_loss(
        self, z_t: Tensor, action: Tensor, target: Tensor, generator: torch.Generator | None = None
    ) -> tuple[Tensor, dict[str, Any]]:
        """MSE of the predicted frames against ``target`` (B, F, Z) on noise-augmented chunks
        ``action`` (B, T, Da); returns (loss, logs)."""
        k, noised = self.sample_noise_levels(action.shape[0], generator)
        x = self.noisy_chunk(action.float(), k, noised, generator)
        pred = self.frames(z_t, x, k)
        loss = (pred - target).pow(2).sum(-1).mean()
        end = (pred[:, -1].detach() - target[:, -1]).pow(2).sum(-1).mean()
        return loss, {"mse_end": float(end)}
