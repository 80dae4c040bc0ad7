"""Steer a LeRobot flow-matching policy (``multi_task_dit`` with ``objective="flow_matching"``)
through its own integration, with :class:`ldmg.GuidedFlowSampler`.

LeRobot 0.7's ``FlowMatchingObjective.conditional_sample`` draws the prior noise (or takes
the ``noise`` given to ``select_action`` / ``predict_action_chunk``), builds the time grid
``torch.linspace(0, 1, num_integration_steps + 1)`` and calls ``_euler_integrate(model,
x, time_grid, conditioning_vec)``, whose step is ``x <- x + dt * model(x, t, conditioning_vec=
...)`` on the linear path ``x_t = t x1 + (1 - t) x0`` (data at t = 1, velocity x1 - x0, for
``sigma_min = 0``). While a :class:`FlowSteering` is active, that integration call is
``GuidedFlowSampler(FlowConfig(num_steps=N, solver="euler", convention="data_at_1",
score_on=...), guidance, schedule, times=the policy's grid).sample(...)`` from LeRobot's own
noise, with the policy's ``noise_predictor`` on LeRobot's ``conditioning_vec`` as the
velocity model: the flow sampler's rules, window, clipping, repeats, strategies ("rule",
"itps"), scorer handling and autograd under ``torch.inference_mode()`` (LeRobot's
``select_action`` runs under ``torch.no_grad``), nothing re-implemented here.

So the observation queues, the observation encoder (state, CLIP image and text features),
the prior noise and the time grid are LeRobot's own. Guidance acts on the chunk the
transformer sees, the *normalised* action chunk (B, horizon, action_dim); the scorer gets a
:class:`ldmg.integrations.lerobot.LeRobotCond` whose ``global_cond`` is LeRobot's
``conditioning_vec`` (per observation step the normalised state first, then image and text
features, flattened) and whose ``unnormalize`` maps the chunk to action units when one is
given. With ``score_on="x1_hat"`` (the default, as the flow sampler's) the scorer sees the
predicted clean chunk ``x + (1 - t) v`` at k = 0 and its gradients are chained through the
transformer; with ``"x"`` it sees the current sample at the nearest DDPM timestep of
``schedule``. Leaving the context restores LeRobot's ``_euler_integrate``.

Unguided (``scale = 0`` or ``rule = "none"``) with ``repeats = 1``: LeRobot's outputs are
unchanged bit for bit (same noise, same grid, same calls; tested). The policy's
``integration_method`` must be "euler" and its ``sigma_min`` 0 (the path the flow sampler's
guidance weight is derived for); others are refused with one line.
"""

from __future__ import annotations

from typing import Any

from torch import Tensor

from ldmg.flow import FlowConfig, GuidedFlowSampler
from ldmg.integrations.lerobot.steer import LeRobotCond, Unnormalize
from ldmg.sampler import GuidanceConfig, SamplerOutput
from ldmg.schedule import NoiseScheduleConfig
from ldmg.scorers import Scorer

STRATEGIES = ("rule", "itps")


def _flow_objective(policy: Any) -> Any:
    """``policy.objective`` if ``policy`` is a LeRobot flow-matching policy LeRobot's way
    (a ``noise_predictor`` and a flow objective with ``_euler_integrate``), else a one-line
    ValueError naming what it is."""
    name = type(policy).__name__
    objective = getattr(policy, "objective", None)
    if not hasattr(policy, "noise_predictor") or objective is None:
        raise ValueError(
            "policy must be a LeRobot flow-matching policy (multi_task_dit with "
            f"objective='flow_matching'), got {name}"
        )
    kind = getattr(getattr(policy, "config", None), "objective", None)
    if kind != "flow_matching" or not hasattr(objective, "_euler_integrate"):
        raise ValueError(
            f"policy's objective must be 'flow_matching' for the flow hook, got {kind!r} "
            f"({name}; a diffusion policy is steered by ldmg.integrations.lerobot.steer)"
        )
    return objective


