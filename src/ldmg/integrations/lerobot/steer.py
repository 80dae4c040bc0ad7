"""Inject eq. 2 into a LeRobot ``DiffusionPolicy``'s own sampling loop.

LeRobot's ``DiffusionModel.conditional_sample`` draws the prior, calls
``noise_scheduler.set_timesteps`` and then, for every timestep t, ``eps = unet(x, t,
global_cond=...)`` and ``x = noise_scheduler.step(eps, t, x, generator=...).prev_sample``.
While a :class:`Steering` is active, that loop runs unchanged with two additions:

- a forward hook on ``policy.diffusion.unet`` records the call's ``global_cond`` and counts
  the calls (it leaves eps as it is);
- ``policy.diffusion.noise_scheduler`` is wrapped so that each ``step(eps, t, x)`` runs the
  level through ldmg's shared level loop (:class:`ldmg.sampler.LevelLoop`, strategy "rule"),
  with LeRobot's eps as the level's first model output: the M repeats of
  ``GuidanceConfig`` (``same_k``: M scheduler steps at the same t; ``renoise``: after each
  of the first M - 1 steps the sample is noised back to level t), each guided by eq. 2's
  ``eps - s sqrt(1 - alpha_bar_t) g`` with g the configured rule's direction from the
  scorer's output on the current chunk (only for the steps inside the guidance window),
  each stepped by LeRobot's own scheduler.

So ``select_action``, ``predict_action_chunk``, the observation queues, the prior noise and
LeRobot's DDPM or DDIM scheduler are LeRobot's own. Guidance acts on the chunk the UNet
sees: the *normalised* action chunk (B, horizon, action_dim); the scorer gets a
:class:`LeRobotCond` whose ``unnormalize`` maps it to action units when one was given
(:func:`action_unnormalizer` builds it from LeRobot's postprocessor). Leaving the context
removes the hook and the wrapper: the policy is LeRobot's again.

Unguided (``scale = 0`` or ``rule = "none"``) with ``repeats = 1`` calls neither the scorer
nor anything else: LeRobot's outputs are unchanged bit for bit. DynaGuide's same-k repeats
change the sampled distribution even at s = 0, as in :class:`ldmg.GuidedDDIMSampler`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ldmg.sampler import (
    GuidanceConfig,
    LevelLoop,
    guided_eps,
    in_guidance_window,
    renoise,
    with_autograd,
)
from ldmg.scorers import Scorer, Scores

Unnormalize = Callable[[Tensor], Tensor]


@dataclass
class LeRobotCond:
    """The ``cond`` a scorer receives while a LeRobot policy is steered.

    global_cond: (B, n_obs_steps * G) LeRobot's global conditioning: per observation step
                 the normalised state, then image features and environment state, flattened.
    n_obs_steps, state_dim: the layout of ``global_cond``'s state part.
    unnormalize: maps a normalised chunk (B, T, Da) to action units, differentiably; None
                 when the steering was given none (the scorer then works in normalised units).
    """

    global_cond: Tensor
    n_obs_steps: int
    state_dim: int
    unnormalize: Unnormalize | None = None

    @property
    def state(self) -> Tensor:
        """The normalised robot state of each observation step, (B, n_obs_steps, state_dim)."""
        b = self.global_cond.shape[0]
        return self.global_cond.reshape(b, self.n_obs_steps, -1)[..., : self.state_dim]

    def actions(self, x: Tensor) -> Tensor:
        """``x`` (B, T, Da) in action units (``unnormalize(x)``, or ``x`` without one)."""
        return x if self.unnormalize is None else self.unnormalize(x)


class _LeRobotProcess:
    """LeRobot's scheduler as the shared loop's :class:`ldmg.sampler.DenoisingProcess`, for
    one ``step(eps, timestep, x, *args, **kwargs)`` call: levels are LeRobot's timesteps,
    the model is its UNet on the recorded ``global_cond``, steps are its scheduler's."""

    kind = "ddim"

    def __init__(self, steering: Steering, timestep: Any, args: tuple, kwargs: dict) -> None:
        self.steering = steering
        self.timestep = timestep
        self.args = args
        self.kwargs = kwargs
        self.last: Any = None  # the scheduler's output of the last step

    def evaluate(
        self,
        model: Any,
        scorer: Scorer | None,
        x: Tensor,
        level: int,
        cond: Any,
        out: Tensor | None = None,
    ) -> tuple[Tensor, Scores | None]:
        k_batch = torch.full(x.shape[:1], level, dtype=torch.long, device=x.device)
        if out is None:
            out = model(x, k_batch, cond)
        if scorer is None:
            return out, None
        return out, with_autograd(scorer, x, k_batch, cond)

    def guidable(self, level: int) -> bool:
        return True

    def guide(self, out: Tensor, g: Tensor, scale: float, level: int) -> Tensor:
        return guided_eps(out, g, scale, self.steering.alpha_bar(level))

    def step(self, out_hat: Tensor, level: int, x: Tensor, evaluate: Any) -> Tensor:
        sched = self.steering._scheduler
        self.last = sched.step(
            out_hat, self.timestep, x, *self.args, return_dict=True, **self.kwargs
        )
        return self.last.prev_sample

    def renoise(self, x_next: Tensor, level: int, generator: torch.Generator | None) -> Tensor:
        st = self.steering
        return renoise(x_next, st.alpha_bar(level), st.alpha_bar(st.previous(level)), generator)

    def resample(self, out_hat: Tensor, level: int, x: Tensor, generator: Any) -> Tensor:
        raise NotImplementedError("a LeRobot policy is steered with strategy 'rule' only")

    def clean_scores(self, scorer: Scorer, x: Tensor, cond: Any) -> Scores:
        raise NotImplementedError("a LeRobot policy is steered with strategy 'rule' only")

    def k(self, level: int) -> int:
        return level

    def t(self, level: int) -> float | None:
        return None


