"""The guided flow sampler: a velocity model integrated from noise to actions, steered by
the same rules, scorers, window, clipping, repeats and strategies as the DDIM sampler.

Time. Internally tau in [0, 1] runs from noise (tau = 0) to data (tau = 1) along the
linear path ``x_tau = tau x1 + (1 - tau) x0``, x0 ~ N(0, I) (rectified flow). The model
is called in its own convention (``FlowConfig.convention``):

- ``"data_at_1"`` (rectified flow): model time t = tau, ``v = dx/dt ~ x1 - x0``;
- ``"data_at_0"`` (LeRobot's pi0): t = 1 - tau, the model integrates from t = 1 to t = 0,
  ``v = dx/dt ~ x0 - x1`` (noise minus actions); sign = -1 below.

With N = ``num_steps``, t_i = i / N (data at 1) or 1 - i / N (data at 0), i = 0 .. N, and
dt_i = t_{i+1} - t_i (or a grid given as ``GuidedFlowSampler(times=...)``, e.g. a policy's
own float32 linspace). Unguided, Euler is exactly ``x <- x + dt_i * v(x, t_i)`` and Heun is
``x' = x + dt_i * v1``, ``x <- x + (0.5 * dt_i) * (v1 + v(x', t_{i+1}))``, v1 = v(x, t_i).
The model is called as ``model(x (B, T, Da), t (B,) float of x's dtype, cond) -> v``.

Guidance. The rule's direction g (B, D) enters the velocity as

    v_hat = v + sign * s * w(tau) * g,        w(tau) = (1 - tau) / tau,

with s = ``GuidanceConfig.scale``. Source of w: for the linear path the marginal velocity
and score are tied by ``v(x, tau) = x / tau + ((1 - tau) / tau) grad log p_tau(x)`` (the
score/velocity conversion for Gaussian paths, Lipman et al., "Flow Matching Guide and
Code", arXiv:2412.06264; it follows from Tweedie's formula for x_tau = tau x1 + (1 - tau)
x0). So v_hat is the velocity of the marginals whose score is ``grad log p_tau + s g``:
exactly what eq. 2 does to the DDIM sampler (``eps - s sqrt(1 - alpha_bar) g`` adds s g to
the score), and s means the same thing in both samplers; with g = grad log p(y | x_tau)
it is classifier guidance for flows. w is infinite at tau = 0 (pure noise) and 0 at
tau = 1, so a model call is guided iff its step is in the window and 0 < tau < 1: the
first Euler step (tau = 0) is never guided, nor Heun's second stage of the last step.

What the scorer sees (``FlowConfig.score_on``), and the level k (B,) long it gets:

- ``"x"``: the current sample, in the DDPM parametrization a noise-augmented classifier is
  trained on: ``x_tau / c``, c = sqrt(tau^2 + (1 - tau)^2) (= sqrt(abar) x1 +
  sqrt(1 - abar) x0 with abar = tau^2 / (tau^2 + (1 - tau)^2), the same signal-to-noise
  ratio), at the DDPM timestep k whose alpha_bar_k is nearest in log-SNR (``schedule``, the
  classifier's training schedule); f and dist_grad are chained back to x_tau (/ c).
- ``"x1_hat"``: the predicted clean chunk ``x1_hat = x + (1 - tau) sign v`` (tau-convention
  ``x + (1 - tau) v``; pi0's ``x - t v``) at k = 0, with the gradients chained through the
  velocity model (its forward runs with grad; one batched backward for the 1 + J
  gradients), i.e. g is the rule on grad_x d(x1_hat(x)).

Default ``"x1_hat"``, chosen by measurement (``python tests/library/test_flow.py`` prints it; test 2
of
tests/library/test_flow.py re-checks one row): a 2D mixture of two Gaussians (means (-1.5, 0) and
(1.5, 0), sigma 0.25, weights 1/2) with its exact velocity field, the scorer d+ = a . x,
a = (alpha, 0), rule "positive", s = 1. The closed form is exponential tilting, p(x1)
exp(s a . x1): the weights become w_i exp(s a . mu_i), so the right mode's share goes from
0.5 to 0.574 / 0.711 / 0.858 for alpha = 0.1 / 0.3 / 0.6 (shifts 0.074 / 0.211 / 0.358).
Measured shifts (4,000 samples, mean over seeds 0-3 of guided minus the unguided draw from
the same noise), Euler:

=====  ===========  ====================  ====================
alpha  closed form  x1_hat (N=10 / 50)    x (N=10 / 50)
=====  ===========  ====================  ====================
0.1    0.074        0.071 / 0.075         0.098 / 0.157
0.3    0.211        0.195 / 0.205         0.272 / 0.392
0.6    0.358        0.329 / 0.343         0.436 / 0.491
=====  ===========  ====================  ====================

(Heun, N = 10 / 50: x1_hat 0.071 / 0.075, 0.195 / 0.204, 0.330 / 0.343; x 0.094 / 0.154,
0.262 / 0.388, 0.427 / 0.491. Euler gave the two conventions the same shares to the digit
at N = 10 and 50.) x1_hat lands within 0.02 of the closed form at N = 50 and moves little
from N = 10 to 50; the noise-blind scorer on x_tau overshoots at every N, more with more
steps. Why: the exact tilt's guidance is (1 - tau) / tau times grad_x log E[exp(a . x1) |
x_tau], whose gradient vanishes at the noise end as fast as w diverges (Tweedie:
d E[x1 | x_tau] / dx = tau Cov[x1 | x_tau] / (1 - tau)^2), so the product stays finite;
x1_hat's gradient through the exact velocity, grad_x (a . E[x1 | x_tau]), is its first-order
version. A constant gradient on x_tau does not vanish, so it keeps pulling with weight w
while the sample is still noise (the integral of w diverges at tau = 0). "x" is for scorers
trained on noisy chunks (a noise-augmented classifier approximates grad log p(y | x_tau),
which does vanish there), and then costs no backward through the velocity model.

Repeats: "same_k" takes the M steps of a level from the same t_i; "renoise" noises the
sample at tau_{i+1} back to tau_i after all but the last (the forward kernel of the linear
path, ``x_tau = (tau / tau') x_tau' + sqrt((1 - tau)^2 - (tau (1 - tau') / tau')^2) z``).
Strategies: "itps" resamples ``x = tau x1_hat + (1 - tau) z`` from the guided velocity
(DDIM's MCMC step on this path); "best_of_n" scores the finished draws at k = 0.

Callback and output as the DDIM sampler's (:class:`ldmg.sampler.StepState`,
:class:`ldmg.sampler.SamplerOutput`), kind "flow": ``eps``/``eps_hat`` are v and v_hat (the
first stage's with Heun, whose step makes two denoiser calls), ``t`` the model time t_i,
``k`` the DDPM timestep nearest to tau_i in log-SNR. Scorer calls (and x1_hat's model
forward) run with autograd even under ``torch.inference_mode()``
(:func:`ldmg.sampler.with_autograd`); the scorer is never handed the velocity as eps.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal, NamedTuple

import torch
from torch import Tensor

from ldmg.sampler import (
    Denoiser,
    GuidanceConfig,
    LevelLoop,
    SamplerOutput,
    StepCallback,
    check_scorer,
    with_autograd,
)
from ldmg.schedule import NoiseScheduleConfig
from ldmg.scorers import Scorer, Scores

Convention = Literal["data_at_1", "data_at_0"]
Solver = Literal["euler", "heun"]
ScoreOn = Literal["x", "x1_hat"]
CONVENTIONS = ("data_at_1", "data_at_0")
SOLVERS = ("euler", "heun")
SCORE_ON = ("x", "x1_hat")


@dataclass(frozen=True)
class FlowConfig:
    """How the flow sampler integrates (see the module docstring).

    num_steps:  N integration steps, in [1, 10000].
    solver:     "euler" (one model call per step) or "heun" (two).
    convention: "data_at_1" (rectified flow, t from 0 to 1) or "data_at_0" (pi0, t from
                1 to 0, v = noise - actions).
    score_on:   "x1_hat" (the predicted clean chunk, at k = 0, gradients through the
                model) or "x" (the current sample at its nearest DDPM timestep).
    """

    num_steps: int = 10
    solver: str = "euler"
    convention: str = "data_at_1"
    score_on: str = "x1_hat"

    def __post_init__(self) -> None:
        if not 1 <= self.num_steps <= 10_000:
            raise ValueError(f"num_steps must be in [1, 10000], got {self.num_steps}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.convention not in CONVENTIONS:
            raise ValueError(f"convention must be one of {CONVENTIONS}, got {self.convention!r}")
        if self.score_on not in SCORE_ON:
            raise ValueError(f"score_on must be one of {SCORE_ON}, got {self.score_on!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def guidance_weight(tau: float) -> float:
    """w(tau) = (1 - tau) / tau, the score-to-velocity factor of the linear path (inf at
    tau = 0)."""
    return math.inf if tau <= 0 else (1.0 - tau) / tau


def nearest_timestep(tau: float, alphas_cumprod: Tensor) -> int:
    """The DDPM timestep k whose alpha_bar_k (``alphas_cumprod`` (K,)) is nearest in
    log-SNR to the linear path at tau: log SNR = 2 log(tau / (1 - tau)); tau = 0 gives the
    noisiest k, tau = 1 gives k = 0."""
    ab = alphas_cumprod.double()
    log_snr_k = ab.log() - (1.0 - ab).log()
    eps = 1e-12
    tau = min(max(float(tau), eps), 1.0 - eps)
    log_snr = 2.0 * (math.log(tau) - math.log1p(-tau))
    return int((log_snr_k - log_snr).abs().argmin())


class _End(NamedTuple):
    """The end of step i (tau_{i+1}): Heun's second stage."""

    i: int


