"""Controlled corruption of a scorer's obstacle geometry, and the angle between two scorers.

:class:`PerturbedScorer` wraps any scorer and returns its :class:`~ldmg.scorers.Scores`
with each obstacle's unit normal n_j = dist_grad_j / |dist_grad_j| rotated by exactly
``angle_deg`` toward a uniformly random direction orthogonal to it (|dist_grad_j| kept) and
each d_j multiplied by exp(N(0, dist_log_sigma^2)); d+ and f are untouched. Applied to an
exact (oracle) scorer it asks how wrong a learned scorer's normals and distances may be
before a rule stops working; :func:`normal_angles` measures how wrong a learned one is.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from ldmg.scorers import Scorer, Scores, score


def _unit(v: Tensor) -> tuple[Tensor, Tensor]:
    """(v / |v|, |v|) along the last dim; zero vectors stay zero. Shapes (..., D), (..., 1)."""
    norm = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    safe = torch.where(norm > 0, norm, torch.ones_like(norm))
    return v / safe, norm


def rotate_normals(
    dist_grad: Tensor, angle_deg: float, generator: torch.Generator | None = None
) -> Tensor:
    """dist_grad (B, J, D) with every n_j rotated by ``angle_deg`` in the plane of n_j and a
    random unit u_j orthogonal to it (n_j' = cos(theta) n_j + sin(theta) u_j), norms kept.
    Computed in float64; zero rows stay zero. Needs D >= 2."""
    if dist_grad.shape[-1] < 2:
        raise ValueError(f"rotating a normal needs D >= 2, got D = {dist_grad.shape[-1]}")
    g = dist_grad.to(torch.float64)
    n, norm = _unit(g)
    w = torch.randn(g.shape, generator=generator, dtype=torch.float64)
    w = w.to(g.device)
    u, _ = _unit(w - (w * n).sum(-1, keepdim=True) * n)
    # One re-orthogonalisation pass keeps u . n at rounding level (exact angle).
    u, _ = _unit(u - (u * n).sum(-1, keepdim=True) * n)
    theta = math.radians(angle_deg)
    rotated = norm * (math.cos(theta) * n + math.sin(theta) * u)
    return rotated.to(dist_grad.dtype)


class PerturbedScorer:
    """``PerturbedScorer(base, angle_deg, dist_log_sigma, generator)(x, k, cond) -> Scores``.

    angle_deg: rotation of every obstacle normal, in [0, 180]. dist_log_sigma: sigma of the
    log-normal factor on every d_j, in [0, 10]. generator: the source of the random
    directions and factors (CPU generator; None: torch's global one). angle_deg = 0 keeps
    dist_grad exactly, dist_log_sigma = 0 keeps dist exactly.
    """

    def __init__(
        self,
        base: Scorer,
        angle_deg: float,
        dist_log_sigma: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> None:
        if not 0 <= angle_deg <= 180:
            raise ValueError(f"angle_deg must be in [0, 180], got {angle_deg}")
        if not 0 <= dist_log_sigma <= 10:
            raise ValueError(f"dist_log_sigma must be in [0, 10], got {dist_log_sigma}")
        self.base = base
        self.angle_deg = float(angle_deg)
        self.dist_log_sigma = float(dist_log_sigma)
        self.generator = generator

    @property
    def takes_eps(self) -> bool:
        """Whether the base scorer reads the sampler's eps (passed through)."""
        return bool(getattr(self.base, "takes_eps", False))

    def __call__(self, x: Tensor, k: Tensor, cond: Any, eps: Tensor | None = None) -> Scores:
        s = score(self.base, x, k, cond, eps)
        dist_grad = s.dist_grad
        if self.angle_deg > 0:
            dist_grad = rotate_normals(dist_grad, self.angle_deg, self.generator)
        dist = s.dist
        if self.dist_log_sigma > 0:
            z = torch.randn(dist.shape, generator=self.generator, dtype=torch.float64)
            dist = dist * torch.exp(self.dist_log_sigma * z).to(dist.device, dist.dtype)
        return Scores(d_pos=s.d_pos, f=s.f, dist=dist, dist_grad=dist_grad)


def normal_angles(a: Scores, b: Scores) -> Tensor:
    """Angle in degrees between a's and b's obstacle normals n_j, (B, J) float64.

    2 atan2(|u - v|, |u + v|) of the unit normals u, v (accurate at 0 and 180 degrees);
    NaN where either dist_grad_j is zero.
    """
    if a.dist_grad.shape != b.dist_grad.shape:
        raise ValueError(
            f"dist_grad shapes differ: {tuple(a.dist_grad.shape)} vs {tuple(b.dist_grad.shape)}"
        )
    u, nu = _unit(a.dist_grad.to(torch.float64))
    v, nv = _unit(b.dist_grad.to(torch.float64))
    diff = torch.linalg.vector_norm(u - v, dim=-1)
    total = torch.linalg.vector_norm(u + v, dim=-1)
    angle = torch.rad2deg(2.0 * torch.atan2(diff, total))
    ok = (nu[..., 0] > 0) & (nv[..., 0] > 0)
    return torch.where(ok, angle, torch.full_like(angle, float("nan")))