class _SteeredScheduler:
    """LeRobot's scheduler with ``step`` running the level through the shared loop (the
    configured M repeats, guided inside the window); everything else (``set_timesteps``,
    ``timesteps``, ``config``, ``add_noise``...) is the scheduler's own."""

    def __init__(self, inner: Any, steering: Steering) -> None:
        object.__setattr__(self, "_inner", inner)
        object.__setattr__(self, "_steering", steering)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self._inner, name, value)

    def step(self, model_output: Tensor, timestep: Any, sample: Tensor, *args: Any, **kwargs: Any):
        st = self._steering
        return_dict = kwargs.pop("return_dict", True)
        process = _LeRobotProcess(st, timestep, args, kwargs)
        steps = [int(v) for v in self._inner.timesteps]
        t = int(timestep)
        index = steps.index(t) if t in steps else -1
        guided = index >= 0 and in_guidance_window(st.guidance, index, len(steps))
        loop = LevelLoop(
            process,
            st.guidance,
            st.denoise,
            st.cond() if guided else None,
            st.scorer,
            len(steps),
            generator=kwargs.get("generator"),
        )
        loop.level(index, t, sample, guided, first_out=model_output)
        st.scorer_calls += loop.scorer_calls
        out = process.last
        return out if return_dict else out.to_tuple()