def _vjp(out: Tensor, x: Tensor, cotangents: Tensor) -> Tensor:
    """Vector-Jacobian products of ``out`` (B, ...) with each of C cotangents (C, B, ...),
    (C, B, ...), in one batched backward (C backwards when an op has no vmap rule)."""
    try:
        (grads,) = torch.autograd.grad(out, x, grad_outputs=cotangents, is_grads_batched=True)
    except RuntimeError as err:
        warnings.warn(
            f"batched backward unavailable ({err}); using {len(cotangents)} backwards",
            stacklevel=2,
        )
        grads = torch.stack(
            [torch.autograd.grad(out, x, grad_outputs=c, retain_graph=True)[0] for c in cotangents]
        )
    return grads


class FlowProcess:
    """The flow sampler's :class:`ldmg.sampler.DenoisingProcess`: levels are step indices
    i (tau_i = i / N), the model predicts a velocity, g enters as ``sign s w(tau) g``."""

    kind = "flow"

    def __init__(self, sampler: GuidedFlowSampler) -> None:
        flow = sampler.flow
        self.flow = flow
        self.taus = sampler.taus
        self.times = sampler.times
        self.sign = 1.0 if flow.convention == "data_at_1" else -1.0
        self.alphas_cumprod = sampler.schedule.ddpm().alphas_cumprod

    def tau(self, level: int | _End) -> float:
        return self.taus[level.i + 1] if isinstance(level, _End) else self.taus[level]

    def time(self, level: int | _End) -> float:
        return self.times[level.i + 1] if isinstance(level, _End) else self.times[level]

    def evaluate(
        self,
        model: Denoiser,
        scorer: Scorer | None,
        x: Tensor,
        level: int | _End,
        cond: Any,
        out: Tensor | None = None,
    ) -> tuple[Tensor, Scores | None]:
        t_batch = torch.full((x.shape[0],), self.time(level), dtype=x.dtype, device=x.device)
        if scorer is not None and self.flow.score_on == "x1_hat":
            if out is not None:
                raise ValueError("score_on 'x1_hat' differentiates the model: no given output")
            return with_autograd(self._x1_hat, model, scorer, x, t_batch, self.tau(level), cond)
        if out is None:
            with torch.no_grad():
                out = model(x, t_batch, cond)
        if scorer is None:
            return out, None
        return out, with_autograd(self._score_x, scorer, x, self.tau(level), cond)

    def _score_x(self, scorer: Scorer, x: Tensor, tau: float, cond: Any) -> Scores:
        c = (tau**2 + (1.0 - tau) ** 2) ** 0.5
        k = torch.full((x.shape[0],), self.k(tau), dtype=torch.long, device=x.device)
        s = scorer(x / c, k, cond)
        return Scores(s.d_pos, s.f / c, s.dist, s.dist_grad / c, s.posterior)

    def _x1_hat(
        self, model: Denoiser, scorer: Scorer, x: Tensor, t: Tensor, tau: float, cond: Any
    ) -> tuple[Tensor, Scores]:
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            v = model(xg, t, cond)
            x1 = xg + ((1.0 - tau) * self.sign) * v
        k0 = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
        s = scorer(x1.detach(), k0, cond)
        b, j = s.dist.shape
        cot = torch.cat([s.f[:, None], s.dist_grad], dim=1).to(x1.dtype)  # (B, 1 + J, D)
        cot = cot.transpose(0, 1).reshape(1 + j, *x.shape)
        grads = _vjp(x1, xg, cot).reshape(1 + j, b, -1).transpose(0, 1).detach()  # (B, 1+J, D)
        return v.detach(), Scores(s.d_pos, grads[:, 0], s.dist, grads[:, 1:], s.posterior)

    def guidable(self, level: int | _End) -> bool:
        return 0.0 < self.tau(level) < 1.0

    def guide(self, out: Tensor, g: Tensor, scale: float, level: int | _End) -> Tensor:
        w = guidance_weight(self.tau(level))
        return out + (self.sign * scale * w) * g.reshape(out.shape).to(out.dtype)

    def step(
        self, out_hat: Tensor, level: int, x: Tensor, evaluate: Callable[[Tensor, Any], Tensor]
    ) -> Tensor:
        dt = self.times[level + 1] - self.times[level]
        with torch.no_grad():
            x_next = x + dt * out_hat
        if self.flow.solver == "euler":
            return x_next
        v2 = evaluate(x_next, _End(level))
        with torch.no_grad():
            return x + (0.5 * dt) * (out_hat + v2)

    def renoise(self, x_next: Tensor, level: int, generator: torch.Generator | None) -> Tensor:
        tau, tau2 = self.taus[level], self.taus[level + 1]
        a = tau / tau2
        std = max((1.0 - tau) ** 2 - (a * (1.0 - tau2)) ** 2, 0.0) ** 0.5
        z = torch.randn(x_next.shape, generator=generator, device=x_next.device, dtype=x_next.dtype)
        with torch.no_grad():
            return a * x_next + std * z

    def resample(
        self, out_hat: Tensor, level: int, x: Tensor, generator: torch.Generator | None
    ) -> Tensor:
        tau = self.taus[level]
        with torch.no_grad():
            x1 = x + ((1.0 - tau) * self.sign) * out_hat
            z = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
            return tau * x1 + (1.0 - tau) * z

    def clean_scores(self, scorer: Scorer, x: Tensor, cond: Any) -> Scores:
        k0 = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
        return with_autograd(scorer, x, k0, cond)

    def k(self, level: int | _End | float) -> int:
        tau = level if isinstance(level, float) else self.tau(level)
        return nearest_timestep(tau, self.alphas_cumprod)

    def t(self, level: int | _End) -> float | None:
        return self.time(level)


