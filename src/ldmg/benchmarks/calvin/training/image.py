"""Training of the image phi and of h_theta on its latents; phi = an image encoder on rendered
static-camera frames (the paper's formulation, with a
small autoencoder trained here instead of DynaGuide's DINOv2).

- **Frames** (``ldmg calvin frames``): every ``stride``-th step (t = 0, stride, 2 stride, ...
  < T) of each chosen play episode plus its last frame (t = T, ``meta/final_*``), rendered
  from the stored states by :class:`ldmg.benchmarks.calvin.sim.render.StaticRenderer` (no physics
  step) at
  ``size`` x ``size``, written in parts of ``part_size`` episodes (atomic ``.npz`` files; a
  rerun skips finished parts, so the command is resumable).
- **phi** (:class:`CalvinImageEncoder`, kind ``calvin_image_encoder``): the shared
  :class:`ldmg.models.encoder.ConvAutoencoder` trained self-supervised on those frames (pixel
  MSE, no labels; ``ldmg calvin train encoder``), its bottleneck standardised after fitting
  (E ||phi||^2 = 1 on the training frames, :func:`ldmg.models.encoder.standardizer_stats`).
- **h_theta** (``ldmg calvin train dynamics-image``): :class:`~ldmg.models.dynamics.
  LatentDynamics` on the frozen phi's latents: (phi(frame t), noisy chunk of actions t .. t +
  H - 1, k) -> phi(frame min(t + H, T)), noise-augmented as the state path, on the windows
  whose two frames were rendered (t on the stride grid; ``stride`` divides H).
- **Scorer** (:class:`ImagePhi`): the scorer's ``encoder``; renders the policy's latest
  observation and encodes it, once per re-plan (cached on the sampler's ``cond``).

The held-out split is by episode (``split_episodes``, the same for phi and h_theta).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ldmg.benchmarks.calvin.data.frames import load_frames
from ldmg.benchmarks.calvin.data.windows import load_play, window_obs_action
from ldmg.benchmarks.calvin.models.image_phi import (
    CalvinImageEncoder,
    ImageEncoderConfig,
    encode_frames,
    load_encoder,
)
from ldmg.models.config import check_int, from_dict
from ldmg.models.dynamics import DynamicsConfig
from ldmg.training.config import TrainCommon
from ldmg.training.data import FrameWindows, Split

__all__ = [
    "CalvinTrainEncoderConfig",
    "CalvinTrainImageDynamicsConfig",
    "ImageWindows",
    "split_episodes",
    "train_encoder",
    "train_image_dynamics",
]


def split_episodes(n: int, val_fraction: float, split_seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) episode indices of 0..n-1 (sorted), as
    :func:`ldmg.benchmarks.calvin.data.windows.load_split`
    splits them."""
    perm = np.random.default_rng(split_seed).permutation(n)
    n_val = max(1, round(val_fraction * n))
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


# --------------------------------------------------------------------------- training phi


@dataclass(frozen=True)
class CalvinTrainEncoderConfig(TrainCommon):
    """phi's training run on rendered frames (``ldmg calvin frames``): the autoencoder is
    trained on the frames of the training episodes; the kept model has the lowest held-out
    reconstruction MSE (frames of the held-out episodes), its standardiser is then fitted on
    the training frames."""

    data: str = "data/calvin_frames64"
    """the frames directory (``ldmg calvin frames``)"""
    out: str = "runs/calvin_img/encoder"
    """the run directory (checkpoints, metrics.jsonl); one holding a checkpoint is resumed"""
    encoder: ImageEncoderConfig = field(default_factory=ImageEncoderConfig)
    steps: int = 3000
    batch_size: int = 64
    warmup_steps: int = 100
    val_fraction: float = 0.05
    """held-out share of the episodes"""
    use_ema: bool = False
    log_every: int = 50
    eval_every: int = 250
    checkpoint_every: int = 250
    patience: int = 20

    def __post_init__(self) -> None:
        self._validate_common()
        if not isinstance(self.encoder, ImageEncoderConfig):
            raise ValueError(f"encoder must be an ImageEncoderConfig, got {self.encoder!r}")
        check_int("patience", self.patience, 1)

    @classmethod
    def from_dict(cls, data: dict) -> CalvinTrainEncoderConfig:
        data = dict(data)
        data["encoder"] = from_dict(ImageEncoderConfig, data.get("encoder", {}))
        return from_dict(cls, data)


def _frame_split(fr: dict[str, Any], cfg: Any) -> tuple[np.ndarray, np.ndarray]:
    """Masks (train, val) over the frames' rows by episode."""
    n = int(fr["params"]["episodes"])
    if cfg.max_episodes is not None:
        n = min(n, cfg.max_episodes)
    train_eps, val_eps = split_episodes(n, cfg.val_fraction, cfg.split_seed)
    return np.isin(fr["ep"], train_eps), np.isin(fr["ep"], val_eps)


