"""``ldmg fit classifier``: the noise-aware outcome classifier, fit on a LeRobotDataset.

    ldmg fit classifier --dataset data/cubes_lerobot --label-key outcome --out runs/scorer_clf \
        --target 0 --avoid 1,2,3 --steps 20000

The project's :class:`ldmg.models.classifier.NoisyChunkClassifier` (noise level k an input,
DDPM noise augmentation of the chunk) on windows of the dataset: the latest normalised
observation (``--obs-keys``), the normalised action chunk of the policy's alignment
(``--horizon``, ``--chunk-start``: LeRobot's chunk starts n_obs_steps - 1 steps before the
latest observation, so -1 for n_obs_steps 2) and the frame's class (``--label-key``: integer
labels, two classes at least). Trained by the shared loop (:mod:`ldmg.training.loop`); the
checkpoint kept is the best held-out accuracy averaged over the noise levels, as ``ldmg
cubes train classifier`` does. The directory ``--out`` is a scorer directory:
``ldmg.integrations.lerobot.load_scorer(OUT)``, ``ldmg cubes eval --scorer OUT``.
lerobot is imported to read the dataset only.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from ldmg.fit import common
from ldmg.harness.cli import CliError, parse_typed

PROG = "ldmg fit classifier"


@dataclass(frozen=True)
class FitClassifierCommand:
    """Fit the noise-aware outcome classifier on a LeRobotDataset; --out is a scorer."""

    dataset: Path
    """the LeRobotDataset root directory (local; nothing is downloaded)"""
    label_key: str
    """the column holding each frame's outcome (integers, at least two classes)"""
    out: Path
    """the scorer directory to write"""
    obs_keys: str = "observation.state,observation.environment_state"
    """the observation columns the classifier reads (comma-separated)"""
    action_key: str = "action"
    normalization: Literal["min_max", "mean_std", "identity"] = "min_max"
    """how the observations and actions are normalised (with the dataset's stats), as the
    policy's preprocessor does"""
    horizon: int = 16
    """the chunk length (the policy's horizon)"""
    chunk_start: int = -1
    """the chunk's first step relative to the latest observation (1 - n_obs_steps)"""
    target: int | None = None
    """the label to reach (default: the first class)"""
    avoid: str = ""
    """labels to avoid, comma-separated, one obstacle each (default: every other class)"""
    group_key: str | None = None
    """validate on whole groups of episodes sharing this column's value (e.g. layout_id);
    default: on whole episodes"""
    val_fraction: float = 0.1
    steps: int = 5000
    batch_size: int = 256
    lr: float = 1e-3
    hidden_dim: int = 256
    n_layers: int = 3
    eval_every: int = 500
    log_every: int = 100
    val_windows: int = 20_000
    patience: int = 10
    seed: int = 0
    num_threads: int = 1
    progress: bool = True
    overwrite: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.horizon <= 1024:
            raise ValueError(f"horizon must be in [1, 1024], got {self.horizon}")
        if not -self.horizon < self.chunk_start <= 0:
            raise ValueError(
                f"chunk_start must be in [{1 - self.horizon}, 0], got {self.chunk_start}"
            )
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in (0, 1), got {self.val_fraction}")


