"""phi = an image encoder on rendered static-camera frames (a small autoencoder trained here
instead of DynaGuide's DINOv2), and the scorer's ``encoder`` that renders the policy's latest
observation and encodes it (:class:`ImagePhi`). Training:
:mod:`~ldmg.benchmarks.calvin.training.image`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ldmg.models.config import check_int
from ldmg.models.encoder import ConvAutoencoder, StandardizedLatent, check_image_size
from ldmg.models.io import load_checkpoint, register_model_kind

__all__ = [
    "ENCODER_KIND",
    "CalvinImageEncoder",
    "ImageEncoderConfig",
    "ImagePhi",
    "encode_frames",
    "load_encoder",
    "renderer_for",
]

ENCODER_KIND = "calvin_image_encoder"


# --------------------------------------------------------------------------- the encoder


@dataclass(frozen=True)
class ImageEncoderConfig:
    """phi's architecture: image_size (the render size, a power of two in 16..128),
    latent_dim Z, width (channels of the first conv stage, doubling to at most 4 x width)."""

    image_size: int = 64
    latent_dim: int = 32
    width: int = 16

    def __post_init__(self) -> None:
        check_image_size("image_size", self.image_size)
        check_int("latent_dim", self.latent_dim, 1, 4096)
        check_int("width", self.width, 4, 512)


class CalvinImageEncoder(StandardizedLatent):
    """phi: frames (B, 3, S, S) uint8 (or float in [0, 255]) -> standardised latents (B, Z)."""

    def __init__(self, config: ImageEncoderConfig | None = None) -> None:
        config = config or ImageEncoderConfig()
        super().__init__(config.latent_dim)
        self.config = config
        self.autoencoder = ConvAutoencoder(config.image_size, config.latent_dim, config.width)

    def raw(self, images: Tensor) -> Tensor:
        return self.autoencoder.encode(images.float() / 255.0)

    def reconstruction_loss(self, images: Tensor) -> Tensor:
        """Plain pixel MSE (per pixel and channel) of the reconstruction, images in [0, 255]."""
        x = images.float() / 255.0
        return (self.autoencoder.reconstruct(x) - x).pow(2).mean()


register_model_kind(ENCODER_KIND, ImageEncoderConfig, CalvinImageEncoder)


def load_encoder(directory: str | Path) -> CalvinImageEncoder:
    """An eval-mode, frozen image phi; refuses one whose standardiser was never fitted."""
    model = load_checkpoint(directory, ENCODER_KIND)
    if not model.checkpoint["extra"].get("standardizer"):
        raise ValueError(f"{directory}: the encoder's standardiser was not fitted (use model/)")
    return model


@torch.no_grad()
def encode_frames(encoder: nn.Module, frames: np.ndarray, raw: bool = False, batch: int = 1024):
    """phi (or the raw latent) of uint8 frames (N, 3, S, S) -> (N, Z) float32 tensor."""
    out = []
    for s in range(0, len(frames), batch):
        x = torch.from_numpy(np.ascontiguousarray(frames[s : s + batch]))
        out.append(encoder.raw(x) if raw else encoder(x))
    return torch.cat(out) if out else torch.zeros(0, encoder.latent_dim)


# --------------------------------------------------------------------------- the scorer's phi

_RENDERERS: dict[tuple[int, str, str | None], Any] = {}


def renderer_for(size: int, source: str = "primitives", data_dir: str | None = None) -> Any:
    """This process's :class:`~ldmg.benchmarks.calvin.sim.render.StaticRenderer` for a size and
    source."""
    from ldmg.benchmarks.calvin.sim.render import StaticRenderer

    key = (int(size), source, data_dir)
    if key not in _RENDERERS:
        _RENDERERS[key] = StaticRenderer(size, source, data_dir)
    return _RENDERERS[key]


class ImagePhi:
    """The scorer's ``encoder`` for the image phi: z_t = phi(render(o_t)) of the policy's
    latest observation (``cond["obs"][:, -1]``, (B, 21)). The sampler passes the same
    ``cond`` to every denoiser call of one re-plan, so the frames are rendered once per
    re-plan (cached on that object). ``frames`` and ``render_s`` count the work."""

    def __init__(self, encoder: nn.Module, renderer: Any) -> None:
        if renderer.size != encoder.config.image_size:
            raise ValueError(
                f"renderer size {renderer.size} != the encoder's image_size "
                f"{encoder.config.image_size}"
            )
        self.encoder, self.renderer = encoder, renderer
        self._cond: Any = None
        self._z: Tensor | None = None
        self.frames = 0
        self.render_s = 0.0

    def __call__(self, cond: Any) -> Tensor:
        if cond is self._cond and self._z is not None:
            return self._z
        obs = cond["obs"] if isinstance(cond, dict) else cond
        last = torch.as_tensor(obs)[:, -1].detach().cpu().double().numpy()
        c0 = time.process_time()
        frames = self.renderer.render_obs(last)
        self.render_s += time.process_time() - c0
        self.frames += len(frames)
        with torch.no_grad():
            z = self.encoder(torch.from_numpy(frames)).to(torch.as_tensor(obs).device)
        self._cond, self._z = cond, z
        return z
