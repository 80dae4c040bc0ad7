"""Train a LeRobot ``DiffusionPolicy`` on the CubeTouch demonstrations (``lerobot`` extra).

``ldmg cubes train-lerobot --data data/cubes.zarr --out
runs/lerobot_policy``

The policy is LeRobot's own (its UNet, noise scheduler, ``forward`` loss, pre/postprocessor
normalisation, Adam and cosine-warmup presets); the data comes from this project's reader
(:class:`ldmg.benchmarks.cubetouch.data.store.CubeWindows`), cut to LeRobot's alignment: for the
latest observed
step t, observations t-1, t and the action chunk t-1 ... t+14 (``action_offset = 1 -
n_obs_steps``), ``action_is_pad`` marking the copies past either end of the episode.
Observations are the project's policy's state observation split the LeRobot way:
``observation.state`` the agent's xy and ``observation.environment_state`` the four cubes'
xy (both in the env's [-1, 1] frame); min-max normalised with statistics of the training
episodes. An exponential moving average of the weights (the project's policy's schedule,
power 0.75, at most 0.9999) is what gets saved.

The output directory gets ``pretrained_model/`` (``save_pretrained`` of the policy and of
its pre/postprocessor: ``ldmg cubes eval --policy lerobot:OUT/pretrained_model``), rewritten at
every checkpoint, and ``train_log.jsonl`` (loss, lr, step time, val loss). lerobot is
imported only when the command runs.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ldmg.harness.cli import CliError, parse_typed

PROG = "ldmg cubes train-lerobot"
STATE_DIM = 2  # observation.state: the agent's xy; observation.environment_state: the cubes'


@dataclass(frozen=True)
class LeRobotTrainCommand:
    """Train a LeRobot DiffusionPolicy on CubeTouch demonstrations (state observations)."""

    data: Path = Path("data/cubes.zarr")
    """the demonstration store (``ldmg cubes collect``)"""
    out: Path = Path("runs/lerobot_policy")
    """output directory: pretrained_model/ and train_log.jsonl"""
    steps: int = 10_000
    """optimiser steps (the cosine schedule's length)"""
    minutes: float = 60.0
    """wall-clock budget: stop (and save) after this many minutes even if steps remain"""
    batch_size: int = 128
    lr: float = 1e-3
    """peak learning rate (LeRobot's Adam preset otherwise: betas 0.95/0.999, wd 1e-6)"""
    warmup_steps: int = 500
    horizon: int = 16
    n_obs_steps: int = 2
    n_action_steps: int = 14
    """actions executed per chunk (the project's policy's 14, from the current step on)"""
    down_dims: tuple[int, ...] = (32, 64, 128)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 64
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    noise_scheduler_type: str = "DDIM"
    ema: bool = True
    """save an EMA of the weights (power 0.75, max decay 0.9999) instead of the last ones"""
    val_fraction: float = 0.1
    """held-out layouts (the project's split: split_seed 0)"""
    val_windows: int = 2048
    checkpoint_every: int = 1000
    log_every: int = 100
    seed: int = 0
    num_threads: int = 1
    max_episodes: int | None = None
    """use only this many episodes (tests)"""

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "checkpoint_every", "log_every", "num_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.minutes > 0:
            raise ValueError(f"minutes must be > 0, got {self.minutes}")
        if self.noise_scheduler_type not in ("DDPM", "DDIM"):
            raise ValueError(
                f"noise_scheduler_type must be DDPM or DDIM, got {self.noise_scheduler_type!r}"
            )


def lerobot_config(cmd: LeRobotTrainCommand, env_dim: int) -> Any:
    """LeRobot's ``DiffusionConfig`` for CubeTouch state observations."""
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    return DiffusionConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(env_dim,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
        normalization_mapping={
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        },
        n_obs_steps=cmd.n_obs_steps,
        horizon=cmd.horizon,
        n_action_steps=cmd.n_action_steps,
        down_dims=tuple(cmd.down_dims),
        kernel_size=cmd.kernel_size,
        n_groups=cmd.n_groups,
        diffusion_step_embed_dim=cmd.diffusion_step_embed_dim,
        noise_scheduler_type=cmd.noise_scheduler_type,
        num_train_timesteps=cmd.num_train_timesteps,
        num_inference_steps=cmd.num_inference_steps,
        optimizer_lr=cmd.lr,
        scheduler_warmup_steps=cmd.warmup_steps,
        device="cpu",
        push_to_hub=False,
    )


def _stats(x: np.ndarray) -> dict[str, Any]:
    import torch

    x = x.reshape(-1, x.shape[-1]).astype(np.float64)
    return {
        "min": torch.tensor(x.min(0), dtype=torch.float32),
        "max": torch.tensor(x.max(0), dtype=torch.float32),
        "mean": torch.tensor(x.mean(0), dtype=torch.float32),
        "std": torch.tensor(x.std(0), dtype=torch.float32),
    }


def dataset_stats(windows: Any) -> dict[str, dict[str, Any]]:
    """Normalisation statistics over every step of the windows' episodes."""
    ds = windows.dataset
    starts = ds.episode_starts[windows.episodes]
    lengths = ds.episode_lengths[windows.episodes]
    offsets = np.arange(int(lengths.sum())) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    steps = np.repeat(starts, lengths) + offsets
    obs = ds.state_obs()[steps]
    return {
        "observation.state": _stats(obs[:, :STATE_DIM]),
        "observation.environment_state": _stats(obs[:, STATE_DIM:]),
        "action": _stats(ds.action[steps]),
    }


def lerobot_batch(windows: Any, idx: np.ndarray) -> dict[str, Any]:
    """The windows ``idx`` as a LeRobot training batch (not yet normalised)."""
    import torch

    w = windows.gather(idx)
    lengths = windows.dataset.episode_lengths[w["episode"]]
    offsets = np.arange(windows.action_horizon) + windows.action_offset
    t = w["step"][:, None] + offsets[None, :]
    pad = (t < 0) | (t > lengths[:, None] - 1)
    obs = torch.from_numpy(w["obs"])
    return {
        "observation.state": obs[..., :STATE_DIM],
        "observation.environment_state": obs[..., STATE_DIM:],
        "action": torch.from_numpy(w["action"]),
        "action_is_pad": torch.from_numpy(pad),
    }


def train(cmd: LeRobotTrainCommand) -> dict[str, Any]:
    """Train and save; returns the summary written to ``OUT/train_summary.json``."""
    import torch
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors

    from ldmg.benchmarks.cubetouch.data.store import load_split

    torch.set_num_threads(cmd.num_threads)
    t_start = time.perf_counter()
    cpu_start = time.process_time()
    split = load_split(
        str(cmd.data),
        cmd.val_fraction,
        0,
        cmd.n_obs_steps,
        cmd.horizon,
        cmd.max_episodes,
        action_offset=1 - cmd.n_obs_steps,
    )
    env_dim = split.train.dataset.state_obs().shape[1] - STATE_DIM
    cfg = lerobot_config(cmd, env_dim)
    stats = dataset_stats(split.train)
    torch.manual_seed(cmd.seed)
    policy = DiffusionPolicy(cfg)
    policy.train()
    pre, post = make_diffusion_pre_post_processors(cfg, dataset_stats=stats)
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = cfg.get_scheduler_preset().build(optimizer, cmd.steps)
    grad_clip = cfg.get_optimizer_preset().grad_clip_norm
    ema = copy.deepcopy(policy).eval() if cmd.ema else None
    rng = np.random.default_rng(cmd.seed)
    val_idx = np.random.default_rng(1234).choice(
        len(split.val), size=min(cmd.val_windows, len(split.val)), replace=False
    )
    val_batch = pre(lerobot_batch(split.val, val_idx))

    out = Path(cmd.out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "train_log.jsonl"
    log = log_path.open("w")
    print(f"{PROG}: data {split.info}", flush=True)
    n_params = sum(p.numel() for p in policy.parameters())

    @torch.no_grad()
    def val_loss(model: Any) -> float:
        state = torch.get_rng_state()
        torch.manual_seed(1234)
        model.eval()
        loss = float(model.forward(val_batch)[0])
        torch.set_rng_state(state)
        return loss

    def save(step: int) -> None:
        model = ema if ema is not None else policy
        target = out / "pretrained_model"
        model.save_pretrained(target)
        pre.save_pretrained(target)
        post.save_pretrained(target)
        meta = {"step": step, "train_command": asdict(cmd) | {"data": str(cmd.data)}}
        (target / "ldmg_train.json").write_text(json.dumps(meta, indent=2, default=str))

    step, running, t_log = 0, 0.0, time.perf_counter()
    budget_s = cmd.minutes * 60.0
    stopped = "steps"
    while step < cmd.steps:
        if time.perf_counter() - t_start > budget_s:
            stopped = "minutes"
            break
        policy.train()
        batch = pre(lerobot_batch(split.train, rng.integers(len(split.train), size=cmd.batch_size)))
        loss, _ = policy.forward(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), grad_clip)
        optimizer.step()
        scheduler.step()
        step += 1
        if ema is not None:
            decay = min(0.9999, max(0.0, 1.0 - (1.0 + step) ** -0.75))
            with torch.no_grad():
                for pe, p in zip(ema.parameters(), policy.parameters(), strict=True):
                    pe.mul_(decay).add_(p.detach(), alpha=1.0 - decay)
                for be, b in zip(ema.buffers(), policy.buffers(), strict=True):
                    be.copy_(b)
        running += float(loss.detach())
        if step % cmd.log_every == 0 or step == cmd.steps:
            n = cmd.log_every if step % cmd.log_every == 0 else step % cmd.log_every
            now = time.perf_counter()
            row: dict[str, Any] = {
                "step": step,
                "loss": running / n,
                "lr": scheduler.get_last_lr()[0],
                "s_per_step": (now - t_log) / n,
                "wall_s": now - t_start,
            }
            if step % cmd.checkpoint_every == 0 or step == cmd.steps:
                row["val_loss"] = val_loss(policy)
                if ema is not None:
                    row["val_loss_ema"] = val_loss(ema)
                save(step)
            log.write(json.dumps(row) + "\n")
            log.flush()
            print(json.dumps(row), flush=True)
            running, t_log = 0.0, time.perf_counter()
    summary = {
        "steps": step,
        "stopped_by": stopped,
        "val_loss": val_loss(policy),
        "val_loss_ema": val_loss(ema) if ema is not None else None,
        "wall_s": time.perf_counter() - t_start,
        "cpu_s": time.process_time() - cpu_start,
        "n_params": n_params,
        "data": split.info,
        "command": asdict(cmd) | {"data": str(cmd.data), "out": str(cmd.out)},
        "torch_threads": torch.get_num_threads(),
    }
    save(step)
    (out / "train_summary.json").write_text(json.dumps(summary, indent=2, default=str))
    print(json.dumps({k: summary[k] for k in ("steps", "stopped_by", "wall_s", "cpu_s")}))
    return summary


def parse(argv: list[str], prog: str = PROG) -> LeRobotTrainCommand:
    return parse_typed(LeRobotTrainCommand, argv, prog)


def run(cmd: LeRobotTrainCommand) -> int:
    try:
        import lerobot  # noqa: F401
    except ImportError as err:
        raise CliError(
            f"lerobot is not installed ({err}): pip install 'ldmg[lerobot]' (Python >= 3.12)"
        ) from None
    if not Path(cmd.data).exists():
        raise CliError(f"--data: no such store {cmd.data}")
    train(cmd)
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg cubes train-lerobot``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user
    error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
