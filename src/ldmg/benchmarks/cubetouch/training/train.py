"""``ldmg cubes train policy|classifier``: train the base policy or a classifier on a CubeTouch
store.

The flags are generated (tyro, docs/cli.md) from the training configs,
:class:`~ldmg.training.config.TrainPolicyConfig` / ``TrainClassifierConfig`` and the model
configs inside them (``--down-dims``, ``--hidden-dim``, ``--loss``, ...): every field is a
flag, declared once, in its config. A run directory that already holds a checkpoint is
resumed (the config must match); ``--resume`` insists on that. ``--config`` starts from a
saved training config (a run's ``config.json``, or a checkpoint's, e.g. the shipped ones);
``--protocol NAME`` then sets the model's protocol choices (``ldmg`` or ``dynaguide``, see
``docs/cubes.md``); flags given on the command line override both.

Kept spellings of the earlier command line: ``--threads N`` (``--num-threads``),
``--no-ema`` (``--no-use-ema``), ``--down-dims 32,64,128`` (also ``--down-dims 32 64 128``;
``--eval-ks`` likewise), and for the classifier ``--no-k`` (``--no-use-k``) and
``--obs-only`` (``--no-use-chunk``).

Examples::

    ldmg cubes train policy --data data/cubes.zarr --out runs/policy --steps 20000
    ldmg cubes train classifier --data data/cubes.zarr --out runs/classifier --loss ce
    ldmg cubes train classifier --data data/cubes.zarr --out runs/classifier_obs --obs-only
    ldmg cubes train classifier --data data/dynaguide.zarr --out runs/clf_dg --protocol dynaguide
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ldmg.benchmarks.cubetouch.data.protocol import PROTOCOLS, apply_protocol
from ldmg.harness.cli import CliError, legacy_argv, option_value, parse_typed, read_config_arg
from ldmg.training.config import TrainClassifierConfig, TrainPolicyConfig

_COMMON_ALIASES = {"--threads": "--num-threads", "--no-ema": "--no-use-ema"}
ALIASES: dict[str, dict[str, str]] = {
    "policy": dict(_COMMON_ALIASES),
    "classifier": {**_COMMON_ALIASES, "--no-k": "--no-use-k", "--obs-only": "--no-use-chunk"},
}
COMMA_LISTS = ("--down-dims", "--eval-ks")


@dataclass(frozen=True)
class TrainPolicyCommand:
    """Train the base diffusion policy (the run directory is --out; a directory holding a
    checkpoint is resumed). --config FILE.json starts from a training config (a run's or a
    checkpoint's config.json); --protocol NAME sets the model's protocol choices; flags
    given as well override both."""

    train: TrainPolicyConfig = field(default_factory=TrainPolicyConfig)
    resume: bool = False
    """fail unless --out holds a checkpoint"""
    config: Path | None = None
    """a training config JSON to start from (a run's or a checkpoint's config.json)"""


@dataclass(frozen=True)
class TrainClassifierCommand:
    """Train the noise-augmented 4-way classifier (the run directory is --out; a directory
    holding a checkpoint is resumed). --config FILE.json starts from a training config (a
    run's or a checkpoint's config.json); --protocol NAME sets the model's protocol choices;
    flags given as well override both."""

    train: TrainClassifierConfig = field(default_factory=TrainClassifierConfig)
    resume: bool = False
    """fail unless --out holds a checkpoint"""
    config: Path | None = None
    """a training config JSON to start from (a run's or a checkpoint's config.json)"""


COMMANDS: dict[str, tuple[type, type]] = {
    "policy": (TrainPolicyCommand, TrainPolicyConfig),
    "classifier": (TrainClassifierCommand, TrainClassifierConfig),
}
USAGE = "usage: ldmg cubes train {policy,classifier} [--help] [FLAGS]"


def base_config(cfg_cls: type, argv: list[str]) -> Any:
    """The defaults of the flags: ``cfg_cls()``, or the ``--config`` file's training config,
    with ``--protocol``'s model choices applied."""
    data, path = read_config_arg(argv)
    base = cfg_cls()
    if path is not None:
        if "kind" in data and "extra" in data:  # a checkpoint's config.json
            data = data["extra"].get("train_config", {})
        try:
            base = cfg_cls.from_dict(data)
        except (TypeError, ValueError) as err:
            raise CliError(f"--config {path}: {err}") from None
    protocol = option_value(argv, "--protocol")
    if protocol is not None and protocol != "None":
        if protocol not in PROTOCOLS:
            choices = ", ".join(sorted(PROTOCOLS))
            raise CliError(f"--protocol: invalid choice {protocol!r} (choose from {choices})")
        base = apply_protocol(base, protocol)
    return base


PROG = "ldmg cubes train"


def parse(argv: list[str], prog: str = PROG) -> TrainPolicyCommand | TrainClassifierCommand:
    """``ldmg cubes train policy|classifier``'s options from ``argv`` (its first word picks)."""
    if not argv or argv[0] in ("-h", "--help"):
        print(f"{USAGE}\n\n{__doc__}")
        raise SystemExit(0 if argv else 2)
    what, rest = argv[0], argv[1:]
    if what not in COMMANDS:
        raise CliError(f"choose policy or classifier, got {what!r} ({USAGE})")
    cmd_cls, cfg_cls = COMMANDS[what]
    rest = legacy_argv(rest, ALIASES[what], COMMA_LISTS)
    default = cmd_cls(train=base_config(cfg_cls, rest))
    return parse_typed(cmd_cls, rest, f"{prog} {what}", default=default)


def build_config(argv: list[str]) -> TrainPolicyConfig | TrainClassifierConfig:
    """The training config ``ldmg cubes train ARGV`` runs."""
    return parse(argv).train


# What a CubeTouch store holds: state observations of 10 numbers (agent xy, four cube xy),
# 2-D actions, four cubes (the classifier's classes).
CUBES_SHAPES = {"obs_dim": 10, "action_dim": 2, "n_classes": 4}


def check_cubes_shapes(cfg: TrainPolicyConfig | TrainClassifierConfig) -> None:
    """A model config that cannot fit CubeTouch's data is a one-line error naming the flag
    (before the data are read)."""
    model = cfg.policy if isinstance(cfg, TrainPolicyConfig) else cfg.classifier
    if getattr(model, "obs_type", "state") != "state":
        return
    for name, want in CUBES_SHAPES.items():
        got = getattr(model, name, want)
        if got != want:
            flag = "--" + name.replace("_", "-")
            raise CliError(f"{flag}: CubeTouch data have {name} {want}, got {got}")


def run(cmd: TrainPolicyCommand | TrainClassifierCommand) -> int:
    from ldmg.benchmarks.cubetouch.training.recipes import train_classifier, train_policy

    cfg = cmd.train
    check_cubes_shapes(cfg)
    if cmd.resume and not (Path(cfg.out) / "state" / "train_state.json").exists():
        raise CliError(f"--resume but {cfg.out} has no checkpoint")
    run = train_policy if isinstance(cmd, TrainPolicyCommand) else train_classifier
    summary = run(cfg)
    print(json.dumps(summary, indent=2, sort_keys=True))
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg cubes train``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
