"""phi = an image encoder on rendered static-camera frames (the paper's formulation, with a
small autoencoder trained here instead of DynaGuide's DINOv2).

- **Frames** (``ldmg calvin frames``): every ``stride``-th step (t = 0, stride, 2 stride, ...
  < T) of each chosen play episode plus its last frame (t = T, ``meta/final_*``), rendered
  from the stored states by :class:`ldmg.calvin.render.StaticRenderer` (no physics step) at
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

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ldmg.calvin.data import load_play, window_obs_action
from ldmg.harness.cli import CliError, parse_typed
from ldmg.models.config import check_choice, check_int, from_dict
from ldmg.models.dynamics import DynamicsConfig
from ldmg.models.encoder import ConvAutoencoder, StandardizedLatent, check_image_size
from ldmg.models.io import load_checkpoint, register_model_kind
from ldmg.training.config import TrainCommon
from ldmg.training.data import FrameWindows, Split

__all__ = [
    "ENCODER_KIND",
    "CalvinImageEncoder",
    "CalvinTrainEncoderConfig",
    "CalvinTrainImageDynamicsConfig",
    "FramesConfig",
    "ImageEncoderConfig",
    "ImagePhi",
    "ImageWindows",
    "encode_frames",
    "load_encoder",
    "load_frames",
    "render_frames",
    "split_episodes",
    "train_encoder",
    "train_image_dynamics",
]

ENCODER_KIND = "calvin_image_encoder"


# --------------------------------------------------------------------------- the encoder


@dataclass(frozen=True)
class ImageEncoderConfig:
    """phi's architecture: image_size (the render size, a power of two in 16..128),
    latent_dim Z, width (channels of the first conv stage, doubling to at most 4 x width)."""

    image_size: int = 64
    latent_dim: int = 32
    width: int = 16

    def __post_init__(self) -> None:
        check_image_size("image_size", self.image_size)
        check_int("latent_dim", self.latent_dim, 1, 4096)
        check_int("width", self.width, 4, 512)


class CalvinImageEncoder(StandardizedLatent):
    """phi: frames (B, 3, S, S) uint8 (or float in [0, 255]) -> standardised latents (B, Z)."""

    def __init__(self, config: ImageEncoderConfig | None = None) -> None:
        config = config or ImageEncoderConfig()
        super().__init__(config.latent_dim)
        self.config = config
        self.autoencoder = ConvAutoencoder(config.image_size, config.latent_dim, config.width)

    def raw(self, images: Tensor) -> Tensor:
        return self.autoencoder.encode(images.float() / 255.0)

    def reconstruction_loss(self, images: Tensor) -> Tensor:
        """Plain pixel MSE (per pixel and channel) of the reconstruction, images in [0, 255]."""
        x = images.float() / 255.0
        return (self.autoencoder.reconstruct(x) - x).pow(2).mean()


register_model_kind(ENCODER_KIND, ImageEncoderConfig, CalvinImageEncoder)


def load_encoder(directory: str | Path) -> CalvinImageEncoder:
    """An eval-mode, frozen image phi; refuses one whose standardiser was never fitted."""
    model = load_checkpoint(directory, ENCODER_KIND)
    if not model.checkpoint["extra"].get("standardizer"):
        raise ValueError(f"{directory}: the encoder's standardiser was not fitted (use model/)")
    return model


@torch.no_grad()
def encode_frames(encoder: nn.Module, frames: np.ndarray, raw: bool = False, batch: int = 1024):
    """phi (or the raw latent) of uint8 frames (N, 3, S, S) -> (N, Z) float32 tensor."""
    out = []
    for s in range(0, len(frames), batch):
        x = torch.from_numpy(np.ascontiguousarray(frames[s : s + batch]))
        out.append(encoder.raw(x) if raw else encoder(x))
    return torch.cat(out) if out else torch.zeros(0, encoder.latent_dim)


# --------------------------------------------------------------------------- the scorer's phi

_RENDERERS: dict[tuple[int, str, str | None], Any] = {}


def renderer_for(size: int, source: str = "primitives", data_dir: str | None = None) -> Any:
    """This process's :class:`~ldmg.calvin.render.StaticRenderer` for a size and source."""
    from ldmg.calvin.render import StaticRenderer

    key = (int(size), source, data_dir)
    if key not in _RENDERERS:
        _RENDERERS[key] = StaticRenderer(size, source, data_dir)
    return _RENDERERS[key]


