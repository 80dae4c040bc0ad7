"""``ldmg calvin train policy|dynamics|encoder|dynamics-image``: the base policy and the
dynamics model h_theta on CALVIN play data, through the shared training loop
(:mod:`ldmg.training`); ``encoder`` and ``dynamics-image`` are the image phi and h_theta on
its latents (:mod:`ldmg.benchmarks.calvin.training.image`).

- **policy**: :class:`~ldmg.models.policy.DiffusionPolicy` on the 21-D observation of
  :func:`ldmg.benchmarks.calvin.data.windows.policy_obs` (robot_obs + scene state), 2 observations,
  16-step
  chunks of 7-D actions, DDPM with 100 levels (DDIM 10 at sampling), 8 actions executed per
  chunk; trained by :func:`ldmg.training.tasks.train_policy_on`.
- **dynamics**: :class:`~ldmg.models.dynamics.LatentDynamics` (h_theta) with phi = the scene
  state (:func:`ldmg.benchmarks.calvin.data.windows.phi_of_obs`, 10-D): (phi(o_t), noisy chunk, k)
  -> phi of
  the frame after the chunk's last action, noise-augmented as the cubes' latent path (k ~
  Geometric(0.05) on half of each batch); the kept model has the lowest held-out MSE
  averaged over the sampler's noise levels ``eval_ks``.

The flags are generated (tyro) from the configs below; ``--threads N`` is ``--num-threads``,
``--down-dims 32,64,128`` a comma list. A run directory holding a checkpoint is resumed.

Examples::

    ldmg calvin train policy --data data/calvin_play.zarr --out runs/calvin/policy
    ldmg calvin train dynamics --data data/calvin_play.zarr --out runs/calvin/dynamics
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ldmg.benchmarks.calvin.training.image import (
    CalvinTrainEncoderConfig,
    CalvinTrainImageDynamicsConfig,
    train_encoder,
    train_image_dynamics,
)
from ldmg.benchmarks.calvin.training.recipes import (
    CalvinTrainDynamicsConfig,
    CalvinTrainPolicyConfig,
    train_dynamics,
    train_policy,
)
from ldmg.harness.cli import CliError, legacy_argv, parse_typed

__all__ = ["main", "parse"]

# --- the command ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainPolicyCommand:
    """Train the CALVIN base diffusion policy (the run directory is --out; a directory
    holding a checkpoint is resumed)."""

    train: CalvinTrainPolicyConfig = field(default_factory=CalvinTrainPolicyConfig)
    resume: bool = False
    """fail unless --out holds a checkpoint"""


@dataclass(frozen=True)
class TrainDynamicsCommand:
    """Train the CALVIN dynamics model h_theta on the scene-state phi (the run directory is
    --out; a directory holding a checkpoint is resumed)."""

    train: CalvinTrainDynamicsConfig = field(default_factory=CalvinTrainDynamicsConfig)
    resume: bool = False
    """fail unless --out holds a checkpoint"""


@dataclass(frozen=True)
class TrainEncoderCommand:
    """Train the CALVIN image phi (an autoencoder on frames of ``ldmg calvin frames``; the run
    directory is --out; a directory holding a checkpoint is resumed)."""

    train: CalvinTrainEncoderConfig = field(default_factory=CalvinTrainEncoderConfig)
    resume: bool = False
    """fail unless --out holds a checkpoint"""


@dataclass(frozen=True)
class TrainImageDynamicsCommand:
    """Train h_theta on the image phi's latents (--encoder, --frames; the run directory is
    --out; a directory holding a checkpoint is resumed)."""

    train: CalvinTrainImageDynamicsConfig = field(default_factory=CalvinTrainImageDynamicsConfig)
    resume: bool = False
    """fail unless --out holds a checkpoint"""


COMMANDS: dict[str, type] = {
    "policy": TrainPolicyCommand,
    "dynamics": TrainDynamicsCommand,
    "encoder": TrainEncoderCommand,
    "dynamics-image": TrainImageDynamicsCommand,
}
ALIASES = {"--threads": "--num-threads", "--no-ema": "--no-use-ema"}
COMMA_LISTS = ("--down-dims", "--eval-ks")
USAGE = "usage: ldmg calvin train {policy,dynamics,encoder,dynamics-image} [--help] [FLAGS]"


PROG = "ldmg calvin train"


def parse(argv: list[str], prog: str = PROG) -> Any:
    """``ldmg calvin train policy|dynamics``'s options (the first word picks)."""
    if not argv or argv[0] in ("-h", "--help"):
        print(f"{USAGE}\n\n{__doc__}")
        raise SystemExit(0 if argv else 2)
    what, rest = argv[0], argv[1:]
    if what not in COMMANDS:
        raise CliError(f"choose one of {', '.join(COMMANDS)}, got {what!r} ({USAGE})")
    rest = legacy_argv(rest, ALIASES, COMMA_LISTS)
    return parse_typed(COMMANDS[what], rest, f"{prog} {what}")


def run(cmd: Any) -> int:
    cfg = cmd.train
    if cmd.resume and not (Path(cfg.out) / "state" / "train_state.json").exists():
        raise CliError(f"--resume but {cfg.out} has no checkpoint")
    runs = {
        TrainPolicyCommand: train_policy,
        TrainDynamicsCommand: train_dynamics,
        TrainEncoderCommand: train_encoder,
        TrainImageDynamicsCommand: train_image_dynamics,
    }
    run = runs[type(cmd)]
    print(json.dumps(run(cfg), indent=2, sort_keys=True))
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg calvin train``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