class Steering:
    """Steers ``policy`` (a LeRobot ``DiffusionPolicy``) while active; see :func:`steer`.

    ``denoiser_calls`` and ``scorer_calls`` count the (batched) UNet and scorer calls made
    while active.
    """

    def __init__(
        self,
        policy: Any,
        scorer: Scorer | None,
        guidance: GuidanceConfig,
        unnormalize: Unnormalize | None = None,
        reset: bool = True,
    ) -> None:
        if not isinstance(guidance, GuidanceConfig):
            raise ValueError(f"guidance must be a GuidanceConfig, got {type(guidance).__name__}")
        if guidance.strategy != "rule":
            raise ValueError(
                f"guidance.strategy must be 'rule' for a LeRobot policy, got {guidance.strategy!r}"
            )
        if guidance.guided and scorer is None:
            raise ValueError(f"rule {guidance.rule!r} with scale {guidance.scale} needs a scorer")
        model: Any = getattr(policy, "diffusion", None)
        for name in ("unet", "noise_scheduler"):
            if not hasattr(model, name):
                raise ValueError(f"policy must be a LeRobot DiffusionPolicy (no diffusion.{name})")
        prediction = model.noise_scheduler.config.prediction_type
        if prediction != "epsilon":
            raise ValueError(
                f"the policy's prediction_type must be 'epsilon' for eq. 2, got {prediction!r}"
            )
        self.policy = policy
        self.scorer = scorer
        self.guidance = guidance
        self.unnormalize = unnormalize
        self.reset = reset
        self.unet = model.unet
        self.denoiser_calls = 0
        self.scorer_calls = 0
        self.last_global_cond: Tensor | None = None
        self._handle: Any = None
        self._scheduler: Any = None

    @property
    def active(self) -> bool:
        return self._handle is not None

    def alpha_bar(self, t: int) -> float:
        """LeRobot's scheduler's cumulative alpha at timestep t (the final one for t < 0)."""
        sched = self._scheduler
        if t < 0:
            return float(getattr(sched, "final_alpha_cumprod", 1.0))
        return float(sched.alphas_cumprod[t])

    def previous(self, t: int) -> int:
        """The timestep after t in the scheduler's current sequence (-1 after the last)."""
        steps = [int(v) for v in self._scheduler.timesteps]
        i = steps.index(t)
        return steps[i + 1] if i + 1 < len(steps) else -1

    def _hook(self, module: Any, args: tuple, kwargs: dict, output: Tensor) -> None:
        """Record the UNet call's ``global_cond`` and count it; eps is left as it is (the
        guidance is injected by the scheduler wrapper's level loop)."""
        self.last_global_cond = args[2] if len(args) > 2 else kwargs.get("global_cond")
        self.denoiser_calls += 1

    def denoise(self, x: Tensor, k: Tensor, cond: Any) -> Tensor:
        """The policy's UNet as the level loop's model, on the recorded ``global_cond``."""
        return self.unet(x, k, global_cond=self.last_global_cond)

    def cond(self) -> LeRobotCond:
        """The scorer's cond for the current sampling call (the recorded ``global_cond``)."""
        cfg = self.policy.config
        return LeRobotCond(
            self.last_global_cond,  # type: ignore[arg-type]
            cfg.n_obs_steps,
            cfg.robot_state_feature.shape[0],
            self.unnormalize,
        )

    def attach(self) -> Steering:
        """Install the hook and the scheduler wrapper (and clear the policy's queues)."""
        model = self.policy.diffusion
        if self.active or isinstance(model.noise_scheduler, _SteeredScheduler):
            raise ValueError("policy is already steered: leave the other steer() first")
        self._scheduler = model.noise_scheduler
        model.noise_scheduler = _SteeredScheduler(self._scheduler, self)
        self._handle = self.unet.register_forward_hook(self._hook, with_kwargs=True)
        if self.reset:
            self.policy.reset()
        return self

    def detach(self) -> None:
        """Remove the hook and the wrapper (and clear the queues of steered actions)."""
        if not self.active:
            return
        self._handle.remove()
        self._handle = None
        self.policy.diffusion.noise_scheduler = self._scheduler
        self.last_global_cond = None
        if self.reset:
            self.policy.reset()

    def __enter__(self) -> Steering:
        return self.attach()

    def __exit__(self, *exc: object) -> None:
        self.detach()


