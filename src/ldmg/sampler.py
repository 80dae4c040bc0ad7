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

The strategies are objects (:class:`RuleStrategy`, :class:`ITPSStrategy`,
:class:`BestOfNStrategy`, built by :func:`make_strategy`) that parameterize one shared
level loop, :class:`LevelLoop`. The loop knows the repeats, the window, the rule, the
clipping, the callback, the diagnostics and the call counts; what is specific to a sampler
(the model call, eq. 2's injection, the scheduler step, renoising, ITPS's resampling, the
clean level best-of-N scores at) is a :class:`DenoisingProcess`: :class:`DDIMProcess` here,
the flow sampler's in :mod:`ldmg.flow`, LeRobot's scheduler in :mod:`ldmg.lerobot.steer`.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar, Protocol, cast

import torch
from torch import Tensor

from ldmg.guidance import (
    GuidanceRule,
    Negatives,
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

    def strategy_object(self) -> SamplingStrategy:
        """``strategy`` as a :class:`SamplingStrategy` (:func:`make_strategy`)."""
        return make_strategy(self)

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
    kind: "ddim", "mcmc" (an ITPS step) or "flow"; t: the flow time (None for DDIM).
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
    t: float | None = None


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
    t: the flow time of :class:`ldmg.flow.GuidedFlowSampler`'s steps (None for DDIM), whose
    eps and eps_hat are the velocity and the guided velocity.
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
    t: float | None = None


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


# -- autograd under torch.inference_mode() ---------------------------------------------------


def _has_inference(obj: Any) -> bool:
    if isinstance(obj, Tensor):
        return obj.is_inference()
    if isinstance(obj, (list, tuple)):
        return any(_has_inference(o) for o in obj)
    if isinstance(obj, dict):
        return any(_has_inference(o) for o in obj.values())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return any(_has_inference(getattr(obj, f.name)) for f in dataclasses.fields(obj))
    return False


def _normal(obj: Any) -> Any:
    """``obj`` with every inference tensor cloned into a normal one (tensors in lists,
    tuples, dicts and dataclasses too); call outside inference mode."""
    if isinstance(obj, Tensor):
        return obj.clone() if obj.is_inference() else obj
    if isinstance(obj, list):
        return [_normal(o) for o in obj]
    if isinstance(obj, tuple):
        items = [_normal(o) for o in obj]
        return type(obj)(*items) if hasattr(obj, "_fields") else tuple(items)
    if isinstance(obj, dict):
        return {k: _normal(v) for k, v in obj.items()}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type) and _has_inference(obj):
        new = copy.copy(obj)
        for f in dataclasses.fields(obj):
            object.__setattr__(new, f.name, _normal(getattr(obj, f.name)))
        return new
    return obj


