"""Observation normalisation stored inside a model (buffers, so it is saved in the state dict).

Only observations are normalised. Actions are NOT: they are absolute targets already in the
env's fixed [-1, 1] range, so the policy, the classifier and the guided sampler all act on the
same action space and a guidance gradient needs no change of variables.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn


class MinMaxNormalizer(nn.Module):
    """Per-feature affine map of the fitted data range [min, max] onto [-1, 1].

    Features whose range is (nearly) zero are only shifted, not scaled. Before ``fit`` the
    map is the identity (min = -1, max = 1).
    """

    def __init__(self, dim: int, eps: float = 1e-4) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer("min", -torch.ones(dim))
        self.register_buffer("max", torch.ones(dim))

    @torch.no_grad()
    def fit(self, data: np.ndarray | Tensor) -> MinMaxNormalizer:
        """Fit on ``data`` of shape (N, ..., dim); returns self."""
        x = torch.as_tensor(np.asarray(data), dtype=torch.float32).reshape(-1, self.min.numel())
        self.min.copy_(x.amin(0))
        self.max.copy_(x.amax(0))
        return self

    def _scale_offset(self) -> tuple[Tensor, Tensor]:
        span = self.max - self.min
        ok = span > self.eps
        scale = torch.where(ok, 2.0 / span.clamp_min(self.eps), torch.ones_like(span))
        center = (self.max + self.min) / 2
        return scale, center

    def forward(self, x: Tensor) -> Tensor:
        """Normalise ``x`` (..., dim)."""
        scale, center = self._scale_offset()
        return (x - center) * scale

    def unnormalize(self, y: Tensor) -> Tensor:
        scale, center = self._scale_offset()
        return y / scale + center
