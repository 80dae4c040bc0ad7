"""Training of phi and h_theta on a CubeTouch store, on the shared loop
(:mod:`ldmg.training.loop`: AdamW, warm-up + cosine, JSONL metrics, resumable checkpoints).

    ldmg cubes train-latent encoder --phi image --data data/cubes.zarr
    ldmg cubes train-latent dynamics --encoder
    runs/latent/encoder_image/model \
        --variant path
    ldmg cubes train-latent all --data data/cubes.zarr --ship     #
    everything, in order

Held-out validation uses the classifier's layout split (``split_by_layout`` with the same
``val_fraction`` and ``split_seed``), so every model is scored on layouts it never saw.
See ``docs/latent.md`` for the choices and the measured costs.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from safetensors.torch import load_file
from torch import nn

from ldmg.benchmarks.cubetouch.data.store import CubeDataset, split_by_layout
from ldmg.benchmarks.cubetouch.scorers.latent.encoder import EncoderConfig, ObservationEncoder
from ldmg.benchmarks.cubetouch.scorers.latent.io import (
    LATENT_CHECKPOINTS,
    load_encoder,
    register_kinds,
)
from ldmg.benchmarks.cubetouch.training.latent_config import TrainDynamicsConfig, TrainEncoderConfig
from ldmg.benchmarks.cubetouch.training.latent_data import (
    FrameWindows,
    LatentCache,
    LatentWindows,
    build_latent_cache,
    cache_meta,
    sample_frames,
)
from ldmg.harness.cli import (
    CliError,
    field_flag_prefix,
    legacy_argv,
    option_value,
    parse_typed,
    parse_with_config,
    read_config_arg,
)
from ldmg.models.dynamics import DynamicsConfig, LatentDynamics
from ldmg.models.io import read_config, save_checkpoint, write_json
from ldmg.training.data import fixed_indices
from ldmg.training.loop import Task, Trainer

VAL_SEED = 1234  # the fixed validation draws (as ldmg.benchmarks.cubetouch.training.recipes)


def split_episodes(cfg: Any, ds: CubeDataset) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) episode indices: the layout split of ``ldmg.training`` (same rule for
    ``max_episodes`` as :func:`ldmg.training.data.load_split`)."""
    train, val = split_by_layout(ds, cfg.val_fraction, cfg.split_seed)
    if cfg.max_episodes is not None:
        n_val = max(1, round(cfg.max_episodes * cfg.val_fraction))
        train, val = train[: cfg.max_episodes - n_val], val[:n_val]
    return np.asarray(train, np.int64), np.asarray(val, np.int64)


def _data_info(ds: CubeDataset, train: np.ndarray, val: np.ndarray) -> dict[str, Any]:
    lay = ds.layout_ids
    return {
        "data": ds.path,
        "n_episodes": int(ds.n_episodes),
        "train_episodes": len(train),
        "val_episodes": len(val),
        "train_layouts": len(np.unique(lay[train])),
        "val_layouts": len(np.unique(lay[val])),
    }