class ImagePhi:
    """The scorer's ``encoder`` for the image phi: z_t = phi(render(o_t)) of the policy's
    latest observation (``cond["obs"][:, -1]``, (B, 21)). The sampler passes the same
    ``cond`` to every denoiser call of one re-plan, so the frames are rendered once per
    re-plan (cached on that object). ``frames`` and ``render_s`` count the work."""

    def __init__(self, encoder: nn.Module, renderer: Any) -> None:
        if renderer.size != encoder.config.image_size:
            raise ValueError(
                f"renderer size {renderer.size} != the encoder's image_size "
                f"{encoder.config.image_size}"
            )
        self.encoder, self.renderer = encoder, renderer
        self._cond: Any = None
        self._z: Tensor | None = None
        self.frames = 0
        self.render_s = 0.0

    def __call__(self, cond: Any) -> Tensor:
        if cond is self._cond and self._z is not None:
            return self._z
        obs = cond["obs"] if isinstance(cond, dict) else cond
        last = torch.as_tensor(obs)[:, -1].detach().cpu().double().numpy()
        c0 = time.process_time()
        frames = self.renderer.render_obs(last)
        self.render_s += time.process_time() - c0
        self.frames += len(frames)
        with torch.no_grad():
            z = self.encoder(torch.from_numpy(frames)).to(torch.as_tensor(obs).device)
        self._cond, self._z = cond, z
        return z


# --------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class FramesConfig:
    """Render static-camera frames of play data for the image phi (every --stride-th step of
    each episode plus its last frame; resumable by parts)."""

    data: Path = Path("data/calvin_play.zarr")
    """the play data store (``ldmg calvin collect``)"""
    out: Path = Path("data/calvin_frames64")
    """the frames directory (parts, manifest.json)"""
    size: int = 64
    """render size (pixels, square; a power of two 16..128, the encoder's image_size)"""
    stride: int = 8
    """render steps 0, stride, 2 stride, ... of each episode (must divide the chunk
    horizon 16) and the episode's last frame"""
    episodes: int | None = None
    """render the first N episodes (None: all)"""
    part_size: int = 50
    """episodes per part file"""
    progress: bool = True
    """print a line per finished part"""

    def __post_init__(self) -> None:
        check_image_size("size", self.size)
        check_choice("stride", self.stride, (1, 2, 4, 8, 16))
        if self.episodes is not None:
            check_int("episodes", self.episodes, 2)
        check_int("part_size", self.part_size, 1, 100_000)

    def params(self, n_episodes: int) -> dict[str, Any]:
        return {
            "size": self.size,
            "stride": self.stride,
            "episodes": n_episodes,
            "part_size": self.part_size,
            "data": str(Path(self.data).resolve()),
        }


def _frame_rows(ends: np.ndarray, episodes: np.ndarray, stride: int):
    """(ep, t, step row or -1 for the final frame) of the frames of ``episodes``."""
    starts = np.concatenate([[0], ends[:-1]])
    ep, t, row = [], [], []
    for e in episodes.tolist():
        n = int(ends[e] - starts[e])
        ts = np.arange(0, n, stride)
        ep += [e] * (len(ts) + 1)
        t += [*ts.tolist(), n]
        row += [*(starts[e] + ts).tolist(), -1]
    return np.array(ep, np.int64), np.array(t, np.int64), np.array(row, np.int64)