def with_autograd(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` where autograd works: as is normally; under ``torch.inference_mode()``
    or with inference tensors among ``args``, with inference mode off (grad enabled) and
    every inference tensor of ``args`` cloned into a normal one, so that a scorer can
    differentiate in x even when the caller samples under ``torch.inference_mode()``."""
    if not torch.is_inference_mode_enabled() and not _has_inference(args):
        return fn(*args)
    with torch.inference_mode(False):
        return fn(*_normal(args))


# -- the shared level loop -------------------------------------------------------------------


class DenoisingProcess(Protocol):
    """What the shared :class:`LevelLoop` needs from one sampler; ``level`` is whatever
    the process indexes its steps by (a DDIM timestep k, a flow step index). Shapes:
    x (B, ...), the model output ``out`` of x's shape, g (B, D)."""

    kind: str  # StepState.kind of the ordinary steps

    def evaluate(
        self,
        model: Denoiser,
        scorer: Scorer | None,
        x: Tensor,
        level: Any,
        cond: Any,
        out: Tensor | None = None,
    ) -> tuple[Tensor, Scores | None]:
        """The model's output at (x, level) (``out`` when the caller already has it) and,
        when ``scorer`` is given, its scores at x."""
        ...

    def guidable(self, level: Any) -> bool:
        """Whether guidance can act at this level at all."""
        ...

    def guide(self, out: Tensor, g: Tensor, scale: float, level: Any) -> Tensor:
        """The guided model output (eq. 2 for DDIM)."""
        ...

    def step(
        self, out_hat: Tensor, level: Any, x: Tensor, evaluate: Callable[[Tensor, Any], Tensor]
    ) -> Tensor:
        """The sample after one step from x at ``level``; ``evaluate(x', level')`` gives the
        (guided) output of a further model call, for multi-stage solvers."""
        ...

    def renoise(self, x_next: Tensor, level: Any, generator: torch.Generator | None) -> Tensor:
        """Noise a stepped sample back to ``level`` (the "renoise" repeats)."""
        ...

    def resample(
        self, out_hat: Tensor, level: Any, x: Tensor, generator: torch.Generator | None
    ) -> Tensor:
        """ITPS's MCMC step: the clean prediction from ``out_hat``, noised back to ``level``."""
        ...

    def clean_scores(self, scorer: Scorer, x: Tensor, cond: Any) -> Scores:
        """The scorer on a finished (clean) sample, for best-of-N."""
        ...

    def k(self, level: Any) -> int:
        """StepState.k / StepDiagnostics.k of a level."""
        ...

    def t(self, level: Any) -> float | None:
        """StepState.t / StepDiagnostics.t of a level (None for DDIM)."""
        ...


@dataclass
class _Eval:
    out: Tensor
    out_hat: Tensor
    g: Tensor | None
    scores: Scores | None


class LevelLoop:
    """One plan's level loop, shared by the samplers and their strategies.

    For each (step, level) of a pass the strategy decides what runs (:meth:`level`: the
    M repeats; :meth:`mcmc`: ITPS's MCMC steps). Every model call goes through
    :meth:`evaluate` (scorer, rule, clipping, injection, diagnostics, counts) and every
    step ends with the callback. ``call`` counts the denoiser calls of the current pass
    (:attr:`StepState.call`), ``denoiser_calls`` and ``scorer_calls`` those of the plan.
    """

    def __init__(
        self,
        process: DenoisingProcess,
        guidance: GuidanceConfig,
        model: Denoiser,
        cond: Any,
        scorer: Scorer | None,
        n_levels: int,
        generator: torch.Generator | None = None,
        callback: StepCallback | None = None,
        return_diagnostics: bool = False,
    ) -> None:
        self.process = process
        self.guidance = guidance
        self.model = model
        self.cond = cond
        self.scorer = scorer
        self.n_levels = n_levels
        self.generator = generator
        self.callback = callback
        self.return_diagnostics = return_diagnostics
        self.call = 0
        self.denoiser_calls = 0
        self.scorer_calls = 0
        self.diagnostics: list[StepDiagnostics] = []

    def in_window(self, step: int) -> bool:
        """Whether step ``step`` lies in the guidance window (and the config guides)."""
        return in_guidance_window(self.guidance, step, self.n_levels)

    def guided_at(self, step: int, level: Any) -> bool:
        """Whether step ``step`` is in the window and the process can guide at ``level``."""
        return self.in_window(step) and self.process.guidable(level)

    def evaluate(
        self,
        x: Tensor,
        level: Any,
        guided: bool,
        repeat: int,
        kind: str,
        out: Tensor | None = None,
    ) -> _Eval:
        """One model call at (x, level) (none when ``out`` is given), guided if asked."""
        cfg = self.guidance
        guided = guided and self.process.guidable(level)
        out, s = self.process.evaluate(
            self.model, self.scorer if guided else None, x, level, self.cond, out
        )
        if guided:
            assert s is not None
            self.scorer_calls += 1
            g = guidance_direction(cfg, s)
            out_hat = self.process.guide(out, g, cfg.scale, level)
            if self.return_diagnostics:
                self.diagnostics.append(self._diagnose(level, repeat, s, g, kind))
            return _Eval(out, out_hat, g, s)
        return _Eval(out, out, None, None)

    def _counted(self, x: Tensor, level: Any, guided: bool, repeat: int, kind: str) -> _Eval:
        ev = self.evaluate(x, level, guided, repeat, kind)
        self.call += 1
        self.denoiser_calls += 1
        return ev

    def _state(
        self,
        call: int,
        step: int,
        level: Any,
        r: int,
        x: Tensor,
        ev: _Eval,
        x_next: Tensor,
        kind: str,
    ) -> StepState:
        p = self.process
        return StepState(
            call=call,
            step=step,
            k=p.k(level),
            repeat=r,
            x=x,
            eps=ev.out,
            eps_hat=ev.out_hat,
            g=ev.g,
            scores=ev.scores,
            x_next=x_next,
            kind=kind,
            t=p.t(level),
        )

    def _finish(self, state: StepState) -> Tensor:
        if self.callback is not None:
            replaced = self.callback(state)
            if replaced is not None:
                return replaced
        return state.x_next

    def level(
        self, step: int, level: Any, x: Tensor, guided: bool, first_out: Tensor | None = None
    ) -> Tensor:
        """The level's M repeats (``repeat_mode``): each one model call (the first one is
        ``first_out`` when the caller has made it), guided when ``guided``, one step, and in
        "renoise" mode the noise back to the level after all but the last."""
        cfg, proc = self.guidance, self.process
        for r in range(cfg.repeats):
            call = self.call
            if r == 0 and first_out is not None:
                ev = self.evaluate(x, level, guided, r, proc.kind, out=first_out)
            else:
                ev = self._counted(x, level, guided, r, proc.kind)

            def more(x2: Tensor, level2: Any, r: int = r) -> Tensor:
                return self._counted(x2, level2, guided, r, proc.kind).out_hat

            x_next = proc.step(ev.out_hat, level, x, more)
            if cfg.repeat_mode == "renoise" and r < cfg.repeats - 1:
                x_next = proc.renoise(x_next, level, self.generator)
            x = self._finish(self._state(call, step, level, r, x, ev, x_next, proc.kind))
        return x

    def mcmc(self, step: int, level: Any, x: Tensor) -> Tensor:
        """ITPS: ``mcmc_steps`` guided MCMC steps at the level (kind "mcmc")."""
        proc = self.process
        for i in range(self.guidance.mcmc_steps):
            call = self.call
            ev = self._counted(x, level, True, i, "mcmc")
            x_next = proc.resample(ev.out_hat, level, x, self.generator)
            x = self._finish(self._state(call, step, level, i, x, ev, x_next, "mcmc"))
        return x

    def run(
        self, x: Tensor, levels: Sequence[tuple[int, Any]], strategy: SamplingStrategy
    ) -> Tensor:
        """One pass over ``levels`` ((step index, level) pairs) from x."""
        self.call = 0
        for step, level in levels:
            x = strategy.level(self, step, level, x)
        return x

    def _diagnose(self, level: Any, r: int, s: Scores, g: Tensor, kind: str) -> StepDiagnostics:
        fneg = negative_flow(s.dist, s.dist_grad, cast(Negatives, self.guidance.negatives))
        return StepDiagnostics(
            k=self.process.k(level),
            repeat=r,
            f_norm=s.f.norm(dim=-1),
            fneg_norm=fneg.norm(dim=-1),
            g_norm=g.norm(dim=-1),
            cos_f_fneg=cosine(s.f, fneg),
            dist=s.dist,
            cos_f_n=cosine(s.f[:, None, :], s.dist_grad),
            d_pos=s.d_pos,
            kind=kind,
            t=self.process.t(level),
        )


# -- the strategies --------------------------------------------------------------------------


class SamplingStrategy:
    """How a plan spends its calls; parameterizes the shared :class:`LevelLoop`.

    ``level(loop, step, level, x)`` runs one level of a pass; ``sample(loop, init,
    levels)`` runs the plan (one pass from ``init()`` by default) and returns the actions.
    """

    name: ClassVar[str] = ""

    def level(self, loop: LevelLoop, step: int, level: Any, x: Tensor) -> Tensor:
        raise NotImplementedError

    def sample(
        self, loop: LevelLoop, init: Callable[[], Tensor], levels: Sequence[tuple[int, Any]]
    ) -> Tensor:
        return loop.run(init(), levels, self)


class RuleStrategy(SamplingStrategy):
    """Strategy "rule": the rule guides the M steps of every level inside the window (each
    model call where the process can guide)."""

    name: ClassVar[str] = "rule"

    def level(self, loop: LevelLoop, step: int, level: Any, x: Tensor) -> Tensor:
        return loop.level(step, level, x, guided=loop.in_window(step))


class ITPSStrategy(SamplingStrategy):
    """Strategy "itps": ``mcmc_steps`` guided MCMC steps before each guided level's M
    unguided steps."""

    name: ClassVar[str] = "itps"

    def level(self, loop: LevelLoop, step: int, level: Any, x: Tensor) -> Tensor:
        if loop.guided_at(step, level):
            x = loop.mcmc(step, level, x)
        return loop.level(step, level, x, guided=False)


class BestOfNStrategy(SamplingStrategy):
    """Strategy "best_of_n": ``n_samples`` unguided passes, each from ``init()``; per row
    the draw with the highest eq. 1 objective d at the clean level is kept (the first on ties)."""

    name: ClassVar[str] = "best_of_n"

    def level(self, loop: LevelLoop, step: int, level: Any, x: Tensor) -> Tensor:
        return loop.level(step, level, x, guided=False)

    def sample(
        self, loop: LevelLoop, init: Callable[[], Tensor], levels: Sequence[tuple[int, Any]]
    ) -> Tensor:
        assert loop.scorer is not None
        best: Tensor | None = None
        best_score: Tensor | None = None
        for _ in range(loop.guidance.n_samples):
            x = loop.run(init(), levels, self)
            s = loop.process.clean_scores(loop.scorer, x, loop.cond)
            loop.scorer_calls += 1
            d = objective(s.d_pos, s.dist, cast(Negatives, loop.guidance.negatives))  # (B,)
            if best is None or best_score is None:
                best, best_score = x, d
            else:
                better = d > best_score
                best = torch.where(better.reshape(-1, *([1] * (x.ndim - 1))), x, best)
                best_score = torch.where(better, d, best_score)
        assert best is not None
        return best


_STRATEGIES: dict[str, type[SamplingStrategy]] = {
    c.name: c for c in (RuleStrategy, BestOfNStrategy, ITPSStrategy)
}


def make_strategy(cfg: GuidanceConfig) -> SamplingStrategy:
    """The strategy object of ``cfg.strategy`` (one of :data:`STRATEGIES`)."""
    return _STRATEGIES[cfg.strategy]()


def check_scorer(cfg: GuidanceConfig, scorer: Scorer | None) -> None:
    """ValueError when ``cfg`` needs a scorer and none is given."""
    if cfg.guided and scorer is None:
        if cfg.strategy == "best_of_n":
            raise ValueError("strategy best_of_n ranks its draws: it needs a scorer")
        raise ValueError(f"rule {cfg.rule!r} with scale {cfg.scale} needs a scorer")


# -- DDIM ------------------------------------------------------------------------------------


class DDIMProcess:
    """The DDIM sampler's :class:`DenoisingProcess`: levels are DDIM timesteps k, the model
    predicts eps, eq. 2 injects g, diffusers' ``DDIMScheduler.step`` (eta = 0) steps."""

    kind = "ddim"

    def __init__(self, sampler: GuidedDDIMSampler) -> None:
        self.sampler = sampler
        self.scheduler = sampler.scheduler

    def evaluate(
        self,
        model: Denoiser,
        scorer: Scorer | None,
        x: Tensor,
        level: int,
        cond: Any,
        out: Tensor | None = None,
    ) -> tuple[Tensor, Scores | None]:
        k_batch = torch.full((x.shape[0],), level, dtype=torch.long, device=x.device)
        if out is None:
            with torch.no_grad():
                out = model(x, k_batch, cond)
        if scorer is None:
            return out, None
        return out, with_autograd(score, scorer, x, k_batch, cond, out)

    def guidable(self, level: int) -> bool:
        return True

    def guide(self, out: Tensor, g: Tensor, scale: float, level: int) -> Tensor:
        return guided_eps(out, g, scale, self.sampler.alpha_bar(level))

    def step(
        self, out_hat: Tensor, level: int, x: Tensor, evaluate: Callable[[Tensor, Any], Tensor]
    ) -> Tensor:
        with torch.no_grad():
            return self.scheduler.step(out_hat, level, x, eta=0.0).prev_sample

    def renoise(self, x_next: Tensor, level: int, generator: torch.Generator | None) -> Tensor:
        with torch.no_grad():
            return self.sampler.renoise(x_next, level, generator)

    def resample(
        self, out_hat: Tensor, level: int, x: Tensor, generator: torch.Generator | None
    ) -> Tensor:
        ab = self.sampler.alpha_bar(level)
        with torch.no_grad():
            x0 = self.scheduler.step(out_hat, level, x, eta=0.0).pred_original_sample
            z = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
            return ab**0.5 * x0 + (1.0 - ab) ** 0.5 * z

    def clean_scores(self, scorer: Scorer, x: Tensor, cond: Any) -> Scores:
        k0 = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
        return with_autograd(scorer, x, k0, cond)

    def k(self, level: int) -> int:
        return level

    def t(self, level: int) -> float | None:
        return None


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
        ``end_k`` are refused (N draws of one start, a noisy sample to score). Scorer calls
        work under ``torch.inference_mode()`` too (:func:`with_autograd`).
        """
        cfg = self.guidance
        check_scorer(cfg, scorer)
        if end_k is not None and int(end_k) not in self.timesteps:
            raise ValueError(f"end_k must be one of the DDIM timesteps {self.timesteps}")
        if cfg.strategy == "best_of_n" and (x_init is not None or end_k is not None):
            raise ValueError("strategy 'best_of_n' takes neither x_init nor end_k")
        steps = list(enumerate(self.timesteps))
        if end_k is not None:
            steps = steps[: self.timesteps.index(int(end_k))]

        def init() -> Tensor:
            if x_init is not None:
                return x_init.clone()
            return torch.randn(shape, generator=generator, device=device, dtype=dtype)

        loop = LevelLoop(
            DDIMProcess(self),
            cfg,
            model,
            cond,
            scorer,
            len(self.timesteps),
            generator=generator,
            callback=callback,
            return_diagnostics=return_diagnostics,
        )
        x = cfg.strategy_object().sample(loop, init, steps)
        return SamplerOutput(
            x, loop.diagnostics, denoiser_calls=loop.denoiser_calls, scorer_calls=loop.scorer_calls
        )

    def renoise(self, x_prev: Tensor, k: int, generator: torch.Generator | None) -> Tensor:
        """Noise a sample at level prev(k) back to level k (forward q(x_k | x_prev))."""
        return renoise(x_prev, self.alpha_bar(k), self.alpha_bar(self._prev(k)), generator)