class GuidedFlowSampler:
    """Samples action chunks from a velocity model, optionally guided.

    model: ``model(x (B, T, Da), t (B,) float, cond) -> v (B, T, Da)`` in ``flow.convention``.
    scorer: ``scorer(x, k (B,) long, cond) -> ldmg.scorers.Scores`` (needed when guided);
    what x and k are: ``FlowConfig.score_on``. schedule: the DDPM schedule that maps a flow
    time to the scorer's timestep (the noise-augmented classifier's training schedule).
    times: the model-time grid t_0 .. t_N (N = ``flow.num_steps``) to integrate on instead of
    the default i / N (data at 1) or 1 - i / N (data at 0), e.g. a policy's own float32
    ``torch.linspace`` grid, so that unguided sampling is that policy's integration bit for
    bit; it must run from noise to data (increasing for data at 1, decreasing for data at 0)
    within [0, 1], and then tau_i = t_i (data at 1) or 1 - t_i (data at 0).
    """

    def __init__(
        self,
        flow: FlowConfig | None = None,
        guidance: GuidanceConfig | None = None,
        schedule: NoiseScheduleConfig | None = None,
        times: Sequence[float] | None = None,
    ) -> None:
        self.flow = flow or FlowConfig()
        self.guidance = guidance or GuidanceConfig(rule="none", repeats=1)
        self.schedule = schedule or NoiseScheduleConfig()
        n = self.flow.num_steps
        at_1 = self.flow.convention == "data_at_1"
        if times is None:
            self.taus = [i / n for i in range(n + 1)]
            self.times = list(self.taus) if at_1 else [1.0 - i / n for i in range(n + 1)]
            return
        grid = [float(t) for t in times]
        taus = grid if at_1 else [1.0 - t for t in grid]
        if len(grid) != n + 1:
            raise ValueError(f"times must have num_steps + 1 = {n + 1} entries, got {len(grid)}")
        monotone = all(a < b for a, b in itertools.pairwise(taus))
        if not (monotone and taus[0] >= 0.0 and taus[-1] <= 1.0):
            raise ValueError(
                f"times must run from noise to data within [0, 1] ({self.flow.convention}): "
                f"{'increasing' if at_1 else 'decreasing'}, got {grid[0]} .. {grid[-1]}"
            )
        self.times, self.taus = grid, taus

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
    ) -> SamplerOutput:
        """Draw (B, T, Da) chunks from x0 ~ N(0, I) (or ``x_init``, refused by best_of_n).

        ``callback(state)`` runs after every step (:class:`ldmg.sampler.StepState`, kind
        "flow" or "mcmc"); diagnostics are collected for the guided calls when asked.
        """
        cfg = self.guidance
        check_scorer(cfg, scorer)
        if cfg.strategy == "best_of_n" and x_init is not None:
            raise ValueError("strategy 'best_of_n' takes no x_init (N draws of one start)")

        def init() -> Tensor:
            if x_init is not None:
                return x_init.clone()
            return torch.randn(shape, generator=generator, device=device, dtype=dtype)

        n = self.flow.num_steps
        loop = LevelLoop(
            FlowProcess(self),
            cfg,
            model,
            cond,
            scorer,
            n,
            generator=generator,
            callback=callback,
            return_diagnostics=return_diagnostics,
        )
        x = cfg.strategy_object().sample(loop, init, [(i, i) for i in range(n)])
        return SamplerOutput(
            x, loop.diagnostics, denoiser_calls=loop.denoiser_calls, scorer_calls=loop.scorer_calls
        )