def fit(cmd: FitClassifierCommand) -> dict[str, Any]:
    from ldmg.models.classifier import ClassifierConfig, NoisyChunkClassifier
    from ldmg.training.config import TrainClassifierConfig
    from ldmg.training.data import Split, fixed_indices, obs_range, to_batch
    from ldmg.training.loop import Task, Trainer
    from ldmg.training.metrics import metrics_by_noise

    obs_keys = common.parse_keys(cmd.obs_keys)
    common.check_out(cmd.out, cmd.overwrite)
    extra = [cmd.label_key] + ([cmd.group_key] if cmd.group_key else [])
    data = common.load(cmd.dataset, obs_keys, cmd.action_key, extra)
    label, classes = common.labels(data, cmd.label_key)
    target, avoid = common.conditions(cmd.target, cmd.avoid, classes, cmd.label_key)
    norm = common.check_normalization(data, [*obs_keys, cmd.action_key], cmd.normalization)
    w = common.windows(data, obs_keys, cmd.action_key, norm, cmd.horizon, cmd.chunk_start)
    w.label = label
    train_rows, val_rows, info = common.split_rows(data, cmd.val_fraction, cmd.seed, cmd.group_key)
    split = Split(w.subset(train_rows), w.subset(val_rows), info)
    common.clear_out(cmd.out, cmd.overwrite)  # every input checked: now write

    clf_cfg = ClassifierConfig(
        obs_dim=w.obs.shape[1],
        action_dim=w.action.shape[1],
        horizon=cmd.horizon,
        n_classes=len(classes),
        hidden_dim=cmd.hidden_dim,
        n_layers=cmd.n_layers,
        chunk_start=cmd.chunk_start,
    )
    eval_every = min(cmd.eval_every, cmd.steps)
    cfg = TrainClassifierConfig(
        data=str(cmd.dataset),
        out=str(cmd.out),
        steps=cmd.steps,
        batch_size=cmd.batch_size,
        lr=cmd.lr,
        warmup_steps=min(500, cmd.steps // 10),
        seed=cmd.seed,
        val_fraction=cmd.val_fraction,
        log_every=min(cmd.log_every, eval_every),
        eval_every=eval_every,
        checkpoint_every=(eval_every // min(cmd.log_every, eval_every))
        * min(cmd.log_every, eval_every),
        num_threads=cmd.num_threads,
        progress=cmd.progress,
        classifier=clf_cfg,
        val_windows=cmd.val_windows,
        patience=cmd.patience,
    )
    torch.manual_seed(cmd.seed)
    model = NoisyChunkClassifier(clf_cfg)
    model.obs_normalizer.fit(obs_range(split.train))
    val = to_batch(split.val.gather(fixed_indices(len(split.val), cmd.val_windows, 1234)))

    def step_loss(m: nn.Module, batch: dict, gen: torch.Generator):
        loss, logits = m.compute_loss(batch, gen)
        return loss, {"acc": float((logits.argmax(-1) == batch["label"]).float().mean())}

    def evaluate(m: nn.Module) -> dict[str, float]:
        res = metrics_by_noise(m, val["obs"], val["action"], val["label"], cfg.eval_ks, 1234)
        row: dict[str, float] = {f"acc_k{k}": r["acc"] for k, r in res.items()}
        row["score"] = float(np.mean([r["acc"] for r in res.values()]))
        return row

    task = Task(model, clf_cfg, step_loss, evaluate, select="best")
    before = torch.get_num_threads()
    torch.set_num_threads(cmd.num_threads)
    try:
        summary = Trainer(cfg, task, split.train, info).run()
    finally:
        torch.set_num_threads(before)
    meta = {
        "kind": "classifier",
        "dataset": common.dataset_info(data),
        "label_key": cmd.label_key,
        "classes": classes,
        "target": target,
        "avoid": avoid,
        "obs_keys": obs_keys,
        "obs_dims": [int(data.flat(k).shape[1]) for k in obs_keys],
        "action_key": cmd.action_key,
        "action_dim": int(w.action.shape[1]),
        "normalization": norm,
        "horizon": cmd.horizon,
        "chunk_start": cmd.chunk_start,
        "schedule": {
            "num_train_timesteps": clf_cfg.schedule.num_train_timesteps,
            "beta_schedule": clf_cfg.schedule.beta_schedule,
        },
        "phi": {"kind": None},
        "fit": {"command": PROG, **summary},
    }
    return common.write_scorer(cmd.out, meta, ["model/model.safetensors", "model/config.json"])


def parse(argv: list[str], prog: str = PROG) -> FitClassifierCommand:
    return parse_typed(FitClassifierCommand, argv, prog)


def run(cmd: FitClassifierCommand) -> int:
    existed = Path(cmd.out).exists()
    try:
        meta = fit(cmd)
    except CliError:
        raise
    except BaseException:
        common.clean_on_error(Path(cmd.out), existed)
        raise
    print(json.dumps({k: meta[k] for k in ("kind", "classes", "target", "avoid", "sha256")}))
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg fit classifier``: a user error is one line on stderr and status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