def steer(
    policy: Any,
    scorer: Scorer | None,
    guidance: GuidanceConfig,
    unnormalize: Unnormalize | None = None,
    reset: bool = True,
) -> Steering:
    """Steer a LeRobot ``DiffusionPolicy`` while in the context::

        with steer(policy, scorer, GuidanceConfig(rule="ldmg"), unnormalize):
            action = policy.select_action(obs)

    scorer: any ldmg scorer, called as ``scorer(x, k, cond)`` with x the noisy *normalised*
        chunk (B, horizon, action_dim), k (B,) LeRobot's timestep and cond a
        :class:`LeRobotCond` (None is allowed when ``guidance`` is unguided).
    guidance: rule, scale, repeats, repeat_mode, start/stop window, max_grad_norm, as in
        :class:`ldmg.GuidanceConfig` (strategy "rule" only).
    unnormalize: differentiable map from the normalised chunk to action units, handed to
        the scorer in ``cond`` (:func:`action_unnormalizer` of LeRobot's postprocessor).
    reset: clear the policy's observation and action queues on entering and leaving, so
        that no chunk sampled outside the context is executed inside it and vice versa.

    Not for training: while active, every UNet call at one of the scheduler's inference
    timesteps is guided.
    """
    return Steering(policy, scorer, guidance, unnormalize=unnormalize, reset=reset)


class ActionUnitsScorer:
    """An ldmg scorer written for chunks in action units (e.g. a classifier trained on the
    env's actions), run on LeRobot's normalised chunk while :func:`steer` is active.

    Called as ``scorer(x, k, cond)`` with ``cond`` a :class:`LeRobotCond`: ``inner`` scores
    ``cond.actions(x)`` with ``inner_cond`` as its own cond (e.g. ``{"obs": raw_obs}``), and
    its gradients are chained back to the normalised x. The unnormalisation must be
    elementwise (LeRobot's MIN_MAX, MEAN_STD and IDENTITY modes are): its Jacobian is then
    the diagonal ``d unnormalize(x) / dx``, and ``f``, ``dist_grad`` are the inner ones times
    it. ``d_pos``, ``dist`` and ``posterior`` are the inner scorer's.
    """

    def __init__(self, inner: Scorer, inner_cond: Any) -> None:
        self.inner = inner
        self.inner_cond = inner_cond

    def __call__(self, x: Tensor, k: Tensor, cond: LeRobotCond) -> Scores:
        with torch.enable_grad():
            xn = x.detach().requires_grad_(True)
            xu = cond.actions(xn)
            (jac,) = torch.autograd.grad(xu.sum(), xn) if xu.requires_grad else (None,)
        s = self.inner(xu.detach(), k, self.inner_cond)
        if jac is None:  # no unnormalisation: the chunk already is in action units
            return s
        j = jac.detach().flatten(1).to(s.f.dtype)
        return Scores(
            d_pos=s.d_pos,
            f=s.f * j,
            dist=s.dist,
            dist_grad=s.dist_grad * j[:, None],
            posterior=s.posterior,
        )


def action_unnormalizer(postprocessor: Any) -> Unnormalize:
    """The action unnormalisation of a LeRobot postprocessor pipeline as a differentiable
    function of a normalised chunk (B, T, Da) (its ``UnnormalizerProcessorStep``)."""
    from lerobot.processor import TransitionKey, UnnormalizerProcessorStep, create_transition

    found = [
        s for s in getattr(postprocessor, "steps", ()) if isinstance(s, UnnormalizerProcessorStep)
    ]
    if len(found) != 1:
        raise ValueError(
            f"postprocessor must have one UnnormalizerProcessorStep, found {len(found)}"
        )
    step = found[0]

    def unnormalize(x: Tensor) -> Tensor:
        return step(create_transition(action=x))[TransitionKey.ACTION]

    return unnormalize


def load_policy(path: str | Path, device: str = "cpu") -> tuple[Any, Any, Any]:
    """A LeRobot ``DiffusionPolicy`` checkpoint directory -> (policy, preprocessor,
    postprocessor), in eval mode on ``device``."""
    import json

    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    path = Path(path)
    if not (path / "config.json").is_file():
        raise ValueError(f"path must be a LeRobot checkpoint directory with config.json: {path}")
    try:
        kind = json.loads((path / "config.json").read_text()).get("type")
    except (ValueError, AttributeError) as err:
        raise ValueError(f"path's config.json is not a LeRobot policy config: {err}") from None
    if kind != "diffusion":
        raise ValueError(
            f"path must hold a LeRobot DiffusionPolicy (type 'diffusion'), got {kind!r}"
        )
    policy = DiffusionPolicy.from_pretrained(str(path))
    policy.to(device).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    return policy, pre, post