class FlowSteering:
    """Steers ``policy`` (a LeRobot flow-matching policy) while active; see :func:`steer_flow`.

    ``denoiser_calls`` and ``scorer_calls`` count the (batched) velocity-model and scorer
    calls made while active; ``last`` is the flow sampler's output of the last chunk.
    """

    def __init__(
        self,
        policy: Any,
        scorer: Scorer | None,
        guidance: GuidanceConfig,
        unnormalize: Unnormalize | None = None,
        score_on: str = "x1_hat",
        schedule: NoiseScheduleConfig | None = None,
        reset: bool = True,
    ) -> None:
        if not isinstance(guidance, GuidanceConfig):
            raise ValueError(f"guidance must be a GuidanceConfig, got {type(guidance).__name__}")
        objective = _flow_objective(policy)
        cfg = policy.config
        if guidance.strategy not in STRATEGIES:
            raise ValueError(
                f"guidance.strategy must be one of {STRATEGIES} for a LeRobot flow policy "
                f"(it samples from LeRobot's own noise), got {guidance.strategy!r}"
            )
        if guidance.guided and scorer is None:
            raise ValueError(f"rule {guidance.rule!r} with scale {guidance.scale} needs a scorer")
        method = getattr(cfg, "integration_method", "euler")
        if method != "euler":
            raise ValueError(
                f"the policy's integration_method must be 'euler' to be steered, got {method!r}"
            )
        sigma_min = float(getattr(cfg, "sigma_min", 0.0))
        if sigma_min != 0.0:
            raise ValueError(f"the policy's sigma_min must be 0 (the linear path), got {sigma_min}")
        FlowConfig(score_on=score_on)  # validates score_on (one line)
        self.policy = policy
        self.objective = objective
        self.scorer = scorer
        self.guidance = guidance
        self.unnormalize = unnormalize
        self.score_on = score_on
        self.schedule = schedule
        self.reset = reset
        self.denoiser_calls = 0
        self.scorer_calls = 0
        self.last: SamplerOutput | None = None
        self._model: Any = None

    @property
    def active(self) -> bool:
        return "_euler_integrate" in vars(self.objective)

    def denoise(self, x: Tensor, t: Tensor, cond: LeRobotCond) -> Tensor:
        """The policy's velocity model on LeRobot's ``conditioning_vec`` (``cond.global_cond``)."""
        return self._model(x, t, conditioning_vec=cond.global_cond)

    def integrate(
        self, model: Any, x_init: Tensor, time_grid: Tensor, conditioning_vec: Tensor
    ) -> Tensor:
        """LeRobot's ``_euler_integrate(model, x_init, time_grid, conditioning_vec)`` as the
        guided flow sampler on the same noise and grid."""
        cfg = self.policy.config
        times = time_grid.tolist()
        flow = FlowConfig(
            num_steps=len(times) - 1,
            solver="euler",
            convention="data_at_1",
            score_on=self.score_on,
        )
        sampler = GuidedFlowSampler(flow, self.guidance, self.schedule, times=times)
        cond = LeRobotCond(
            conditioning_vec, cfg.n_obs_steps, cfg.robot_state_feature.shape[0], self.unnormalize
        )
        self._model = model
        try:
            out = sampler.sample(
                self.denoise,
                cond,
                tuple(x_init.shape),
                scorer=self.scorer,
                x_init=x_init,
                device=x_init.device,
                dtype=x_init.dtype,
            )
        finally:
            self._model = None
        self.denoiser_calls += out.denoiser_calls
        self.scorer_calls += out.scorer_calls
        self.last = out
        return out.actions

    def attach(self) -> FlowSteering:
        """Install the integration hook (and clear the policy's queues)."""
        if self.active:
            raise ValueError("policy is already steered: leave the other steer_flow() first")
        self.objective._euler_integrate = self.integrate
        if self.reset:
            self.policy.reset()
        return self

    def detach(self) -> None:
        """Remove the hook (and clear the queues of steered actions)."""
        if not self.active:
            return
        del self.objective._euler_integrate
        if self.reset:
            self.policy.reset()

    def __enter__(self) -> FlowSteering:
        return self.attach()

    def __exit__(self, *exc: object) -> None:
        self.detach()


def steer_flow(
    policy: Any,
    scorer: Scorer | None,
    guidance: GuidanceConfig,
    unnormalize: Unnormalize | None = None,
    score_on: str = "x1_hat",
    schedule: NoiseScheduleConfig | None = None,
    reset: bool = True,
) -> FlowSteering:
    """Steer a LeRobot flow-matching policy while in the context::

        with steer_flow(policy, scorer, GuidanceConfig(rule="ldmg"), unnormalize):
            action = policy.select_action(obs)

    scorer: any ldmg scorer, called as ``scorer(x, k, cond)`` with x the *normalised* chunk
        (B, horizon, action_dim) (``score_on``: the predicted clean chunk at k = 0, or the
        current sample at its nearest DDPM timestep of ``schedule``) and cond a
        :class:`LeRobotCond` (None is allowed when ``guidance`` is unguided).
    guidance: rule, scale, repeats, repeat_mode, start/stop window, max_grad_norm, as in
        :class:`ldmg.GuidanceConfig` (strategy "rule" or "itps").
    unnormalize: differentiable map from the normalised chunk to action units, handed to
        the scorer in ``cond`` (:func:`ldmg.integrations.lerobot.action_unnormalizer`).
    reset: clear the policy's observation and action queues on entering and leaving.

    A diffusion policy (LeRobot's ``DiffusionPolicy``, or ``multi_task_dit`` with
    ``objective="diffusion"``) is refused with one line: :func:`steer` is its hook.
    """
    return FlowSteering(
        policy,
        scorer,
        guidance,
        unnormalize=unnormalize,
        score_on=score_on,
        schedule=schedule,
        reset=reset,
    )
