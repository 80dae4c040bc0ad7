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

Two sampling strategies besides the rules (``GuidanceConfig.strategy``), the baselines:

- ``"best_of_n"`` (DynaGuide's sampling baseline): N unguided draws per observation with
  the configured schedule and repeats, one after the other from the same generator; each
  clean chunk is scored by the scorer at k = 0 with the objective d = d+ - d- of eq. 1
  (:func:`ldmg.guidance.objective`, ``negatives`` as configured) and the best is kept per
  row. N x (DDIM steps x M) denoiser calls and N scorer calls per plan.
- ``"itps"`` (ITPS's stochastic sampling, Wang et al. 2024): at every guided level k,
  before the level's M ordinary (unguided) steps, ``mcmc_steps`` MCMC steps at level k::

      eps_hat = eps(x, k) - s * sqrt(1 - alpha_bar_k) * g     # g: the rule (additive: grad d)
      x0_hat  = DDIM's clean-sample prediction from eps_hat    # clipped as the scheduler does
      x       = sqrt(alpha_bar_k) * x0_hat + sqrt(1 - alpha_bar_k) * z,   z ~ N(0, I)

  (ITPS's code: 4 calls per level, the last one the guided transition, with eps + 60 grad
  of its cost; here the transitions stay the unguided policy's, so 0 steps is exactly
  ``none``, and s keeps eq. 2's meaning). Denoiser calls per plan: DDIM steps x M + guided
  levels x ``mcmc_steps``, as many scorer calls as MCMC steps.

``SamplerOutput.denoiser_calls`` and ``scorer_calls`` count the (batched) calls of a plan.

Guidance can be limited to a window of the denoising steps (``start``/``stop`` as
fractions, as diffusers' guiders do) and its per-sample norm clipped (``max_grad_norm``).
``sample`` returns a :class:`SamplerOutput` and calls an optional ``callback`` after every
denoiser call with a :class:`StepState` (diagnostics, figures, custom edits of x).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import Tensor

from ldmg.guidance import (
    GuidanceRule,
    check_negatives,
    check_rho,
    cosine,
    negative_flow,
    objective,
    rule_class,
    rule_names,
)
from ldmg.schedule import NoiseScheduleConfig
from ldmg.scorers import Scorer, Scores, score

Denoiser = Callable[[Tensor, Tensor, Any], Tensor]
STRATEGIES = ("rule", "best_of_n", "itps")


@dataclass(frozen=True)
class GuidanceConfig:
    """How the sampler composes and injects guidance.

    rule:        a registered rule (``ldmg.guidance.rule_names(with_posterior=True)``) or
                 "none", which runs the repeats with no scorer. With strategy "itps" the
                 rule gives the MCMC steps' g; "best_of_n" does not use it.
    scale:       s in eq. 2 (>= 0).
    repeats:     M, denoiser calls per DDIM timestep (DynaGuide: 4).
    repeat_mode: "same_k" (DynaGuide) or "renoise" (universal guidance).
    negatives:   "logsumexp" (eq. 1) or "mean" (DynaGuide's toy weights), for
                 additive and perp_neg.
    rho:         LDMG's Gamma exponent (eq. 5), > 0.
    start, stop: the guidance window, fractions of the DDIM steps: step i of N is guided
                 iff int(start N) <= i < int(stop N) (diffusers' guiders' convention).
    max_grad_norm: if set (> 0), each sample's g is scaled down to at most this norm.
    strategy:    "rule" (the rule guides the DDIM steps), "best_of_n" or "itps" (see the
                 module docstring).
    n_samples:   N of "best_of_n", in [1, 100].
    mcmc_steps:  "itps" MCMC steps per guided level, in [0, 100].
    """

    rule: str = "ldmg"
    scale: float = 1.0
    repeats: int = 4
    repeat_mode: str = "same_k"
    negatives: str = "logsumexp"
    rho: float = 0.5
    start: float = 0.0
    stop: float = 1.0
    max_grad_norm: float | None = None
    strategy: str = "rule"
    n_samples: int = 10
    mcmc_steps: int = 3

    def __post_init__(self) -> None:
        rules = rule_names(with_none=True, with_posterior=True)
        if self.rule not in rules:
            raise ValueError(f"rule must be one of {rules}, got {self.rule!r}")
        if not (self.scale >= 0 and self.scale < float("inf")):
            raise ValueError(f"scale must be finite and >= 0, got {self.scale}")
        if not 1 <= self.repeats <= 100:
            raise ValueError(f"repeats must be in [1, 100], got {self.repeats}")
        if self.repeat_mode not in ("same_k", "renoise"):
            raise ValueError(f"repeat_mode must be 'same_k' or 'renoise', got {self.repeat_mode!r}")
        check_negatives(self.negatives)
        check_rho(self.rho)
        if not 0.0 <= self.start < self.stop <= 1.0:
            raise ValueError(
                f"start, stop must satisfy 0 <= start < stop <= 1, got {self.start}, {self.stop}"
            )
        if self.max_grad_norm is not None and not (0 < self.max_grad_norm < float("inf")):
            raise ValueError(
                f"max_grad_norm must be None or finite and > 0, got {self.max_grad_norm}"
            )
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {self.strategy!r}")
        if not 1 <= self.n_samples <= 100:
            raise ValueError(f"n_samples must be in [1, 100], got {self.n_samples}")
        if not 0 <= self.mcmc_steps <= 100:
            raise ValueError(f"mcmc_steps must be in [0, 100], got {self.mcmc_steps}")
        self.rule_object()  # the rule takes the flat options it reads

    def rule_object(self) -> GuidanceRule | None:
        """``rule`` as a rule object with the flat options it takes (``negatives`` for
        additive and perp_neg, ``rho`` for the LDMG rules; the others it does not read),
        e.g. ``Additive(negatives="mean")``; None for "none"."""
        if self.rule == "none":
            return None
        return rule_class(self.rule).from_flat(self.negatives, self.rho)

    @property
    def guided(self) -> bool:
        """Whether sampling needs a scorer (best_of_n always: it scores its draws)."""
        if self.strategy == "best_of_n":
            return True
        return self.rule != "none" and self.scale > 0

    def to_dict(self) -> dict:
        return asdict(self)


def in_guidance_window(cfg: GuidanceConfig, step: int, n_steps: int) -> bool:
    """Whether step index ``step`` (0 = the noisiest) of ``n_steps`` denoising steps is
    guided: ``cfg.guided`` and int(start N) <= step < int(stop N)."""
    return cfg.guided and int(cfg.start * n_steps) <= step < int(cfg.stop * n_steps)


def guidance_direction(cfg: GuidanceConfig, s: Scores) -> Tensor:
    """``cfg.rule``'s g from a scorer's output (through :meth:`GuidanceConfig.rule_object`),
    each row clipped to ``cfg.max_grad_norm`` when set, (B, D)."""
    rule = cfg.rule_object()
    if rule is None:
        raise ValueError("rule 'none' gives no guidance direction")
    g = rule(s.f, s.dist, s.dist_grad, s.posterior)
    if cfg.max_grad_norm is not None:
        norm = g.norm(dim=-1, keepdim=True)
        g = g * (cfg.max_grad_norm / norm.clamp_min(cfg.max_grad_norm))
    return g


def guided_eps(eps: Tensor, g: Tensor, scale: float, alpha_bar: float) -> Tensor:
    """Eq. 2: ``eps - s sqrt(1 - alpha_bar_k) g``; eps (B, T, Da), g (B, T * Da)."""
    return eps - scale * (1.0 - alpha_bar) ** 0.5 * g.reshape(eps.shape).to(eps.dtype)


def renoise(
    x_prev: Tensor, alpha_bar_k: float, alpha_bar_prev: float, generator: torch.Generator | None
) -> Tensor:
    """Noise a sample at the level of ``alpha_bar_prev`` back to the level of ``alpha_bar_k``
    (the forward q(x_k | x_prev)), any shape."""
    ratio = alpha_bar_k / alpha_bar_prev
    noise = torch.randn(x_prev.shape, generator=generator, device=x_prev.device, dtype=x_prev.dtype)
    return ratio**0.5 * x_prev + (1.0 - ratio) ** 0.5 * noise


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
    kind: str = "ddim"


@dataclass
class StepState:
    """What the ``callback`` of :meth:`GuidedDDIMSampler.sample` sees after a denoiser call.

    call: index of the call (0 .. N M - 1); step: index of the DDIM step; k, repeat: the
    timestep and the repeat index; x: the sample the call saw (B, T, Da); eps: the model's
    prediction; eps_hat: the guided prediction the scheduler stepped with; g: the applied
    guidance (B, D) after window and clipping, None when this call was not guided;
    scores: the scorer's output or None; x_next: the sample after the step (after renoising).
    kind: "ddim" for the level's M steps, "mcmc" for an ITPS MCMC step (``repeat`` then
    counts the MCMC steps of the level and ``x_next`` is the resampled level-k sample).
    With "best_of_n" the callback sees every draw's calls, ``call`` counting per draw.
    """

    call: int
    step: int
    k: int
    repeat: int
    x: Tensor
    eps: Tensor
    eps_hat: Tensor
    g: Tensor | None
    scores: Scores | None
    x_next: Tensor
    kind: str = "ddim"


# Called after every denoiser call; a returned tensor replaces ``state.x_next``.
StepCallback = Callable[[StepState], Tensor | None]


@dataclass
class SamplerOutput:
    """``actions``: the sampled chunks (B, T, Da); ``diagnostics``: one
    :class:`StepDiagnostics` per guided denoiser call when asked for, else empty;
    ``denoiser_calls``, ``scorer_calls``: the model and scorer calls this plan made (each
    on the whole batch)."""

    actions: Tensor
    diagnostics: list[StepDiagnostics] = field(default_factory=list)
    denoiser_calls: int = 0
    scorer_calls: int = 0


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

    def alpha_bar(self, k: int) -> float:
        """The cumulative alpha at timestep k (the final one for k < 0)."""
        if k < 0:
            return float(self.scheduler.final_alpha_cumprod)
        return float(self.scheduler.alphas_cumprod[k])

    def _prev(self, k: int) -> int:
        return k - self.schedule.num_train_timesteps // self.schedule.num_inference_steps

    def guided_at(self, step: int) -> bool:
        """Whether DDIM step index ``step`` (0 = the noisiest) lies in the guidance window."""
        return in_guidance_window(self.guidance, step, len(self.timesteps))

    def guidance_direction(self, s: Scores) -> Tensor:
        """The configured rule's g from a scorer's output, clipped to ``max_grad_norm``,
        (B, D)."""
        return guidance_direction(self.guidance, s)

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
        callback: StepCallback | None = None,
        end_k: int | None = None,
    ) -> SamplerOutput:
        """Draw (B, T, Da) chunks. ``x_init`` replaces the initial Gaussian noise.

        ``callback(state)`` runs after every denoiser call (see :class:`StepState`);
        ``end_k`` (one of ``self.timesteps``) stops before the first call at that level
        and returns the sample that would enter it. Diagnostics are collected for the
        guided calls when ``return_diagnostics``. With strategy "best_of_n", ``x_init`` and
        ``end_k`` are refused (N draws of one start, a noisy sample to score).
        """
        cfg = self.guidance
        if cfg.guided and scorer is None:
            if cfg.strategy == "best_of_n":
                raise ValueError("strategy best_of_n ranks its draws: it needs a scorer")
            raise ValueError(f"rule {cfg.rule!r} with scale {cfg.scale} needs a scorer")
        if end_k is not None and int(end_k) not in self.timesteps:
            raise ValueError(f"end_k must be one of the DDIM timesteps {self.timesteps}")
        if cfg.strategy == "best_of_n":
            if x_init is not None or end_k is not None:
                raise ValueError("strategy 'best_of_n' takes neither x_init nor end_k")
            assert scorer is not None
            return self._best_of_n(model, cond, shape, scorer, generator, device, dtype, callback)
        if x_init is not None:
            x = x_init.clone()
        else:
            x = torch.randn(shape, generator=generator, device=device, dtype=dtype)
        batch = x.shape[0]
        diags: list[StepDiagnostics] = []
        call = scored = 0
        for step, k in enumerate(self.timesteps):
            if end_k is not None and k == int(end_k):
                break
            guided = self.guided_at(step)
            k_batch = torch.full((batch,), k, dtype=torch.long, device=x.device)
            ab = self.alpha_bar(k)
            if guided and cfg.strategy == "itps":
                assert scorer is not None
                for i in range(cfg.mcmc_steps):
                    with torch.no_grad():
                        eps = model(x, k_batch, cond)
                    s = score(scorer, x, k_batch, cond, eps)
                    g = self.guidance_direction(s)
                    eps_hat = guided_eps(eps, g, cfg.scale, ab)
                    if return_diagnostics:
                        diags.append(self._diagnose(k, i, s, g, kind="mcmc"))
                    with torch.no_grad():
                        x0 = self.scheduler.step(eps_hat, k, x, eta=0.0).pred_original_sample
                        z = torch.randn(
                            x.shape, generator=generator, device=x.device, dtype=x.dtype
                        )
                        x_next = ab**0.5 * x0 + (1.0 - ab) ** 0.5 * z
                    if callback is not None:
                        state = StepState(call, step, k, i, x, eps, eps_hat, g, s, x_next, "mcmc")
                        replaced = callback(state)
                        if replaced is not None:
                            x_next = replaced
                    x = x_next
                    call += 1
                    scored += 1
            rule_guided = guided and cfg.strategy == "rule"
            for r in range(cfg.repeats):
                with torch.no_grad():
                    eps = model(x, k_batch, cond)
                eps_hat, g, s = eps, None, None
                if rule_guided:
                    assert scorer is not None
                    s = score(scorer, x, k_batch, cond, eps)
                    scored += 1
                    g = self.guidance_direction(s)
                    eps_hat = guided_eps(eps, g, cfg.scale, ab)
                    if return_diagnostics:
                        diags.append(self._diagnose(k, r, s, g))
                with torch.no_grad():
                    x_prev = self.scheduler.step(eps_hat, k, x, eta=0.0).prev_sample
                    if cfg.repeat_mode == "renoise" and r < cfg.repeats - 1:
                        x_next = self.renoise(x_prev, k, generator)
                    else:
                        x_next = x_prev
                if callback is not None:
                    state = StepState(call, step, k, r, x, eps, eps_hat, g, s, x_next)
                    replaced = callback(state)
                    if replaced is not None:
                        x_next = replaced
                x = x_next
                call += 1
        return SamplerOutput(x, diags, denoiser_calls=call, scorer_calls=scored)

    def _best_of_n(
        self,
        model: Denoiser,
        cond: Any,
        shape: tuple[int, ...],
        scorer: Scorer,
        generator: torch.Generator | None,
        device: torch.device | str | None,
        dtype: torch.dtype,
        callback: StepCallback | None,
    ) -> SamplerOutput:
        """N unguided draws (same schedule and repeats), each clean chunk scored at k = 0
        with eq. 1's d; per row the highest-scoring draw is kept (the first on ties)."""
        cfg = self.guidance
        inner = GuidedDDIMSampler(
            self.schedule, dataclasses.replace(cfg, rule="none", strategy="rule")
        )
        best: Tensor | None = None
        best_score: Tensor | None = None
        calls = 0
        for _ in range(cfg.n_samples):
            out = inner.sample(
                model,
                cond,
                shape,
                generator=generator,
                device=device,
                dtype=dtype,
                callback=callback,
            )
            calls += out.denoiser_calls
            x = out.actions
            k0 = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
            s = scorer(x, k0, cond)
            score = objective(s.d_pos, s.dist, cfg.negatives)  # (B,)
            if best is None or best_score is None:
                best, best_score = x, score
            else:
                better = score > best_score
                best = torch.where(better.reshape(-1, *([1] * (x.ndim - 1))), x, best)
                best_score = torch.where(better, score, best_score)
        assert best is not None
        return SamplerOutput(best, [], denoiser_calls=calls, scorer_calls=cfg.n_samples)

    def renoise(self, x_prev: Tensor, k: int, generator: torch.Generator | None) -> Tensor:
        """Noise a sample at level prev(k) back to level k (forward q(x_k | x_prev))."""
        return renoise(x_prev, self.alpha_bar(k), self.alpha_bar(self._prev(k)), generator)

    def _diagnose(
        self, k: int, r: int, s: Scores, g: Tensor, kind: str = "ddim"
    ) -> StepDiagnostics:
        fneg = negative_flow(s.dist, s.dist_grad, self.guidance.negatives)
        return StepDiagnostics(
            k=k,
            repeat=r,
            f_norm=s.f.norm(dim=-1),
            fneg_norm=fneg.norm(dim=-1),
            g_norm=g.norm(dim=-1),
            cos_f_fneg=cosine(s.f, fneg),
            dist=s.dist,
            cos_f_n=cosine(s.f[:, None, :], s.dist_grad),
            d_pos=s.d_pos,
            kind=kind,
        )