@torch.no_grad()
def _raw_latents(model: ObservationEncoder, x: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    return torch.cat([model.raw(x[s : s + chunk]) for s in range(0, len(x), chunk)])


# ----------------------------------------------------------------------------- phi


def encoder_task(
    cfg: TrainEncoderConfig, model: ObservationEncoder, val_images: np.ndarray
) -> Task:
    val = torch.from_numpy(val_images)

    def step_loss(m: nn.Module, batch: dict, gen: torch.Generator):
        return m.reconstruction_loss(batch["obs"]), {}

    @torch.no_grad()
    def evaluate(m: nn.Module) -> dict[str, float]:
        """val_loss (the objective), val_mse (plain, per pixel and channel) and val_mse_fg
        (over the non-white pixels only: is the agent and are the cubes reconstructed?)."""
        sq, sq_fg, n_fg, wloss = 0.0, 0.0, 0.0, 0.0
        for s in range(0, len(val), 1024):
            part = val[s : s + 1024]
            x = part.float() / 255
            err = (m.reconstruct(part) - x).pow(2)
            fg = (x < 0.98).any(dim=1, keepdim=True).expand_as(err)
            sq += float(err.mean()) * len(part)
            sq_fg += float(err[fg].sum())
            n_fg += float(fg.sum())
            wloss += float(m.reconstruction_loss(part)) * len(part)
        n = len(val)
        return {
            "val_loss": wloss / n,
            "val_mse": sq / n,
            "val_mse_fg": sq_fg / max(n_fg, 1.0),
            "score": -wloss / n,
        }

    return Task(model, cfg.encoder, step_loss, evaluate, select="best", extra={"phi": "image"})


def train_encoder(cfg: TrainEncoderConfig, render_workers: int = 1) -> dict[str, Any]:
    """Train (image) or fit (state) phi; the usable checkpoint is ``OUT/model``."""
    register_kinds()
    torch.set_num_threads(cfg.num_threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ds = CubeDataset(cfg.data)
    train_eps, val_eps = split_episodes(cfg, ds)
    info = _data_info(ds, train_eps, val_eps)
    torch.manual_seed(cfg.seed)
    model = ObservationEncoder(cfg.encoder)
    train_states = sample_frames(ds, train_eps, cfg.frames, cfg.seed)
    x_train = model.preprocess(train_states, render_workers)
    t_render = time.perf_counter() - t0
    summary: dict[str, Any] = {}
    if cfg.encoder.phi == "image":
        val_states = sample_frames(ds, val_eps, cfg.val_frames, VAL_SEED)
        x_val = model.preprocess(val_states, render_workers)
        t_render = time.perf_counter() - t0
        task = encoder_task(cfg, model, x_val.numpy())
        summary = Trainer(cfg, task, FrameWindows(x_train.numpy()), info).run()
        model.load_state_dict(load_file(str(out / "model" / "model.safetensors")))
        extra = read_config(out / "model")["extra"]
        model.eval()
        summary["val"] = task.evaluate(model)
    else:
        write_json(out / "config.json", cfg.to_dict())
        extra = {"phi": "state", "data": info, "train_config": cfg.to_dict()}
    t_fit = time.perf_counter()
    extra["standardizer"] = model.fit_standardizer(_raw_latents(model, x_train))
    save_checkpoint(out / "model", model, cfg.encoder, extra)
    summary.update(
        phi=cfg.encoder.phi,
        standardizer=extra["standardizer"],
        render_seconds=round(t_render, 1),
        fit_seconds=round(time.perf_counter() - t_fit, 1),
        total_seconds=round(time.perf_counter() - t0, 1),
        data=info,
    )
    write_json(out / "summary.json", summary)
    return summary


# ----------------------------------------------------------------------------- h_theta


def predict_frames(model: LatentDynamics, z: torch.Tensor, x: torch.Tensor, k: torch.Tensor):
    """h_theta's (B, F, Z) prediction for (B, Z) latents, (B, T_h, 2) chunks and (B,) noise
    levels, in batches of 8192."""
    parts = range(0, len(z), 8192)
    return torch.cat(
        [model.frames(z[s : s + 8192], x[s : s + 8192], k[s : s + 8192]) for s in parts]
    )


def outcome_hits(
    pred: torch.Tensor, cand: torch.Tensor, present: torch.Tensor, label: torch.Tensor
) -> torch.Tensor:
    """(B,) bool: the predicted final latent ``pred[:, -1]`` is nearest (squared distance) to
    the own outcome's touch latent among the (B, 4, Z) candidates ``cand`` present."""
    d = (pred[:, -1:, :] - cand).pow(2).sum(-1).masked_fill(~present, float("inf"))
    return d.argmin(1) == label


@torch.no_grad()
def dynamics_metrics(
    model: LatentDynamics, val: LatentWindows, idx: np.ndarray, ks: tuple[int, ...], seed: int
) -> dict[str, float]:
    """Held-out metrics per noise level k: ``mse_k`` (squared latent error averaged over
    the frames) and ``acc_k``: the share of windows whose predicted final latent is nearer
    to the own demo's touch frame than to those of the layout's other demos."""
    batch = val.gather(idx)
    z = torch.from_numpy(batch["obs"])
    a = torch.from_numpy(np.asarray(batch["action"], np.float32))
    target = val.targets(idx)
    cand, present, label = val.outcome_latents(idx)
    row: dict[str, float] = {}
    for k in ks:
        gen = torch.Generator().manual_seed(seed + int(k))
        kk = torch.full((len(z),), int(k), dtype=torch.long)
        x = a
        if k > 0:
            x = model.noise_scheduler.add_noise(a, torch.randn(a.shape, generator=gen), kk)
        pred = predict_frames(model, z, x, kk)
        row[f"mse_k{k}"] = float((pred - target).pow(2).sum(-1).mean())
        row[f"acc_k{k}"] = float(outcome_hits(pred, cand, present, label).float().mean())
    row["score"] = float(np.mean([row[f"acc_k{k}"] for k in ks]))
    return row


def dynamics_task(
    cfg: TrainDynamicsConfig,
    model: LatentDynamics,
    train: LatentWindows,
    val: LatentWindows,
    extra: dict[str, Any],
) -> Task:
    val_idx = fixed_indices(len(val), cfg.val_windows, VAL_SEED)

    def step_loss(m: nn.Module, batch: dict, gen: torch.Generator):
        target = train.targets(batch["label"].numpy())
        return m.compute_loss(batch["obs"], batch["action"], target, gen)

    def evaluate(m: nn.Module) -> dict[str, float]:
        return dynamics_metrics(m, val, val_idx, cfg.eval_ks, VAL_SEED)

    return Task(model, cfg.dynamics, step_loss, evaluate, select="best", extra=extra)


def load_or_build_cache(
    path: Path,
    ds: CubeDataset,
    episodes: np.ndarray,
    encoder: ObservationEncoder,
    stride: int,
    progress: bool,
    render_workers: int,
) -> tuple[LatentCache, float]:
    """The latent cache at ``path`` if it matches (data, episodes, stride, encoder), else a
    new one (saved there). Returns it and the seconds spent building (0 when reused)."""
    meta = cache_meta(ds, episodes, stride, encoder.checkpoint["sha256"])
    if path.is_file() and path.with_suffix(".json").is_file():
        cache = LatentCache.load(path)
        if cache.matches(meta):
            return cache, 0.0
        print(f"{path} was built for other data or another encoder; rebuilding", flush=True)
    t0 = time.perf_counter()
    cache = build_latent_cache(
        ds, episodes, encoder, stride, progress=progress, workers=render_workers
    )
    cache.save(path)
    return cache, time.perf_counter() - t0


def train_dynamics(cfg: TrainDynamicsConfig, render_workers: int = 1) -> dict[str, Any]:
    """Cache the latents (once) and train h_theta; the usable checkpoint is ``OUT/model``."""
    register_kinds()
    torch.set_num_threads(cfg.num_threads)
    t0 = time.perf_counter()
    encoder = load_encoder(cfg.encoder)
    if encoder.latent_dim != cfg.dynamics.latent_dim:
        raise ValueError(
            f"dynamics.latent_dim is {cfg.dynamics.latent_dim} but the encoder's latent has "
            f"{encoder.latent_dim} dimensions"
        )
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ds = CubeDataset(cfg.data)
    train_eps, val_eps = split_episodes(cfg, ds)
    episodes = np.concatenate([train_eps, val_eps])
    cache_path = Path(cfg.latent_cache) if cfg.latent_cache else out / "latents.safetensors"
    cache, t_cache = load_or_build_cache(
        cache_path, ds, episodes, encoder, cfg.stride, cfg.progress, render_workers
    )
    kw = {"horizon": cfg.dynamics.horizon, "n_frames": cfg.dynamics.n_frames}
    train = LatentWindows(cache, ds, np.arange(len(train_eps)), **kw)
    val = LatentWindows(cache, ds, np.arange(len(train_eps), len(episodes)), **kw)
    info = _data_info(ds, train_eps, val_eps)
    info.update(train_windows=len(train), val_windows=len(val), stride=cfg.stride)
    info["exact_touch_fraction"] = cache.meta.get("exact_touch_fraction")
    torch.manual_seed(cfg.seed)
    model = LatentDynamics(cfg.dynamics)
    extra = {
        "variant": cfg.dynamics.variant,
        "phi": encoder.config.phi,
        "encoder": {"path": str(cfg.encoder), "sha256": encoder.checkpoint["sha256"]},
        "latent_cache": {k: v for k, v in cache.meta.items() if k != "data"},
    }
    summary = Trainer(cfg, dynamics_task(cfg, model, train, val, extra), train, info).run()
    summary.update(
        variant=cfg.dynamics.variant,
        phi=encoder.config.phi,
        cache_seconds=round(t_cache, 1),
        total_seconds=round(time.perf_counter() - t0, 1),
    )
    rows = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    val_rows = [r for r in rows if r["split"] == "val"]
    if val_rows:
        best = max(val_rows, key=lambda r: r["score"])
        summary["best_val"] = {k: v for k, v in best.items() if k not in ("split",)}
    write_json(out / "summary.json", summary)
    return summary


# ----------------------------------------------------------------------------- the pipeline


def ship(run_model: Path, name: str) -> Path:
    """Copy a run's ``model/`` checkpoint to ``ldmg/assets/checkpoints/latent/NAME``."""
    dest = LATENT_CHECKPOINTS / name
    if dest.exists():
        shutil.rmtree(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(run_model, dest)
    return dest


# Per-phi h_theta settings of the shipped models. The image latent needs more capacity and
# more data than the state latent: at 256 x 3 on 12,000 episodes its held-out outcome
# accuracy stayed at 0.755 (endpoint), at 512 x 4 on the same data it overfitted (0.769);
# 512 x 4 on 40,000 episodes is what passed the 80% check (TRAINING.md).
PHI_DYNAMICS: dict[str, dict[str, Any]] = {
    "state": {"model": {}, "max_episodes": 12_000},
    "image": {"model": {"hidden_dim": 512, "n_layers": 4}, "max_episodes": 40_000},
}


def run_all(
    data: str,
    root: str = "runs/latent",
    phis: tuple[str, ...] = ("state", "image"),
    variants: tuple[str, ...] = ("endpoint", "path"),
    encoder_overrides: dict[str, Any] | None = None,
    dynamics_overrides: dict[str, Any] | None = None,
    num_threads: int = 2,
    render_workers: int = 2,
    progress: bool = True,
    do_ship: bool = False,
) -> dict[str, Any]:
    """Every encoder, then every dynamics model, timed; ``root/timing.json`` records it."""
    root_p = Path(root)
    timing: dict[str, Any] = {}
    t_all = time.perf_counter()
    common = {"data": data, "num_threads": num_threads, "progress": progress}
    for phi in phis:
        enc_cfg = EncoderConfig(phi=phi, latent_dim=32 if phi == "image" else 10)
        over = dict(encoder_overrides or {})
        cfg = TrainEncoderConfig(out=str(root_p / f"encoder_{phi}"), encoder=enc_cfg, **common)
        cfg = dataclasses.replace(cfg, **over)
        t = time.perf_counter()
        train_encoder(cfg, render_workers)
        timing[f"encoder_{phi}"] = round(time.perf_counter() - t, 1)
        print(f"encoder_{phi}: {timing[f'encoder_{phi}']} s", flush=True)
    for phi in phis:
        enc_dir = root_p / f"encoder_{phi}" / "model"
        latent_dim = load_encoder(enc_dir).latent_dim
        for variant in variants:
            name = f"dynamics_{phi}_{variant}"
            preset = PHI_DYNAMICS[phi]
            dyn = DynamicsConfig(
                latent_dim=latent_dim,
                n_frames=1 if variant == "endpoint" else 4,
                **preset["model"],
            )
            cfg = TrainDynamicsConfig(
                out=str(root_p / name),
                encoder=str(enc_dir),
                dynamics=dyn,
                max_episodes=preset["max_episodes"],
                **common,
            )
            cfg = dataclasses.replace(cfg, **(dynamics_overrides or {}))
            if not cfg.latent_cache:  # one cache per (phi, episodes), shared by the variants
                n_eps = "all" if cfg.max_episodes is None else f"{cfg.max_episodes}"
                cache = root_p / f"cache_{phi}_{n_eps}.safetensors"
                cfg = dataclasses.replace(cfg, latent_cache=str(cache))
            t = time.perf_counter()
            s = train_dynamics(cfg, render_workers)
            timing[name] = round(time.perf_counter() - t, 1)
            acc = s.get("best_val", {}).get("acc_k0")
            print(f"{name}: {timing[name]} s, held-out acc_k0 {acc}", flush=True)
    timing["total"] = round(time.perf_counter() - t_all, 1)
    write_json(root_p / "timing.json", timing)
    if do_ship:
        for phi in phis:
            ship(root_p / f"encoder_{phi}" / "model", f"encoder_{phi}")
            for variant in variants:
                ship(root_p / f"dynamics_{phi}_{variant}" / "model", f"dynamics_{phi}_{variant}")
    return timing


# ----------------------------------------------------------------------------- command line


PROG = "ldmg cubes train-latent"
_ALIASES = {"--threads": "--num-threads", "--no-ema": "--no-use-ema", "--no-k": "--no-use-k"}


@dataclass(frozen=True)
class EncoderCommand:
    """Train (image) or fit (state) the encoder phi. The flags are the fields of
    TrainEncoderConfig and its EncoderConfig; --phi P also sets --out runs/latent/encoder_P
    (and, for state, --latent-dim 10) unless given. --config FILE.json starts from a
    training config; flags given as well override it."""

    train: TrainEncoderConfig = field(default_factory=TrainEncoderConfig)
    render_workers: int = 2
    """render processes"""
    resume: bool = False
    """fail unless --out holds a checkpoint"""
    config: Path | None = None
    """a training config JSON to start from (a run's config.json)"""


@dataclass(frozen=True)
class DynamicsCommand:
    """Train the latent dynamics model h_theta. The flags are the fields of
    TrainDynamicsConfig and its DynamicsConfig; without --config the shipped settings of the
    encoder's phi are the defaults (and --out runs/latent/dynamics_PHI_VARIANT). --config
    FILE.json starts from a training config; flags given as well override it."""

    train: TrainDynamicsConfig = field(default_factory=TrainDynamicsConfig)
    variant: Literal["endpoint", "path"] | None = None
    """endpoint (--n-frames 1) or path (--n-frames --path-frames)"""
    path_frames: int | None = None
    """F of the path variant (4)"""
    render_workers: int = 2
    """render processes"""
    resume: bool = False
    """fail unless --out holds a checkpoint"""
    config: Path | None = None
    """a training config JSON to start from (a run's config.json)"""


@dataclass(frozen=True)
class AllCommand:
    """Both encoders and all four dynamics models, in order, timed. --config FILE.json
    supplies any option."""

    data: str = "data/cubes.zarr"
    root: str = "runs/latent"
    phis: str = "state,image"
    """comma-separated encoders"""
    variants: str = "endpoint,path"
    """comma-separated dynamics variants"""
    encoder_steps: int | None = None
    dynamics_steps: int | None = None
    max_episodes: int | None = None
    """dynamics episodes cached"""
    threads: int = 2
    """torch threads"""
    render_workers: int = 2
    """render processes"""
    ship: bool = False
    """copy the models into ldmg/assets"""
    progress: bool = True
    """show progress bars"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        for text, allowed, what in (
            (self.phis, ("state", "image"), "phis"),
            (self.variants, ("endpoint", "path"), "variants"),
        ):
            items = [x for x in str(text).split(",") if x]
            if not items or set(items) - set(allowed):
                raise ValueError(
                    f"{what} must be a comma-separated subset of {allowed}, got {text!r}"
                )


def _training_base(cfg_cls: type, argv: list[str]) -> tuple[Any, bool]:
    data, path = read_config_arg(argv)
    if path is None:
        return cfg_cls(), False
    try:
        return cfg_cls.from_dict(data), True
    except (TypeError, ValueError) as err:
        raise CliError(f"--config {path}: {err}") from None


def _replace(obj: Any, **changes: Any) -> Any:
    """``dataclasses.replace``; a config's ValueError is a one-line error naming its flag."""
    try:
        return dataclasses.replace(obj, **changes)
    except ValueError as err:
        raise CliError(field_flag_prefix(str(err))) from None


def _encoder_base(argv: list[str]) -> TrainEncoderConfig:
    base, _ = _training_base(TrainEncoderConfig, argv)
    phi = option_value(argv, "--phi")
    if phi in ("image", "state"):
        latent = 10 if phi == "state" else base.encoder.latent_dim
        enc = _replace(base.encoder, phi=phi, latent_dim=latent)
        base = _replace(base, encoder=enc, out=f"runs/latent/encoder_{phi}")
    return base


def _dynamics_base(argv: list[str]) -> tuple[TrainDynamicsConfig, bool, str]:
    base, from_file = _training_base(TrainDynamicsConfig, argv)
    model: dict[str, Any] = {}
    variant, frames = option_value(argv, "--variant"), option_value(argv, "--path-frames")
    if variant is not None or frames is not None:
        try:
            path = variant == "path" or (variant is None and int(frames or 0))
            model["n_frames"] = int(frames or 4) if path else 1
        except ValueError:
            pass  # tyro names the bad --path-frames
    enc = option_value(argv, "--encoder") or base.encoder
    phi = "image"
    if (Path(enc) / "config.json").is_file():
        enc_cfg = read_config(enc)["config"]
        model["latent_dim"], phi = enc_cfg["latent_dim"], enc_cfg["phi"]
    top: dict[str, Any] = {}
    if not from_file:  # the shipped settings of this phi unless given
        model = {**PHI_DYNAMICS[phi]["model"], **model}
        top["max_episodes"] = PHI_DYNAMICS[phi]["max_episodes"]
    if model:
        top["dynamics"] = _replace(base.dynamics, **model)
    return _replace(base, **top), from_file, phi


def parse(argv: list[str], prog: str = PROG) -> EncoderCommand | DynamicsCommand | AllCommand:
    """``encoder``, ``dynamics`` or ``all`` (the first word) and its options."""
    if not argv or argv[0] in ("-h", "--help"):
        print(f"usage: {prog} {{encoder,dynamics,all}} [--help] [FLAGS]\n\n{__doc__}")
        raise SystemExit(0 if argv else 2)
    what, rest = argv[0], argv[1:]
    prog = f"{prog} {what}"
    if what == "all":
        return parse_with_config(AllCommand, rest, prog)
    rest = legacy_argv(rest, _ALIASES, ("--eval-ks",))
    if what == "encoder":
        return parse_typed(EncoderCommand, rest, prog, EncoderCommand(train=_encoder_base(rest)))
    if what != "dynamics":
        raise CliError(f"choose encoder, dynamics or all, got {what!r}")
    base, from_file, phi = _dynamics_base(rest)
    cmd = parse_typed(DynamicsCommand, rest, prog, DynamicsCommand(train=base))
    if option_value(rest, "--out") is None and not from_file:  # one run directory per model
        out = f"runs/latent/dynamics_{phi}_{cmd.train.dynamics.variant}"
        cmd = dataclasses.replace(cmd, train=dataclasses.replace(cmd.train, out=out))
    return cmd


def build_config(argv: list[str]) -> TrainEncoderConfig | TrainDynamicsConfig:
    """The training config ``ldmg cubes train-latent ARGV`` runs."""
    return parse(argv).train


def run(cmd: EncoderCommand | DynamicsCommand | AllCommand) -> int:
    if isinstance(cmd, AllCommand):
        over_e = {"steps": cmd.encoder_steps} if cmd.encoder_steps else {}
        over_d = {"steps": cmd.dynamics_steps} if cmd.dynamics_steps else {}
        if cmd.max_episodes:
            over_d["max_episodes"] = cmd.max_episodes
        result = run_all(
            cmd.data,
            cmd.root,
            tuple(p for p in cmd.phis.split(",") if p),
            tuple(v for v in cmd.variants.split(",") if v),
            over_e,
            over_d,
            cmd.threads,
            cmd.render_workers,
            cmd.progress,
            cmd.ship,
        )
    else:
        cfg = cmd.train
        if cmd.resume and not (Path(cfg.out) / "state" / "train_state.json").exists():
            raise CliError(f"--resume but {cfg.out} has no checkpoint")
        train = train_encoder if isinstance(cmd, EncoderCommand) else train_dynamics
        result = train(cfg, cmd.render_workers)
    print(json.dumps(result, indent=2, sort_keys=True, default=str))
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg cubes train-latent``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user
    error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