def train_encoder(cfg: CalvinTrainEncoderConfig) -> dict[str, Any]:
    """Train phi; the usable checkpoint is ``OUT/model`` (standardiser fitted)."""
    from safetensors.torch import load_file

    from ldmg.models.io import read_config, save_checkpoint, write_json
    from ldmg.training.loop import Task, Trainer
    from ldmg.training.tasks import torch_threads

    t0 = time.perf_counter()
    fr = load_frames(cfg.data)
    if fr["params"]["size"] != cfg.encoder.image_size:
        raise ValueError(
            f"image_size {cfg.encoder.image_size} != the frames' size {fr['params']['size']}"
        )
    tr, va = _frame_split(fr, cfg)
    x_train, x_val = fr["frames"][tr], fr["frames"][va]
    info = {
        "frames": cfg.data,
        "frames_params": fr["params"],
        "train_frames": int(tr.sum()),
        "val_frames": int(va.sum()),
    }
    mean_img = torch.from_numpy(x_train.astype(np.float32).mean(0) / 255.0)
    val_t = torch.from_numpy(x_val)
    base = float((val_t.float() / 255.0 - mean_img).pow(2).mean())

    with torch_threads(cfg.num_threads):
        torch.manual_seed(cfg.seed)
        model = CalvinImageEncoder(cfg.encoder)

        def step_loss(m: nn.Module, batch: dict, gen: torch.Generator):
            return m.reconstruction_loss(batch["obs"]), {}

        @torch.no_grad()
        def evaluate(m: nn.Module) -> dict[str, float]:
            tot = sum(
                float(m.reconstruction_loss(val_t[s : s + 512])) * len(val_t[s : s + 512])
                for s in range(0, len(val_t), 512)
            )
            mse = tot / max(1, len(val_t))
            return {"val_mse": mse, "val_mse_mean_image": base, "score": -mse}

        extra = {"phi": "image", "render": {"size": cfg.encoder.image_size, "source": "primitives"}}
        task = Task(model, cfg.encoder, step_loss, evaluate, select="best", extra=extra)
        summary = Trainer(cfg, task, FrameWindows(x_train), info).run()
        out = Path(cfg.out)
        model.load_state_dict(load_file(str(out / "model" / "model.safetensors")))
        extra = read_config(out / "model")["extra"]
        model.eval()
        summary["val"] = evaluate(model)
        extra["standardizer"] = model.fit_standardizer(encode_frames(model, x_train, raw=True))
        extra["val_mse"] = summary["val"]["val_mse"]
        extra["val_mse_mean_image"] = base
        save_checkpoint(out / "model", model, cfg.encoder, extra)
    summary.update(
        standardizer=extra["standardizer"],
        data=info,
        total_seconds=round(time.perf_counter() - t0, 1),
    )
    write_json(Path(cfg.out) / "summary.json", summary)
    return summary


# --------------------------------------------------------------------------- training h_theta


