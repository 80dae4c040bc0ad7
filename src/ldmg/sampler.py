"""The guided DDIM sampler (paper eq. 2) on diffusers' ``DDIMScheduler``.

For each DDIM timestep k (90, 80, ..., 0 with the defaults) and each of M repeats::

    eps     = model(x, k, cond)                               # no grad
    g       = rule(scorer(x, k, cond))                        # grad only through the scorer
    eps_hat = eps - s * sqrt(1 - alpha_bar_k) * g
    x       = DDIM_step(eps_hat, k, x)                        # eta = 0

``repeat_mode="same_k"`` is DynaGuide's loop: the M steps all use the same k, so the
sample is stepped M times per level (this shifts the distribution even with s = 0).
``"renoise"`` is universal guidance's recurrence: after each of the first M - 1 steps
the sample is noised back from level k - 10 to level k, and only the last step is kept.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import Tensor

from ldmg.guidance import RULES, apply_rule, negative_flow
from ldmg.schedule import NoiseScheduleConfig
from ldmg.scorers import Scorer

Denoiser = Callable[[Tensor, Tensor, Any], Tensor]


@dataclass(frozen=True)
class GuidanceConfig:
    """How the sampler composes and injects guidance.

    rule:        one of ``ldmg.guidance.RULES``; "none" runs the repeats with no scorer.
    scale:       s in eq. 2 (>= 0).
    repeats:     M, denoiser calls per DDIM timestep (DynaGuide: 4).
    repeat_mode: "same_k" (DynaGuide) or "renoise" (universal guidance).
    negatives:   "logsumexp" (eq. 1) or "mean" (DynaGuide's toy weights), for
                 additive and perp_neg.
    rho:         LDMG's Gamma exponent (eq. 5), > 0.
    """

    rule: str = "ldmg"
    scale: float = 1.0
    repeats: int = 4
    repeat_mode: str = "same_k"
    negatives: str = "logsumexp"
    rho: float = 0.5

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise ValueError(f"rule must be one of {RULES}, got {self.rule!r}")
        if not (self.scale >= 0 and self.scale < float("inf")):
            raise ValueError(f"scale must be finite and >= 0, got {self.scale}")
        if not 1 <= self.repeats <= 100:
            raise ValueError(f"repeats must be in [1, 100], got {self.repeats}")
        if self.repeat_mode not in ("same_k", "renoise"):
            raise ValueError(f"repeat_mode must be 'same_k' or 'renoise', got {self.repeat_mode!r}")
        if self.negatives not in ("logsumexp", "mean"):
            raise ValueError(f"negatives must be 'logsumexp' or 'mean', got {self.negatives!r}")
        if not (self.rho > 0 and self.rho < float("inf")):
            raise ValueError(f"rho must be finite and > 0, got {self.rho}")

    @property
    def guided(self) -> bool:
        return self.rule != "none" and self.scale > 0

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class StepDiagnostics:
    """What one denoiser call saw (all per sample, B = batch, J = obstacles).

    k, repeat: the timestep and the repeat index.
    f_norm, fneg_norm, g_norm: (B,) norms of f, f- and the applied g.
    cos_f_fneg: (B,) cosine between f and f- (-1: exact cancellation geometry).
    dist: (B, J) the d_j; cos_f_n: (B, J) cosine between f and each normal n_j.
    """

    k: int
    repeat: int
    f_norm: Tensor
    fneg_norm: Tensor
    g_norm: Tensor
    cos_f_fneg: Tensor
    dist: Tensor
    cos_f_n: Tensor
    d_pos: Tensor = field(default_factory=lambda: torch.empty(0))


def _cos(a: Tensor, b: Tensor) -> Tensor:
    eps = torch.finfo(a.dtype).tiny
    return (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1)).clamp_min(eps)


class GuidedDDIMSampler:
    """Samples action chunks from any epsilon-denoiser, optionally guided.

    model: ``model(x (B, T, Da), k (B,) long, cond) -> eps (B, T, Da)``.
    scorer: ``scorer(x, k, cond) -> ldmg.scorers.Scores`` (needed when guided).
    """

    def __init__(
        self,
        schedule: NoiseScheduleConfig | None = None,
        guidance: GuidanceConfig | None = None,
    ) -> None:
        self.schedule = schedule or NoiseScheduleConfig()
        self.guidance = guidance or GuidanceConfig(rule="none", repeats=1)
        self.scheduler = self.schedule.ddim()
        self.timesteps = [int(t) for t in self.scheduler.timesteps]

    def _alpha_bar(self, k: int) -> float:
        if k < 0:
            return float(self.scheduler.final_alpha_cumprod)
        return float(self.scheduler.alphas_cumprod[k])

    def _prev(self, k: int) -> int:
        return k - self.schedule.num_train_timesteps // self.schedule.num_inference_steps

    def sample(
        self,
        model: Denoiser,
        cond: Any,
        shape: tuple[int, ...],
        scorer: Scorer | None = None,
        generator: torch.Generator | None = None,
        return_diagnostics: bool = False,
        x_init: Tensor | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> Tensor | tuple[Tensor, list[StepDiagnostics]]:
        """Draw (B, T, Da) chunks. ``x_init`` replaces the initial Gaussian noise.

        Returns the clean chunks, plus a list of :class:`StepDiagnostics` (one per
        denoiser call) when ``return_diagnostics`` and the sampler is guided.
        """
        cfg = self.guidance
        if cfg.guided and scorer is None:
            raise ValueError(f"rule {cfg.rule!r} with scale {cfg.scale} needs a scorer")
        if x_init is not None:
            x = x_init.clone()
        else:
            x = torch.randn(shape, generator=generator, device=device, dtype=dtype)
        batch = x.shape[0]
        diags: list[StepDiagnostics] = []
        for k in self.timesteps:
            k_batch = torch.full((batch,), k, dtype=torch.long, device=x.device)
            sqrt_1m_ab = (1.0 - self._alpha_bar(k)) ** 0.5
            for r in range(cfg.repeats):
                with torch.no_grad():
                    eps = model(x, k_batch, cond)
                if cfg.guided:
                    assert scorer is not None
                    s = scorer(x, k_batch, cond)
                    g = apply_rule(cfg.rule, s.f, s.dist, s.dist_grad, cfg.negatives, cfg.rho)
                    eps = eps - cfg.scale * sqrt_1m_ab * g.reshape(eps.shape).to(eps.dtype)
                    if return_diagnostics:
                        diags.append(self._diagnose(k, r, s, g))
                with torch.no_grad():
                    x_prev = self.scheduler.step(eps, k, x, eta=0.0).prev_sample
                    if cfg.repeat_mode == "renoise" and r < cfg.repeats - 1:
                        x = self._renoise(x_prev, k, generator)
                    else:
                        x = x_prev
        if return_diagnostics:
            return x, diags
        return x

    def _renoise(self, x_prev: Tensor, k: int, generator: torch.Generator | None) -> Tensor:
        """Noise a sample at level prev(k) back to level k (forward q(x_k | x_prev))."""
        ratio = self._alpha_bar(k) / self._alpha_bar(self._prev(k))
        noise = torch.randn(
            x_prev.shape, generator=generator, device=x_prev.device, dtype=x_prev.dtype
        )
        return ratio**0.5 * x_prev + (1.0 - ratio) ** 0.5 * noise

    def _diagnose(self, k: int, r: int, s: Any, g: Tensor) -> StepDiagnostics:
        fneg = negative_flow(s.dist, s.dist_grad, self.guidance.negatives)
        return StepDiagnostics(
            k=k,
            repeat=r,
            f_norm=s.f.norm(dim=-1),
            fneg_norm=fneg.norm(dim=-1),
            g_norm=g.norm(dim=-1),
            cos_f_fneg=_cos(s.f, fneg),
            dist=s.dist,
            cos_f_n=_cos(s.f[:, None, :], s.dist_grad),
            d_pos=s.d_pos,
        )
