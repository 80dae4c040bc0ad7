"""Scorers: turn a noisy action chunk into the quantities every guidance rule needs.

A scorer is called as ``scorer(x, k, cond) -> Scores`` with ``x`` the noisy chunk
(B, T, Da), ``k`` the noise level (B,) and ``cond`` whatever the policy is conditioned
on. All J + 1 gradients come from one forward pass of the model and one batched
backward (``torch.autograd.grad(..., is_grads_batched=True)``).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import torch
from torch import Tensor


@dataclass
class Scores:
    """Guidance inputs for a batch (D = T * Da, the flattened chunk).

    d_pos:     (B,)       d+, the attractive log-sum-exp score (eq. 3's potential)
    f:         (B, D)     grad of d+ with respect to the noisy chunk
    dist:      (B, J)     d_j, soft-min distance to each obstacle (eq. 4)
    dist_grad: (B, J, D)  grad of d_j
    posterior: (B, J)     p(obstacle j | o, x_k) where the scorer has one (a classifier's
                          softmax), else None; read by the rules that need it (dng)
    """

    d_pos: Tensor
    f: Tensor
    dist: Tensor
    dist_grad: Tensor
    posterior: Tensor | None = None


class Scorer(Protocol):
    """``scorer(x, k, cond) -> Scores`` for a noisy chunk x (B, T, Da) at levels k (B,).

    A scorer that reads the denoiser's prediction at x (e.g. to score the clean-chunk
    estimate x0_hat) may set ``takes_eps = True``: the sampler then calls it as
    ``scorer(x, k, cond, eps=eps)`` with the eps (B, T, Da) it has just computed at the same
    x, k and cond, which saves the scorer a denoiser call (see :func:`score`).
    """

    def __call__(self, x: Tensor, k: Tensor, cond: Any) -> Scores: ...


def score(scorer: Scorer, x: Tensor, k: Tensor, cond: Any, eps: Tensor | None = None) -> Scores:
    """``scorer(x, k, cond)``, handing over ``eps`` (the denoiser's output at x, k, cond,
    computed without grad) to a scorer that declares ``takes_eps``."""
    if eps is not None and getattr(scorer, "takes_eps", False):
        return scorer(x, k, cond, eps=eps)  # type: ignore[call-arg]
    return scorer(x, k, cond)


def batched_gradients(outputs: Tensor, x: Tensor) -> Tensor:
    """Per-sample gradients of each of C outputs with respect to ``x``, in one backward.

    outputs: (B, C), row b depending only on x[b]; x: (B, ...) with requires_grad.
    Returns (B, C, prod(x.shape[1:])).
    """
    b, c = outputs.shape
    eye = torch.eye(c, dtype=outputs.dtype, device=outputs.device)
    cotangents = eye[:, None, :].expand(c, b, c).contiguous()  # (C, B, C)
    try:
        (grads,) = torch.autograd.grad(
            outputs, x, grad_outputs=cotangents, is_grads_batched=True
        )  # (C, B, ...)
    except RuntimeError as err:  # an op without a vmap rule: fall back to C backwards
        warnings.warn(
            f"batched backward unavailable ({err}); using {c} sequential backwards",
            stacklevel=2,
        )
        grads = torch.stack(
            [
                torch.autograd.grad(outputs, x, grad_outputs=cotangents[i], retain_graph=True)[0]
                for i in range(c)
            ]
        )
    return grads.reshape(c, b, -1).transpose(0, 1)


def _split(values: Tensor, grads: Tensor) -> Scores:
    return Scores(d_pos=values[:, 0], f=grads[:, 0], dist=values[:, 1:], dist_grad=grads[:, 1:])


class ClassifierScorer:
    """The 2D benchmark's scorer: a noise-augmented classifier's log-probabilities.

    d+ = log p(target | o, x_k) and d_j = -log p(obstacle j | o, x_k); the posterior is
    the softmax's p(obstacle j | o, x_k), (B, J).

    classifier_fn: ``(x (B, T, Da), k (B,), cond) -> logits (B, C)``.
    """

    def __init__(
        self,
        classifier_fn: Callable[[Tensor, Tensor, Any], Tensor],
        target: int,
        obstacles: Sequence[int],
    ) -> None:
        obstacles = [int(o) for o in obstacles]
        if int(target) in obstacles:
            raise ValueError(f"target {target} must not also be an obstacle {obstacles}")
        if len(set(obstacles)) != len(obstacles):
            raise ValueError(f"obstacles must be distinct, got {obstacles}")
        self.classifier_fn = classifier_fn
        self.target = int(target)
        self.obstacles = obstacles

    def __call__(self, x: Tensor, k: Tensor, cond: Any) -> Scores:
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            logp = torch.log_softmax(self.classifier_fn(x, k, cond), dim=-1)
            idx = torch.tensor([self.target, *self.obstacles], device=logp.device)
            sign = torch.ones(len(idx), dtype=logp.dtype, device=logp.device)
            sign[1:] = -1.0
            values = logp[:, idx] * sign  # (B, 1 + J)
            grads = batched_gradients(values, x)
        s = _split(values.detach(), grads.detach())
        s.posterior = logp.detach()[:, idx[1:]].exp()
        return s


Metric = Literal["squared", "l2"]


class LatentDynamicsScorer:
    """DynaGuide's latent-dynamics scorer (eqs. 1, 3, 4).

    z_hat = dynamics(z_t, x, k) predicts the future latent of the chunk, with
    z_t = encoder(cond) (frozen; no gradient). ``z_hat`` may be (B, Z) for the end state
    or (B, F, Z) for F frames along the segment, in which case every soft-min also runs
    over the frames. With c(e, z) = ||e - z||^2 / sigma (``metric="squared"``, eq. 1) or
    ||e - z|| / sigma (``"l2"``, DynaGuide's released code with alpha = sigma):

        d+  = log sum_i exp(-c(e+_i, z_hat))                  (eq. 3's potential)
        d_j = -log sum_{k in avoid_j} exp(-c(e-_k, z_hat))   (eq. 4)

    positives: (P, Z) embeddings of outcomes to reach; obstacles: one (K_j, Z) tensor of
    embeddings per obstacle.
    """

    def __init__(
        self,
        dynamics: Callable[[Tensor, Tensor, Tensor], Tensor],
        positives: Tensor,
        obstacles: Sequence[Tensor],
        encoder: Callable[[Any], Tensor] | None = None,
        sigma: float = 1.0,
        metric: Metric = "squared",
    ) -> None:
        if not sigma > 0:
            raise ValueError(f"sigma must be > 0, got {sigma}")
        if metric not in ("squared", "l2"):
            raise ValueError(f"metric must be 'squared' or 'l2', got {metric!r}")
        if positives.ndim != 2 or positives.shape[0] == 0:
            raise ValueError(f"positives must be (P>0, Z), got {tuple(positives.shape)}")
        for j, o in enumerate(obstacles):
            if o.ndim != 2 or o.shape[0] == 0 or o.shape[1] != positives.shape[1]:
                raise ValueError(
                    f"obstacles[{j}] must be (K>0, Z={positives.shape[1]}), got {tuple(o.shape)}"
                )
        self.dynamics = dynamics
        self.encoder = encoder
        self.positives = positives.detach()
        self.obstacles = [o.detach() for o in obstacles]
        self.sigma = float(sigma)
        self.metric = metric

    def _neg_cost(self, z_hat: Tensor, emb: Tensor) -> Tensor:
        """-c(e, z_hat) for every embedding and frame, flattened: (B, N * F)."""
        if z_hat.ndim == 2:
            z_hat = z_hat[:, None]
        diff = z_hat[:, None, :, :] - emb.to(z_hat)[None, :, None, :]  # (B, N, F, Z)
        sq = diff.pow(2).sum(-1)
        cost = sq if self.metric == "squared" else (sq + 1e-12).sqrt()
        return (-cost / self.sigma).flatten(1)

    def distances(self, z_hat: Tensor) -> Tensor:
        """(B, 1 + J): d+ then each d_j, differentiable in ``z_hat``."""
        d_pos = torch.logsumexp(self._neg_cost(z_hat, self.positives), dim=1)
        d_obs = [-torch.logsumexp(self._neg_cost(z_hat, o), dim=1) for o in self.obstacles]
        return torch.stack([d_pos, *d_obs], dim=1)

    def __call__(self, x: Tensor, k: Tensor, cond: Any) -> Scores:
        with torch.no_grad():
            z_t = self.encoder(cond) if self.encoder is not None else cond
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            values = self.distances(self.dynamics(z_t, x, k))
            grads = batched_gradients(values, x)
        return _split(values.detach(), grads.detach())