class ImageWindows:
    """Training windows of h_theta on the image phi: one per rendered frame at step t < T
    of the chosen episodes; ``obs`` / ``action`` as
    :class:`ldmg.benchmarks.calvin.data.windows.CalvinWindows`
    (the chunk is actions t .. t + H - 1, the last repeated past the end), ``phi_t`` = phi
    of frame t, ``target`` = phi of frame min(t + H, T)."""

    def __init__(
        self,
        play: dict[str, Any],
        fr: dict[str, Any],
        latents: np.ndarray,
        episodes: np.ndarray,
        obs_horizon: int = 2,
        horizon: int = 16,
    ) -> None:
        stride = int(fr["params"]["stride"])
        if horizon % stride:
            raise ValueError(f"the frames' stride {stride} must divide the horizon {horizon}")
        ends = play["ends"]
        starts = np.concatenate([[0], ends[:-1]])
        self.play, self.obs_horizon, self.horizon = play, int(obs_horizon), int(horizon)
        self.latents = np.asarray(latents, np.float32)
        index = {
            (int(e), int(t)): i for i, (e, t) in enumerate(zip(fr["ep"], fr["t"], strict=True))
        }
        keep = np.isin(fr["ep"], episodes)
        ep, t = fr["ep"][keep], fr["t"][keep]
        length = ends[ep] - starts[ep]
        inside = t < length
        self.ep, self.t, self.length = ep[inside], t[inside], length[inside]
        self.start = starts[self.ep]
        self.row = np.array(
            [index[(int(e), int(x))] for e, x in zip(self.ep, self.t, strict=True)], np.int64
        )
        nxt = np.minimum(self.t + self.horizon, self.length)
        self.target_row = np.array(
            [index[(int(e), int(x))] for e, x in zip(self.ep, nxt, strict=True)], np.int64
        )

    def __len__(self) -> int:
        return len(self.ep)

    def gather(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        idx = np.asarray(idx, np.int64)
        t, s, n, ep = self.t[idx], self.start[idx], self.length[idx], self.ep[idx]
        obs, action = window_obs_action(self.play, t, s, n, self.obs_horizon, self.horizon)
        return {
            "obs": obs,
            "action": action,
            "label": self.play["label"][ep],
            "phi_t": self.latents[self.row[idx]],
            "target": self.latents[self.target_row[idx]],
        }


@dataclass(frozen=True)
class CalvinTrainImageDynamicsConfig(TrainCommon):
    """h_theta's training run on the image phi: the frozen ``encoder``'s latents of the
    rendered ``frames`` of the play store ``data`` (see the module doc)."""

    data: str = "data/calvin_play.zarr"
    """the play data store (``ldmg calvin collect``)"""
    frames: str = "data/calvin_frames64"
    """the frames directory (``ldmg calvin frames`` of --data)"""
    encoder: str = "runs/calvin_img/encoder/model"
    """the image phi's checkpoint directory (``ldmg calvin train encoder``)"""
    out: str = "runs/calvin_img/dynamics"
    """the run directory (checkpoints, metrics.jsonl); one holding a checkpoint is resumed"""
    dynamics: DynamicsConfig = field(
        default_factory=lambda: DynamicsConfig(latent_dim=32, action_dim=7, horizon=16)
    )
    steps: int = 8000
    batch_size: int = 256
    warmup_steps: int = 200
    val_fraction: float = 0.05
    """held-out share of the episodes (the same split as the encoder's)"""
    use_ema: bool = False
    log_every: int = 100
    eval_every: int = 500
    checkpoint_every: int = 500
    val_windows: int = 4096
    eval_ks: tuple[int, ...] = (0, 10, 20, 30, 40, 50, 60, 70, 80, 90)
    patience: int = 8

    def __post_init__(self) -> None:
        self._validate_common()
        if not isinstance(self.dynamics, DynamicsConfig):
            raise ValueError(f"dynamics must be a DynamicsConfig, got {self.dynamics!r}")
        self._validate_selection(self.dynamics.schedule.num_train_timesteps)

    @classmethod
    def from_dict(cls, data: dict) -> CalvinTrainImageDynamicsConfig:
        data = dict(data)
        data["dynamics"] = from_dict(DynamicsConfig, data.get("dynamics", {}))
        return from_dict(cls, data)


def image_split(cfg: CalvinTrainImageDynamicsConfig, encoder: CalvinImageEncoder) -> Split:
    play = load_play(cfg.data)
    fr = load_frames(cfg.frames)
    if Path(fr["params"]["data"]) != Path(cfg.data).resolve():
        raise ValueError(f"frames: {cfg.frames} were rendered from {fr['params']['data']}")
    if fr["params"]["size"] != encoder.config.image_size:
        raise ValueError(f"frames: size {fr['params']['size']} != the encoder's image_size")
    latents = encode_frames(encoder, fr["frames"]).numpy()
    n = int(fr["params"]["episodes"])
    if cfg.max_episodes is not None:
        n = min(n, cfg.max_episodes)
    train_eps, val_eps = split_episodes(n, cfg.val_fraction, cfg.split_seed)
    h = cfg.dynamics.horizon
    train = ImageWindows(play, fr, latents, train_eps, 2, h)
    val = ImageWindows(play, fr, latents, val_eps, 2, h)
    info = {
        "data": cfg.data,
        "frames": cfg.frames,
        "frames_params": fr["params"],
        "episodes": n,
        "train_episodes": len(train_eps),
        "val_episodes": len(val_eps),
        "train_windows": len(train),
        "val_windows": len(val),
    }
    return Split(train, val, info)


def train_image_dynamics(cfg: CalvinTrainImageDynamicsConfig) -> dict[str, Any]:
    """Train h_theta on the image phi; returns the run summary."""
    from ldmg.benchmarks.calvin.training.recipes import dynamics_task
    from ldmg.training.loop import Trainer
    from ldmg.training.tasks import torch_threads

    with torch_threads(cfg.num_threads):
        encoder = load_encoder(cfg.encoder)
        if cfg.dynamics.latent_dim != encoder.latent_dim:
            raise ValueError(
                f"latent_dim must be {encoder.latent_dim} (the encoder's), got "
                f"{cfg.dynamics.latent_dim}"
            )
        split = image_split(cfg, encoder)
        extra = {
            "phi": {"kind": "image", "image_size": encoder.config.image_size},
            "encoder": {"path": str(cfg.encoder), "sha256": encoder.checkpoint["sha256"]},
        }
        task = dynamics_task(cfg, split, extra=extra)
        return Trainer(cfg, task, split.train, split.info).run()
