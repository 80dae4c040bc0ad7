"""The image autoencoder behind the latent-dynamics scorers' phi (benchmark-agnostic; the
cubes' latent path and CALVIN's image phi both use it).

:class:`ConvAutoencoder`: image (B, 3, S, S) in [0, 1] -> latent (B, Z) -> reconstruction
logits (B, 3, S, S), for any S = 4 x 2^n (16, 32, 64, 128). Its bottleneck is the latent,
trained self-supervised (pixel reconstruction, no labels). :func:`standardizer_stats` gives
the standardisation the latent paths apply after fitting, phi(o) = (raw(o) - mean) / scale
with ``scale`` the RMS norm of the centred raw latents (E ||phi||^2 = 1 on the training
frames), so that a temperature in phi's units means the same for every encoder.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["ConvAutoencoder", "add_coords", "check_image_size", "conv_block", "standardizer_stats"]


def check_image_size(name: str, size: int) -> None:
    """Raise ValueError naming ``name`` unless ``size`` is 4 x 2^n in [16, 128]."""
    ok = isinstance(size, int) and not isinstance(size, bool) and 16 <= size <= 128
    if not ok or size & (size - 1):
        raise ValueError(f"{name} must be a power of two in [16, 128], got {size!r}")


def add_coords(x: Tensor) -> Tensor:
    """Append two channels of pixel coordinates in [-1, 1] (CoordConv): positions become
    easy to read out through the fully connected bottleneck."""
    b, _, h, w = x.shape
    ys = torch.linspace(-1, 1, h, dtype=x.dtype, device=x.device)
    xs = torch.linspace(-1, 1, w, dtype=x.dtype, device=x.device)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.cat([x, gx.expand(b, 1, h, w), gy.expand(b, 1, h, w)], dim=1)


def conv_block(c_in: int, c_out: int, conv: type[nn.Module], **kw) -> nn.Sequential:
    """conv -> GroupNorm -> Mish."""
    return nn.Sequential(conv(c_in, c_out, **kw), nn.GroupNorm(min(8, c_out), c_out), nn.Mish())


class ConvAutoencoder(nn.Module):
    """image (B, 3, S, S) in [0, 1] -> latent (B, Z) -> reconstruction logits (B, 3, S, S).

    Strided 4x4 convolutions halve the resolution from S down to 4 x 4 (channels
    width, 2 width, then 4 width), then one linear layer to Z; the decoder mirrors it with
    transposed convolutions and a final 3 x 3 convolution to RGB.
    """

    def __init__(self, image_size: int, latent_dim: int, width: int) -> None:
        super().__init__()
        check_image_size("image_size", image_size)
        n_down = int(math.log2(image_size // 4))
        chans = [3 + 2] + [min(width * 2**i, 4 * width) for i in range(n_down)]
        down = {"kernel_size": 4, "stride": 2, "padding": 1}
        self.enc = nn.Sequential(
            *[conv_block(chans[i], chans[i + 1], nn.Conv2d, **down) for i in range(n_down)]
        )
        self.top = (chans[-1], 4, 4)
        flat = chans[-1] * 16
        self.to_latent = nn.Linear(flat, latent_dim)
        self.from_latent = nn.Sequential(nn.Linear(latent_dim, flat), nn.Mish())
        up = [max(c, width) for c in chans[1:]]  # decoder widths, top down: ..., width
        dec: list[nn.Module] = [
            conv_block(up[i], up[i - 1], nn.ConvTranspose2d, **down)
            for i in range(n_down - 1, 0, -1)
        ]
        dec.append(conv_block(up[0], width, nn.ConvTranspose2d, **down))
        dec.append(nn.Conv2d(width, 3, kernel_size=3, padding=1))
        self.dec = nn.Sequential(*dec)

    def encode(self, image: Tensor) -> Tensor:
        return self.to_latent(self.enc(add_coords(image * 2.0 - 1.0)).flatten(1))

    def decode(self, latent: Tensor) -> Tensor:
        return self.dec(self.from_latent(latent).view(-1, *self.top))

    def reconstruct(self, image: Tensor) -> Tensor:
        """The reconstruction (B, 3, S, S) in [0, 1] of ``image`` (B, 3, S, S) in [0, 1]."""
        return torch.sigmoid(self.decode(self.encode(image)))


class StandardizedLatent(nn.Module):
    """phi(x) = (raw(x) - latent_mean) / latent_scale, (B, Z): a subclass defines ``raw``;
    :meth:`fit_standardizer` sets the buffers from training latents (E ||phi||^2 = 1)."""

    def __init__(self, latent_dim: int) -> None:
        super().__init__()
        self.register_buffer("latent_mean", torch.zeros(latent_dim))
        self.register_buffer("latent_scale", torch.ones(()))

    @property
    def latent_dim(self) -> int:
        return int(self.latent_mean.shape[0])

    def raw(self, x: Tensor) -> Tensor:
        """The unstandardised latent (B, Z)."""
        raise NotImplementedError

    def forward(self, x: Tensor) -> Tensor:
        """phi(x) (B, Z), standardised."""
        return (self.raw(x) - self.latent_mean) / self.latent_scale

    @torch.no_grad()
    def fit_standardizer(self, raw_latents: Tensor) -> dict[str, float]:
        """Set mean and scale from raw latents (N, Z) of training frames; returns a summary."""
        mean, scale = standardizer_stats(raw_latents)
        self.latent_mean.copy_(mean)
        self.latent_scale.copy_(scale)
        return {"frames": len(raw_latents), "scale": float(scale)}


@torch.no_grad()
def standardizer_stats(raw_latents: Tensor) -> tuple[Tensor, Tensor]:
    """(mean (Z,), scale ()) of raw latents (N, Z): the per-dimension mean and the RMS norm
    of the centred latents (clamped at 1e-8), float32."""
    z = raw_latents.double()
    mean = z.mean(0)
    scale = (z - mean).pow(2).sum(-1).mean().sqrt().clamp_min(1e-8)
    return mean.float(), scale.float()