def render_frames(cfg: FramesConfig) -> dict[str, Any]:
    """Render the frames of ``cfg`` into ``cfg.out`` (see the module doc); returns a summary
    with the CPU seconds per frame."""
    from ldmg.calvin.render import StaticRenderer
    from ldmg.harness.shards import read_replay_store

    st = read_replay_store(cfg.data)
    data, meta = st["data"], st["meta"]
    ends = np.asarray(meta["episode_ends"], np.int64)
    n = len(ends) if cfg.episodes is None else min(cfg.episodes, len(ends))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    params = cfg.params(n)
    man = out / "manifest.json"
    if man.exists() and json.loads(man.read_text()) != params:
        raise FileExistsError(f"{out} holds frames made with other options; use another --out")
    man.write_text(json.dumps(params, indent=1) + "\n")
    robot = np.asarray(data["robot_obs"], np.float64)
    scene = np.asarray(data["scene_obs"], np.float64)
    f_robot = np.asarray(meta["final_robot_obs"], np.float64)
    f_scene = np.asarray(meta["final_scene_obs"], np.float64)
    renderer = None
    cpu, frames_done, t0 = 0.0, 0, time.time()
    n_parts = -(-n // cfg.part_size)
    for p_i in range(n_parts):
        path = out / f"part{p_i:04d}.npz"
        if path.exists():
            continue
        if renderer is None:
            renderer = StaticRenderer(cfg.size)
        eps = np.arange(p_i * cfg.part_size, min(n, (p_i + 1) * cfg.part_size))
        ep, t, row = _frame_rows(ends, eps, cfg.stride)
        r = np.where(row[:, None] >= 0, robot[np.maximum(row, 0)], f_robot[ep])
        s = np.where(row[:, None] >= 0, scene[np.maximum(row, 0)], f_scene[ep])
        c0 = time.process_time()
        frames = renderer.render(r, s)
        cpu += time.process_time() - c0
        frames_done += len(frames)
        tmp = out / f"part{p_i:04d}.tmp.npz"
        np.savez(tmp, ep=ep, t=t, frames=frames)
        os.replace(tmp, path)
        if cfg.progress:
            print(
                f"part {p_i + 1}/{n_parts}: {len(frames)} frames, "
                f"{1000 * cpu / max(1, frames_done):.1f} CPU ms/frame, {time.time() - t0:.0f} s",
                flush=True,
            )
    if renderer is not None:
        renderer.close()
    summary = {
        **params,
        "frames_this_call": frames_done,
        "cpu_s_this_call": round(cpu, 1),
        "cpu_ms_per_frame": round(1000 * cpu / max(1, frames_done), 2),
        "wall_s_this_call": round(time.time() - t0, 1),
        "loadavg": os.getloadavg(),
    }
    (out / f"summary_{int(time.time())}.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def load_frames(directory: str | Path) -> dict[str, Any]:
    """Every part of a frames directory: ``ep`` (N,), ``t`` (N,), ``frames`` (N, 3, S, S)
    uint8, ``params`` (the manifest). Raises if a part is missing."""
    d = Path(directory)
    man = d / "manifest.json"
    if not man.is_file():
        raise FileNotFoundError(f"no frames at {d} (run `ldmg calvin frames`)")
    params = json.loads(man.read_text())
    n_parts = -(-params["episodes"] // params["part_size"])
    parts = []
    for p_i in range(n_parts):
        path = d / f"part{p_i:04d}.npz"
        if not path.exists():
            raise FileNotFoundError(f"{path} missing (rerun `ldmg calvin frames` to finish)")
        with np.load(path) as z:
            parts.append({k: z[k] for k in ("ep", "t", "frames")})
    return {
        "ep": np.concatenate([p["ep"] for p in parts]),
        "t": np.concatenate([p["t"] for p in parts]),
        "frames": np.concatenate([p["frames"] for p in parts]),
        "params": params,
    }


def split_episodes(n: int, val_fraction: float, split_seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) episode indices of 0..n-1 (sorted), as :func:`ldmg.calvin.data.load_split`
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
    of the chosen episodes; ``obs`` / ``action`` as :class:`ldmg.calvin.data.CalvinWindows`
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
    from ldmg.calvin.train import dynamics_task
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


# --------------------------------------------------------------------------- the frames command


def parse(argv: list[str], prog: str = "ldmg calvin frames") -> FramesConfig:
    return parse_typed(FramesConfig, argv, prog)


def main(cfg: FramesConfig) -> int:
    try:
        res = render_frames(cfg)
    except (FileExistsError, FileNotFoundError) as exc:
        raise CliError(str(exc)) from None
    print(json.dumps(res, default=str))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(parse(sys.argv[1:])))
