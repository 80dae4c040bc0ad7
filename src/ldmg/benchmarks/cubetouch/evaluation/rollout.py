"""CubeTouch cells on the harness's batched runner (:func:`ldmg.harness.runner.run_episodes`).

One cell = (layout, method, settings, seed). Its N episodes run in one batch of
environments (the pymunk reference env per episode, or the exact vectorised backend:
``EvalSettings.backend``); the policy is called once per re-planning step on the live
episodes. Episode i always starts from the state that ``reset(seed=episode_seed(seed, i))``
draws, whatever the method, so the methods of one seed are compared on the same start
states (paired).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from ldmg.benchmarks.cubetouch.data.protocol import ProtocolConfig, get_protocol
from ldmg.benchmarks.cubetouch.sim.constants import CUBE_NAMES
from ldmg.benchmarks.cubetouch.sim.layouts import Layout, get_layout
from ldmg.benchmarks.cubetouch.sim.vector import BACKENDS, CONTACT_MODES, make_batch_env
from ldmg.guidance import rule_names
from ldmg.harness.results import CellResult
from ldmg.harness.runner import BatchEnv, episode_seed, run_episodes
from ldmg.models.io import (
    default_classifier_path,
    default_policy_path,
    load_classifier,
    load_policy,
)
from ldmg.sampler import GuidanceConfig, GuidedDDIMSampler
from ldmg.scorers import ClassifierScorer, Scorer

__all__ = [
    "METHODS",
    "OUTCOMES",
    "CellResult",
    "EvalSettings",
    "episode_seed",
    "make_scorer",
    "run_cell",
]

# Builds a scorer at each re-planning step from the layout and the running episodes' full
# states (e.g. to encode rendered images once per step for a latent-dynamics scorer).
ScorerFactory = Callable[[Layout, list[dict]], Scorer]
# The sampling-strategy baselines (:data:`ldmg.sampler.STRATEGIES`) beside the rules.
STRATEGY_METHODS = ("best_of_n", "itps")
METHODS = (*rule_names(with_none=True, with_posterior=True), *STRATEGY_METHODS)
OUTCOMES = (*CUBE_NAMES, "none")


@dataclass(frozen=True)
class EvalSettings:
    """Everything but the layout, method and seed that decides a cell's outcome.

    scale: s (eq. 2); rho: LDMG's exponent (eq. 5); substeps: M denoiser calls per DDIM
    timestep; negatives: "logsumexp" (eq. 1) or "mean" (DynaGuide's weights); repeat:
    "same_k" (DynaGuide) or "renoise"; horizon: control steps before truncation;
    n_action_steps: actions executed per chunk (None: the policy's own); batch: episodes
    advanced together (0: all of the cell's runs at once; 1: one rollout at a time);
    backend: "pymunk" (the reference env per episode) or "vector" (the exact vectorised
    stepper, :mod:`ldmg.benchmarks.cubetouch.sim.vector`; same outcomes, faster); contact,
    layout_redraw,
    layout_shuffle: the env's options (:class:`~ldmg.benchmarks.cubetouch.sim.env.CubeTouchEnv`),
    which a
    protocol sets (:meth:`for_protocol`); n_samples: N of ``best_of_n``; mcmc_steps: the
    MCMC steps per level of ``itps``.
    """

    # The comments after each field are ``ldmg cubes eval``'s help text (tyro reads them).
    scale: float = 1.0  # guidance scale s (eq. 2)
    rho: float = 0.5  # LDMG's rho (eq. 5)
    substeps: int = 4  # M denoiser calls per DDIM step
    negatives: Literal["logsumexp", "mean"] = "logsumexp"  # eq. 1 or DynaGuide's mean
    repeat: Literal["same_k", "renoise"] = "same_k"
    horizon: int = 400  # control steps per episode
    n_action_steps: int | None = None  # actions executed per chunk (None: the policy's)
    batch: int = 0  # episodes advanced together (0: all; 1: one rollout at a time)
    # CubeTouch simulation: the exact vectorised stepper or the pymunk reference
    backend: Literal["pymunk", "vector"] = "vector"
    contact: Literal["substep", "control_step"] = "substep"  # contact timing
    # redraw a jittered layout that leaves the walls or overlaps
    layout_redraw: bool = True
    layout_shuffle: bool = True  # apply the layout's own shuffle
    n_samples: int = 10  # N of best_of_n
    mcmc_steps: int = 3  # MCMC steps per level of itps
    sampler: Literal["ddim", "flow"] = "ddim"  # the policy's sampler (its checkpoint's kind)
    flow_score_on: Literal["x", "x1_hat"] = "x"  # under --sampler flow: what the scorer sees

    @classmethod
    def for_protocol(cls, protocol: str | ProtocolConfig, **overrides: Any) -> EvalSettings:
        """The settings a protocol implies (its scale, negatives and env options), with
        ``overrides`` (any field) applied on top."""
        p = get_protocol(protocol)
        fields = {**p.guidance_overrides(), **p.env_kwargs()}
        fields = {k: v for k, v in fields.items() if k in {f.name for f in dataclasses.fields(cls)}}
        return cls(**{**fields, **overrides})

    def __post_init__(self) -> None:
        if not isinstance(self.substeps, int) or not 1 <= self.substeps <= 100:
            raise ValueError(f"substeps must be in [1, 100], got {self.substeps!r}")
        if not 1 <= self.horizon <= 100_000:
            raise ValueError(f"horizon must be in [1, 100000], got {self.horizon}")
        if self.n_action_steps is not None and not 1 <= self.n_action_steps <= 64:
            raise ValueError(f"n_action_steps must be in [1, 64], got {self.n_action_steps}")
        if self.batch < 0:
            raise ValueError(f"batch must be >= 0 (0 = all runs at once), got {self.batch}")
        if self.contact not in CONTACT_MODES:
            raise ValueError(f"contact must be one of {CONTACT_MODES}, got {self.contact!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        for method in ("ldmg", *STRATEGY_METHODS):  # validates every guidance field
            self.guidance(method)

    def guidance(self, method: str) -> GuidanceConfig:
        """The sampler's config for a method. ``none`` keeps the M same-k repeats at s = 0,
        as DynaGuide's control runs did, so that only the guidance differs. ``best_of_n``
        draws ``n_samples`` of those unguided samples and keeps the best by eq. 1's d;
        ``itps`` adds ``mcmc_steps`` MCMC steps per level guided by grad d (the additive
        rule) at scale s, before the same unguided steps."""
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        rule, strategy = method, "rule"
        if method == "best_of_n":
            rule, strategy = "none", "best_of_n"
        elif method == "itps":
            rule, strategy = "additive", "itps"
        return GuidanceConfig(
            rule=rule,
            scale=0.0 if method in ("none", "best_of_n") else self.scale,
            repeats=self.substeps,
            repeat_mode=self.repeat,
            negatives=self.negatives,
            rho=self.rho,
            strategy=strategy,
            n_samples=self.n_samples,
            mcmc_steps=self.mcmc_steps,
        )

    def to_dict(self) -> dict:
        return asdict(self)


def make_scorer(classifier: torch.nn.Module, layout: Layout) -> ClassifierScorer:
    """The classifier scorer for a layout's target and obstacles; reads ``cond["obs"]``."""

    def classifier_fn(x: torch.Tensor, k: torch.Tensor, cond: Any) -> torch.Tensor:
        return classifier(cond["obs"], x, k)

    return ClassifierScorer(classifier_fn, layout.target_index, layout.avoid_indices)


def check_sampler(policy: Any, settings: EvalSettings) -> None:
    """Refuse a policy whose objective is not ``settings.sampler``'s (one-line message)."""
    objective = getattr(policy.config, "objective", "ddpm")
    if (objective == "flow") != (settings.sampler == "flow"):
        kind = "a flow-matching" if objective == "flow" else "an epsilon (DDPM)"
        want = "flow" if objective == "flow" else "ddim"
        raise ValueError(
            f"--sampler {settings.sampler}: the policy is {kind} checkpoint; use --sampler {want}"
        )


def make_sampler(policy: Any, guidance: GuidanceConfig, settings: EvalSettings) -> Any:
    """The sampler of ``policy``'s objective with ``guidance`` (checked against
    ``settings.sampler``)."""
    check_sampler(policy, settings)
    if settings.sampler == "flow":  # a flow policy is always a DiffusionPolicy
        return policy.default_sampler(guidance, score_on=settings.flow_score_on)
    return GuidedDDIMSampler(policy.config.schedule, guidance)


def run_cell(
    policy: Any,
    classifier: torch.nn.Module | None,
    layout: str | Layout,
    method: str,
    runs: int,
    seed: int = 0,
    settings: EvalSettings | None = None,
    progress: bool = True,
    record_trajectories: bool = False,
    collect_diagnostics: bool = False,
    start_states: Sequence[dict] | None = None,
    scorer_factory: ScorerFactory | None = None,
) -> CellResult:
    """Run ``runs`` episodes of ``method`` on ``layout``; see the module docstring.

    policy: a :class:`ldmg.models.policy.DiffusionPolicy` (state observations).
    classifier: the noise-augmented classifier (unused for ``none`` or with a factory).
    start_states: optional full states (``CubeTouchEnv.get_full_state``) to start from
    instead of the layout's draws. scorer_factory: see :data:`ScorerFactory` (default: the
    classifier scorer). Trajectories record the agent's xy (px) after reset and every step.
    """
    settings = settings or EvalSettings()
    layout = get_layout(layout)
    guidance = settings.guidance(method)
    if guidance.guided and classifier is None and scorer_factory is None:
        raise ValueError(f"method {method!r} needs a classifier or a scorer_factory")
    n_exec = settings.n_action_steps or policy.config.n_action_steps
    a0 = getattr(policy.config, "action_start", 0)
    if a0 + n_exec > policy.config.horizon:
        raise ValueError(
            f"n_action_steps {n_exec} from action_start {a0} exceeds the policy's horizon "
            f"{policy.config.horizon}"
        )
    scorer = None
    if guidance.guided and scorer_factory is None:
        scorer = make_scorer(classifier, layout)

    def env_factory(n: int) -> BatchEnv:
        return make_batch_env(
            settings.backend,
            layout,
            n,
            settings.horizon,
            contact=settings.contact,
            layout_redraw=settings.layout_redraw,
            layout_shuffle=settings.layout_shuffle,
        )

    factory = None
    if scorer_factory is not None:
        factory = lambda env, rows: scorer_factory(layout, env.full_states(rows))  # noqa: E731
    options = None if start_states is None else [{"state": s} for s in start_states]
    ep = run_episodes(
        env_factory,
        policy,
        make_sampler(policy, guidance, settings),
        runs,
        seed,
        n_exec=n_exec,
        action_start=a0,
        obs_horizon=policy.config.obs_horizon,
        scorer=scorer,
        scorer_factory=factory,
        batch=settings.batch,
        options=options,
        record_trajectories=record_trajectories,
        collect_diagnostics=collect_diagnostics,
        progress=progress,
        desc=f"{layout.name}/{method}",
    )
    return CellResult.from_episodes(
        ep,
        layout=layout.name,
        method=method,
        seed=seed,
        outcome_names=CUBE_NAMES,
        target=layout.target,
        avoid=layout.avoid,
    )


# Models loaded by this process (a worker runs many cells), keyed by checkpoint directory.
_LOADED: dict[str, Any] = {}


def _load_once(path: str | Path, load: Callable[[Path], Any]) -> Any:
    key = str(Path(path).resolve())
    if key not in _LOADED:
        _LOADED[key] = load(Path(key))
    return _LOADED[key]


def spec_models(spec: dict[str, Any]) -> tuple[Any, Any]:
    """The policy and classifier a cell spec names (its "policy" / "classifier" checkpoint
    directories, default: the shipped ones), each loaded once per process."""
    name = spec.get("policy") or default_policy_path()
    if str(name).startswith("lerobot:"):  # a LeRobot checkpoint (``--policy lerobot:DIR``)
        from ldmg.benchmarks.cubetouch.evaluation.models import load_any_policy

        key = str(name)
        if key not in _LOADED:
            _LOADED[key] = load_any_policy(key)
        policy = _LOADED[key]
    else:
        policy = _load_once(name, load_policy)
    classifier = _load_once(spec.get("classifier") or default_classifier_path(), load_classifier)
    return policy, classifier


def run_cell_spec(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one cell from a JSON-able spec (what an executor's worker runs) and return
    ``CellResult.to_dict()`` plus ``"spec"``.

    spec: "layout", "method", "runs", "seed", "settings" (EvalSettings' fields, default
    ones if absent) and optional "policy" / "classifier" checkpoint directories (default:
    the shipped ones), each loaded once per process.
    """
    policy, classifier = spec_models(spec)
    settings = EvalSettings(**spec.get("settings", {}))
    res = run_cell(
        policy,
        classifier,
        spec["layout"],
        spec["method"],
        spec["runs"],
        spec["seed"],
        settings,
        progress=False,
    )
    return {**res.to_dict(), "spec": spec}
