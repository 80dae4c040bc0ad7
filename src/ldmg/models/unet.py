"""Building blocks: the 1-D conditional UNet with FiLM (diffusion_policy's design) and a
small image encoder.

Shapes: B batch, T horizon (action steps), Da action dim, C channels.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn


class SinusoidalPosEmb(nn.Module):
    """Sinusoidal embedding of an integer diffusion step, (B,) -> (B, dim)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"embedding dim must be even, got {dim}")
        self.dim = dim

    def forward(self, k: Tensor) -> Tensor:
        half = self.dim // 2
        step = -math.log(10000.0) / (half - 1)
        freq = torch.exp(torch.arange(half, device=k.device, dtype=torch.float32) * step)
        arg = k.float()[:, None] * freq[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish, length preserving."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; the first one's output is FiLM-modulated (per-channel scale and bias
    predicted from the conditioning vector). 1x1 residual projection if channels change."""

    def __init__(
        self, c_in: int, c_out: int, cond_dim: int, kernel_size: int = 5, n_groups: int = 8
    ) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel_size, n_groups)
        self.block2 = Conv1dBlock(c_out, c_out, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        """x (B, c_in, T), cond (B, cond_dim) -> (B, c_out, T)."""
        h = self.block1(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = scale * h + bias
        h = self.block2(h)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """diffusion_policy's ``ConditionalUnet1D``: a 1-D UNet over the action horizon whose
    residual blocks are all FiLM-conditioned on [step embedding, global condition].

    ``forward(x (B, T, Da), k (B,), global_cond (B, G)) -> (B, T, Da)``. T must be divisible
    by 2 ** (len(down_dims) - 1).
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        down_dims: Sequence[int] = (64, 128, 256),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 128,
    ) -> None:
        super().__init__()
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        cond_dim = step_embed_dim + global_cond_dim
        dims = [input_dim, *down_dims]

        def block(c_in: int, c_out: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(c_in, c_out, cond_dim, kernel_size, n_groups)

        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(itertools.pairwise(dims)):
            last = i == len(down_dims) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        block(c_in, c_out),
                        block(c_out, c_out),
                        nn.Conv1d(c_out, c_out, 3, 2, 1) if not last else nn.Identity(),
                    ]
                )
            )
        self.mid = nn.ModuleList([block(dims[-1], dims[-1]), block(dims[-1], dims[-1])])
        self.up = nn.ModuleList()
        rev = list(itertools.pairwise(dims[1:]))[::-1]  # (c_in, c_out) of levels
        for c_in, c_out in rev:  # every up level upsamples (the first down skip is unused)
            self.up.append(
                nn.ModuleList(
                    [
                        block(2 * c_out, c_in),
                        block(c_in, c_in),
                        nn.ConvTranspose1d(c_in, c_in, 4, 2, 1),
                    ]
                )
            )
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], input_dim, 1),
        )

    def forward(self, x: Tensor, k: Tensor, global_cond: Tensor) -> Tensor:
        if k.ndim == 0:
            k = k.expand(x.shape[0])
        cond = torch.cat([self.step_encoder(k), global_cond], dim=-1)
        h = x.transpose(1, 2)  # (B, Da, T)
        skips = []
        for res1, res2, downsample in self.down:
            h = res2(res1(h, cond), cond)
            skips.append(h)
            h = downsample(h)
        for res in self.mid:
            h = res(h, cond)
        for res1, res2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = res2(res1(h, cond), cond)
            h = upsample(h)
        return self.final(h).transpose(1, 2)


class SpatialSoftmax(nn.Module):
    """Expected (x, y) image coordinates of each channel's softmax, (B, C, H, W) -> (B, 2C)."""

    def forward(self, f: Tensor) -> Tensor:
        b, c, h, w = f.shape
        attn = f.flatten(2).softmax(-1).view(b, c, h, w)
        ys = torch.linspace(-1, 1, h, device=f.device, dtype=f.dtype)
        xs = torch.linspace(-1, 1, w, device=f.device, dtype=f.dtype)
        ex = (attn.sum(2) * xs).sum(-1)
        ey = (attn.sum(3) * ys).sum(-1)
        return torch.cat([ex, ey], dim=-1)


class ImageEncoder(nn.Module):
    """A small conv net (three strided conv blocks, spatial-softmax keypoints, linear head);
    a much lighter stand-in for DynaGuide's ResNet-18-like encoder.

    ``forward(image (B, C, H, W) in [0, 1]) -> (B, feature_dim)``.
    """

    def __init__(self, channels: int = 3, feature_dim: int = 64, keypoints: int = 32) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(channels, 32, 5, 2, 2),
            nn.GroupNorm(8, 32),
            nn.Mish(),
            nn.Conv2d(32, 64, 3, 2, 1),
            nn.GroupNorm(8, 64),
            nn.Mish(),
            nn.Conv2d(64, 64, 3, 2, 1),
            nn.GroupNorm(8, 64),
            nn.Mish(),
            nn.Conv2d(64, keypoints, 1),
            SpatialSoftmax(),
            nn.Linear(2 * keypoints, feature_dim),
        )

    def forward(self, image: Tensor) -> Tensor:
        return self.net(image * 2.0 - 1.0)
