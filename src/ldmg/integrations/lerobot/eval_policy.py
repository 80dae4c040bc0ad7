"""A LeRobot ``DiffusionPolicy`` as a CubeTouch evaluation policy (``--policy lerobot:DIR``).

:class:`LeRobotCubePolicy` plays the role of :class:`ldmg.models.policy.DiffusionPolicy` for
:func:`ldmg.benchmarks.cubetouch.evaluation.rollout.run_cell` and the harness's batched runner:
``predict_action(obs, sampler=, scorer=, generator=)`` on the live rows' observation
histories (B, To, 10), the guidance of ``sampler.guidance`` (rule, s, the M repeats) injected
into LeRobot's own sampling loop by :func:`ldmg.integrations.lerobot.steer`.

- Observations: the env's 10-d state observation split as the policy was trained
  (:mod:`ldmg.benchmarks.cubetouch.data.export_lerobot`): ``observation.state`` the agent's xy,
  ``observation.environment_state`` the cubes' xy; LeRobot's preprocessor normalises them.
- Sampling: ``policy.predict_action_chunk`` (what ``select_action`` calls when its queue is
  empty) on the whole batch, the queues cleared; the prior noise is drawn from the runner's
  generator (as :class:`ldmg.GuidedDDIMSampler` draws it) and handed to LeRobot as
  ``noise``; any noise LeRobot's scheduler draws itself (DDPM) comes from a torch seed drawn
  from the same generator. LeRobot's DDIM with eta 0 draws none.
- Chunk alignment: LeRobot returns the ``n_action_steps`` actions from the current step on
  (entries n_obs_steps - 1 ... of its chunk t-1 ... t+14); they are this adapter's
  ``action_pred`` (``config.action_start = 0``, ``config.horizon = n_action_steps``).
- Guidance acts on the normalised chunk the UNet sees. The classifier scorer (built by
  ``run_cell`` for chunks in action units, reading ``cond["obs"]``) is wrapped in
  :class:`ldmg.integrations.lerobot.ActionUnitsScorer`: it scores the unnormalised chunk (LeRobot's
  postprocessor, :func:`ldmg.integrations.lerobot.action_unnormalizer`) and the gradients are
  chained back.
  The classifier sees LeRobot's whole 16-step chunk (t-1 ... t+14), one step earlier than its
  training chunks (t ... t+15), as the project's DynaGuide protocol feeds its chunk_start -1
  policy's chunks to the same kind of classifier.

lerobot is imported when a policy is loaded, not when this module is.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ldmg.schedule import NoiseScheduleConfig

PREFIX = "lerobot:"
STATE_DIM = 2  # observation.state: the agent's xy; the rest of the 10-d obs is the cubes' xy


def is_lerobot_spec(policy: str | Path | None) -> bool:
    """Whether a ``--policy`` value names a LeRobot checkpoint (``lerobot:DIR``)."""
    return policy is not None and str(policy).startswith(PREFIX)


def spec_dir(policy: str | Path) -> Path:
    """DIR of ``lerobot:DIR``."""
    return Path(str(policy)[len(PREFIX) :])


def resolved_spec(policy: str | Path) -> str:
    """``lerobot:DIR`` with DIR absolute (for cell specs run elsewhere)."""
    return PREFIX + str(spec_dir(policy).resolve())


@dataclass(frozen=True)
class LeRobotPolicyConfig:
    """What ``run_cell`` and the runner read from a policy's config."""

    n_action_steps: int
    horizon: int  # the length of ``action_pred``: LeRobot's executed actions
    obs_horizon: int
    schedule: NoiseScheduleConfig
    action_start: int = 0
    obs_type: str = "state"


class LeRobotCubePolicy:
    """A LeRobot DiffusionPolicy (with its pre/postprocessor) behind ``predict_action``."""

    def __init__(self, policy: Any, preprocessor: Any, postprocessor: Any, checkpoint: dict):
        from ldmg.integrations.lerobot import action_unnormalizer

        cfg = policy.config
        env = cfg.env_state_feature
        if cfg.robot_state_feature is None or cfg.robot_state_feature.shape != (STATE_DIM,):
            raise ValueError(
                f"the LeRobot policy's observation.state must be the agent's xy ({STATE_DIM},), "
                f"got {getattr(cfg.robot_state_feature, 'shape', None)}"
            )
        if env is None or cfg.image_features:
            raise ValueError(
                "the LeRobot policy must take observation.state and "
                "observation.environment_state only (CubeTouch state observations)"
            )
        self.policy = policy.eval()
        self.pre = preprocessor
        self.post = postprocessor
        self.unnormalize = action_unnormalizer(postprocessor)
        self.obs_dim = STATE_DIM + env.shape[0]
        self.action_dim = cfg.action_feature.shape[0]
        self.checkpoint = checkpoint
        self.config = LeRobotPolicyConfig(
            n_action_steps=cfg.n_action_steps,
            horizon=cfg.n_action_steps,
            obs_horizon=cfg.n_obs_steps,
            schedule=NoiseScheduleConfig(
                num_train_timesteps=cfg.num_train_timesteps,
                num_inference_steps=cfg.num_inference_steps or cfg.num_train_timesteps,
                beta_schedule=cfg.beta_schedule,
                clip_sample=cfg.clip_sample,
                prediction_type=cfg.prediction_type,
            ),
        )

    def check_classifier(self, classifier: Any) -> None:
        """A ValueError unless ``classifier`` scores chunks of this policy's length and
        action size (the classifier sees LeRobot's whole chunk)."""
        want = (self.policy.config.horizon, self.action_dim)
        cfg = getattr(classifier, "config", None)
        got = (getattr(cfg, "horizon", None), getattr(cfg, "action_dim", None))
        if got != want:
            raise ValueError(
                f"--policy {PREFIX}{self.checkpoint['path']}: the classifier scores chunks of "
                f"(horizon, action_dim) {got}, the LeRobot policy samples {want}"
            )

    def batch(self, obs: Tensor) -> dict[str, Tensor]:
        """The runner's (B, To, 10) observation history as LeRobot's normalised batch."""
        if obs.ndim != 3 or obs.shape[2] != self.obs_dim:
            raise ValueError(f"obs must be (B, To, {self.obs_dim}), got {tuple(obs.shape)}")
        obs = obs[:, -self.config.obs_horizon :].float()
        return self.pre(
            {
                "observation.state": obs[..., :STATE_DIM],
                "observation.environment_state": obs[..., STATE_DIM:],
            }
        )

    @torch.no_grad()
    def predict_action(
        self,
        obs: Tensor,
        sampler: Any = None,
        scorer: Any = None,
        generator: torch.Generator | None = None,
        return_diagnostics: bool = False,
    ) -> dict[str, Any]:
        """The executed actions for ``obs`` (B, To, 10), in action units: ``action`` and
        ``action_pred`` (B, n_action_steps, 2), and ``denoiser_calls`` (batched UNet calls).

        ``sampler``: only its ``guidance`` (a :class:`ldmg.GuidanceConfig`, strategy
        "rule") is used; None is unguided. ``scorer``: an ldmg scorer in action units
        reading ``cond["obs"]`` (the raw obs history), e.g. ``run_cell``'s classifier scorer.
        """
        from ldmg.integrations.lerobot import ActionUnitsScorer, steer
        from ldmg.sampler import GuidanceConfig

        if return_diagnostics:
            raise ValueError("diagnostics are not recorded for a LeRobot policy")
        guidance = getattr(sampler, "guidance", None) or GuidanceConfig(rule="none", repeats=1)
        batch = self.batch(obs)
        b = obs.shape[0]
        noise = torch.randn((b, self.policy.config.horizon, self.action_dim), generator=generator)
        seed = int(torch.randint(0, 2**62, (1,), generator=generator))
        wrapped = None
        if scorer is not None and guidance.guided:
            # a scorer fit by ``ldmg fit`` reads LeRobot's normalised chunk and conditioning
            lerobot_space = getattr(scorer, "reads_lerobot_cond", False)
            wrapped = scorer if lerobot_space else ActionUnitsScorer(scorer, {"obs": obs})
        with (
            torch.random.fork_rng(devices=[]),
            steer(self.policy, wrapped, guidance, unnormalize=self.unnormalize) as st,
        ):
            torch.manual_seed(seed)
            actions = self.policy.predict_action_chunk(batch, noise=noise)
        actions = self.post(actions)
        return {"action": actions, "action_pred": actions, "denoiser_calls": st.denoiser_calls}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_lerobot_policy(policy: str | Path) -> LeRobotCubePolicy:
    """``lerobot:DIR`` (or DIR) -> the adapter; a ValueError of one line when lerobot is not
    installed or DIR is not a LeRobot DiffusionPolicy checkpoint directory."""
    path = spec_dir(policy) if is_lerobot_spec(policy) else Path(policy)
    try:
        import lerobot
    except ImportError as err:
        raise ValueError(
            f"--policy {PREFIX}{path}: lerobot is not installed ({err}); "
            "pip install 'ldmg[lerobot]' (Python >= 3.12)"
        ) from None
    from ldmg.integrations.lerobot import load_policy

    try:
        pol, pre, post = load_policy(path)
    except (ValueError, FileNotFoundError, OSError) as err:
        msg = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"--policy {PREFIX}{path}: {msg}") from None
    weights = path / "model.safetensors"
    info = {
        "kind": "lerobot",
        "path": str(path),
        "sha256": _sha256(weights) if weights.is_file() else None,
        "lerobot_version": getattr(lerobot, "__version__", None),
        "config": json.loads((path / "config.json").read_text()),
    }
    train = path / "ldmg_train.json"
    if train.is_file():
        info["extra"] = json.loads(train.read_text())
    return LeRobotCubePolicy(pol, pre, post, info)
