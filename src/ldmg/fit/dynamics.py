"""``ldmg fit dynamics``: h_theta (and phi) fit on a LeRobotDataset.

    ldmg fit dynamics --dataset DIR --phi state --label-key outcome --out runs/scorer_dyn
    ldmg fit dynamics --dataset DIR --phi image --image-key observation.images.top --out ...
    ldmg fit dynamics --dataset DIR --phi policy --policy OUT/checkpoints/last/pretrained_model ...
    ldmg fit dynamics --dataset DIR --phi state --positive-frames 0:-1,4:-1 \
        --avoid-frames 1:-1 --avoid-frames 2:-1 --out ...

z_t = phi(o_t), standardised (E ||phi||^2 = 1 on the training frames):

- ``--phi state``: the named state features (``--obs-keys``), normalised as the policy's
  preprocessor does (the dataset's stats); nothing trained;
- ``--phi image``: the project's convolutional autoencoder (:class:`ldmg.models.encoder.
  ConvAutoencoder`), trained here on the dataset's ``--image-key`` frames (pixel
  reconstruction, no labels, ``--phi-steps``);
- ``--phi policy``: the frozen observation encoder of a LeRobot DiffusionPolicy checkpoint
  (``--policy DIR``): one observation step of its global conditioning (normalised state,
  image features, environment state), as its UNet sees it.

h_theta (:class:`ldmg.models.dynamics.LatentDynamics`, noise level k an input) maps
(z_t, noisy normalised chunk, k) to the latent of the episode's final frame, trained by the
shared loop (MSE; the best held-out MSE is kept). Conditions (stored as latents): by outcome
label (``--label-key``: per class the final frames of its episodes, ``--n-conditions`` of
them; ``--target`` / ``--avoid`` the default sets), or by (episode, frame)
(``--positive-frames``, one ``--avoid-frames`` per obstacle; a negative frame counts from
the episode's end). The directory ``--out`` is a scorer directory
(``ldmg.integrations.lerobot.load_scorer``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
import tyro
from torch import nn

from ldmg.fit import common
from ldmg.harness.cli import CliError, parse_typed
from ldmg.training.config import TrainCommon

PROG = "ldmg fit dynamics"


@dataclass(frozen=True)
class FitDynamicsCommand:
    """Fit h_theta (and phi) on a LeRobotDataset; --out is a scorer."""

    dataset: Path
    """the LeRobotDataset root directory (local; nothing is downloaded)"""
    out: Path
    """the scorer directory to write"""
    phi: Literal["state", "image", "policy"] = "state"
    """the latent: named state features, the autoencoder on images, or a LeRobot policy's
    observation encoder"""
    obs_keys: str = "observation.state,observation.environment_state"
    """--phi state: the state columns (comma-separated)"""
    image_key: str = "observation.images.top"
    """--phi image: the camera column"""
    policy: Path | None = None
    """--phi policy: a LeRobot DiffusionPolicy checkpoint directory"""
    label_key: str | None = None
    """the outcome column: conditions by label"""
    target: int | None = None
    """the label to reach (default: the first class)"""
    avoid: str = ""
    """labels to avoid, comma-separated, one obstacle each (default: every other class)"""
    positive_frames: str = ""
    """conditions by frame: EPISODE:FRAME,... to reach"""
    avoid_frames: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """EPISODE:FRAME,... to avoid; repeat once per obstacle"""
    n_conditions: int = 20
    """frames per label kept as its condition latents"""
    sigma: float = 0.1
    """sigma of eq. 1 in the standardised latent"""
    action_key: str = "action"
    normalization: Literal["min_max", "mean_std", "identity"] = "min_max"
    horizon: int = 16
    chunk_start: int = -1
    latent_dim: int = 32
    """--phi image: Z"""
    phi_steps: int = 2000
    """--phi image: autoencoder steps"""
    group_key: str | None = None
    val_fraction: float = 0.1
    steps: int = 5000
    batch_size: int = 256
    lr: float = 1e-3
    hidden_dim: int = 256
    eval_every: int = 500
    log_every: int = 100
    seed: int = 0
    num_threads: int = 1
    progress: bool = True
    overwrite: bool = False

    def __post_init__(self) -> None:
        if not -self.horizon < self.chunk_start <= 0:
            raise ValueError(
                f"chunk_start must be in [{1 - self.horizon}, 0], got {self.chunk_start}"
            )
        if not self.sigma > 0:
            raise ValueError(f"sigma must be > 0, got {self.sigma}")
        if self.n_conditions < 1:
            raise ValueError(f"n_conditions must be >= 1, got {self.n_conditions}")
        if self.phi == "policy" and self.policy is None:
            raise ValueError("policy must be given with --phi policy (a LeRobot checkpoint)")


@dataclass(frozen=True)
class FitTrainConfig(TrainCommon):
    """The shared loop's config for the models ``ldmg fit`` trains (``model`` recorded)."""

    use_ema: bool = False
    patience: int = 10
    model: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._validate_common()


def train_config(cmd: FitDynamicsCommand, out: Path, steps: int, model: dict) -> FitTrainConfig:
    eval_every = min(cmd.eval_every, steps)
    log_every = min(cmd.log_every, eval_every)
    return FitTrainConfig(
        data=str(cmd.dataset),
        out=str(out),
        steps=steps,
        batch_size=cmd.batch_size,
        lr=cmd.lr,
        warmup_steps=min(500, steps // 10),
        seed=cmd.seed,
        val_fraction=cmd.val_fraction,
        log_every=log_every,
        eval_every=eval_every,
        checkpoint_every=(eval_every // log_every) * log_every,
        num_threads=cmd.num_threads,
        progress=cmd.progress,
        model=model,
    )


class _Frames:
    """Images (N, 3, S, S) uint8 as loop windows for the autoencoder."""

    def __init__(self, images: np.ndarray, rows: np.ndarray) -> None:
        self.images, self.rows = images, rows

    def __len__(self) -> int:
        return len(self.rows)

    def gather(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        r = self.rows[np.asarray(idx, np.int64)]
        return {"obs": self.images[r], "action": np.zeros((len(r), 0), np.float32)}


def image_phi(cmd: FitDynamicsCommand, data: Any, train: np.ndarray, val: np.ndarray) -> Any:
    """Train the autoencoder on the dataset's frames; returns the standardised ImagePhi."""
    from ldmg.integrations.lerobot.scorer import ImagePhi, ImagePhiConfig
    from ldmg.models.config import to_dict
    from ldmg.models.io import save_checkpoint
    from ldmg.training.loop import Task, Trainer

    images = np.ascontiguousarray(np.asarray(data.columns[cmd.image_key]).transpose(0, 3, 1, 2))
    size = images.shape[2]
    if (
        images.shape[1] != 3
        or images.shape[3] != size
        or size & (size - 1)
        or not 16 <= size <= 128
    ):
        raise CliError(
            f"--image-key {cmd.image_key}: frames must be square RGB of 16-128 px (a power of "
            f"two), got shape {tuple(images.shape[1:])}"
        )
    cfg_phi = ImagePhiConfig(image_size=size, latent_dim=cmd.latent_dim)
    torch.manual_seed(cmd.seed)
    phi = ImagePhi(cfg_phi)
    val_x = torch.from_numpy(images[val[: min(len(val), 512)]])

    def step_loss(m: nn.Module, batch: dict, gen: torch.Generator):
        return m.reconstruction_loss(batch["obs"]), {}

    @torch.no_grad()
    def evaluate(m: nn.Module) -> dict[str, float]:
        loss = float(m.reconstruction_loss(val_x))
        return {"val_mse": loss, "score": -loss}

    out = cmd.out / "phi_run"
    cfg = train_config(cmd, out, cmd.phi_steps, to_dict(cfg_phi))
    Trainer(
        cfg, Task(phi, cfg_phi, step_loss, evaluate, select="best"), _Frames(images, train)
    ).run()
    from ldmg.integrations.lerobot.scorer import IMAGE_PHI_KIND
    from ldmg.models.io import load_checkpoint

    phi = load_checkpoint(out / "model", IMAGE_PHI_KIND)
    with torch.no_grad():
        raw = torch.cat(
            [
                phi.raw(torch.from_numpy(images[train[s : s + 2048]]))
                for s in range(0, len(train), 2048)
            ]
        )
    phi.fit_standardizer(raw)
    save_checkpoint(cmd.out / "phi", phi, cfg_phi, {"image_key": cmd.image_key})
    return phi, images


@torch.no_grad()
def policy_latents(policy_dir: Path, data: Any, keys: list[str]) -> tuple[np.ndarray, str]:
    """Each frame's per-step global conditioning by the policy (N, G) and its sha256."""
    from ldmg.integrations.lerobot.steer import load_policy
    from ldmg.models.io import file_sha256

    try:
        policy, pre, _ = load_policy(policy_dir)
    except (ValueError, OSError) as err:
        raise CliError(f"--policy {policy_dir}: {str(err).splitlines()[0]}") from None
    n_obs = policy.config.n_obs_steps
    out = []
    n = len(data.episode)
    for s in range(0, n, 1024):
        batch = {}
        for k in keys:
            v = torch.from_numpy(np.asarray(data.columns[k][s : s + 1024]))
            if v.ndim == 4:  # images (B, H, W, 3) uint8 -> (B, 3, H, W) in [0, 1]
                v = v.permute(0, 3, 1, 2).float() / 255.0
            v = v.float()
            batch[k] = v[:, None].expand(v.shape[0], n_obs, *v.shape[1:]).contiguous()
        batch = pre(batch)
        gc = policy.diffusion._prepare_global_conditioning(batch)
        out.append(gc.reshape(gc.shape[0], n_obs, -1)[:, -1])
    weights = Path(policy_dir) / "model.safetensors"
    return torch.cat(out).numpy(), file_sha256(weights)


def frame_rows(data: Any, text: str, flag: str) -> np.ndarray:
    """``EPISODE:FRAME,...`` as dataset rows (a negative frame counts from the end)."""
    ep_ids = {int(e): i for i, e in enumerate(data.episode[data.starts])}
    rows = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        try:
            e, f = (int(v) for v in item.split(":"))
        except ValueError:
            raise CliError(f"{flag} {item!r}: expected EPISODE:FRAME") from None
        if e not in ep_ids:
            raise CliError(f"{flag} {item}: no episode {e} in the dataset")
        i = ep_ids[e]
        length = int(data.lengths[i])
        if not -length <= f < length:
            raise CliError(f"{flag} {item}: episode {e} has {length} frames")
        rows.append(int(data.starts[i]) + (f % length))
    if not rows:
        raise CliError(f"{flag}: give at least one EPISODE:FRAME")
    return np.asarray(rows, np.int64)


def fit(cmd: FitDynamicsCommand) -> dict[str, Any]:
    from safetensors.torch import save_file

    from ldmg.models.config import to_dict
    from ldmg.models.dynamics import DynamicsConfig, LatentDynamics
    from ldmg.models.encoder import standardizer_stats
    from ldmg.training.data import fixed_indices, to_batch
    from ldmg.training.loop import Task, Trainer

    obs_keys = common.parse_keys(cmd.obs_keys)
    if cmd.positive_frames and cmd.label_key and (cmd.target is not None or cmd.avoid):
        raise CliError(
            "--positive-frames: give conditions by frame or by --target/--avoid, not both"
        )
    if bool(cmd.positive_frames) != bool(cmd.avoid_frames):
        raise CliError("--positive-frames and --avoid-frames go together")
    if not cmd.positive_frames and cmd.label_key is None:
        raise CliError("--label-key: conditions need an outcome label or --positive-frames")
    common.check_out(cmd.out, cmd.overwrite)
    policy_keys: list[str] = []
    if cmd.phi == "policy":
        cfg_path = Path(cmd.policy or "") / "config.json"
        if not cfg_path.is_file():
            raise CliError(f"--policy {cmd.policy}: not a LeRobot checkpoint (no config.json)")
        policy_keys = list(json.loads(cfg_path.read_text()).get("input_features", {}))
    extra = [k for k in (cmd.label_key, cmd.group_key) if k]
    if cmd.phi == "image":
        extra.append(cmd.image_key)
    data = common.load(cmd.dataset, obs_keys, cmd.action_key, [*extra, *policy_keys])
    norm = common.check_normalization(data, [*obs_keys, cmd.action_key], cmd.normalization)
    w = common.windows(data, obs_keys, cmd.action_key, norm, cmd.horizon, cmd.chunk_start)
    classes: list[Any] = []
    target = avoid = None
    ep_label = None
    if cmd.label_key:
        label, classes = common.labels(data, cmd.label_key)
        ep_label = label[w.ends[data.starts]]  # each episode's label at its final frame
        if not cmd.positive_frames:
            target, avoid = common.conditions(cmd.target, cmd.avoid, classes, cmd.label_key)
    pos_rows = (
        frame_rows(data, cmd.positive_frames, "--positive-frames") if cmd.positive_frames else None
    )
    avoid_rows = [frame_rows(data, t, "--avoid-frames") for t in cmd.avoid_frames]
    train_rows, val_rows, info = common.split_rows(data, cmd.val_fraction, cmd.seed, cmd.group_key)
    if cmd.phi == "policy":  # checks the checkpoint before anything is written
        raw_np, policy_sha = policy_latents(Path(cmd.policy or ""), data, policy_keys)
    common.clear_out(cmd.out, cmd.overwrite)  # every input checked: now write
    cmd.out.mkdir(parents=True, exist_ok=True)

    tensors: dict[str, torch.Tensor] = {}
    phi_meta: dict[str, Any] = {"kind": cmd.phi}
    files = ["model/model.safetensors", "model/config.json", common.CONDITIONS]
    if cmd.phi == "image":
        phi, images = image_phi(cmd, data, train_rows, val_rows)
        with torch.no_grad():
            z = torch.cat(
                [phi(torch.from_numpy(images[s : s + 2048])) for s in range(0, len(images), 2048)]
            )
        phi_meta |= {"image_key": cmd.image_key, "image_size": int(images.shape[2])}
        files += ["phi/model.safetensors", "phi/config.json"]
    else:
        if cmd.phi == "state":
            raw = torch.from_numpy(w.obs)
            phi_meta["obs_keys"] = obs_keys
        else:
            raw = torch.from_numpy(raw_np)
            phi_meta |= {"policy_sha256": policy_sha, "per_step_dim": int(raw.shape[1])}
        mean, scale = standardizer_stats(raw[train_rows])
        tensors |= {"phi_mean": mean, "phi_scale": scale.reshape(())}
        z = (raw.float() - mean) / scale
    z_np = z.numpy().astype(np.float32)
    w.phi, w.target = z_np, z_np[w.ends]

    dyn_cfg = DynamicsConfig(
        latent_dim=z_np.shape[1],
        action_dim=w.action.shape[1],
        horizon=cmd.horizon,
        hidden_dim=cmd.hidden_dim,
    )
    torch.manual_seed(cmd.seed)
    model = LatentDynamics(dyn_cfg)
    train, val_w = w.subset(train_rows), w.subset(val_rows)
    val = to_batch(val_w.gather(fixed_indices(len(val_w), 4096, 1234)))

    def step_loss(m: nn.Module, batch: dict, gen: torch.Generator):
        return m.compute_loss(batch["phi_t"], batch["action"], batch["target"], gen)

    @torch.no_grad()
    def evaluate(m: nn.Module) -> dict[str, float]:
        gen = torch.Generator().manual_seed(1234)
        loss, _ = m.compute_loss(val["phi_t"], val["action"], val["target"], gen)
        return {"val_mse": float(loss), "score": -float(loss)}

    cfg = train_config(cmd, cmd.out, cmd.steps, to_dict(dyn_cfg))
    before = torch.get_num_threads()
    torch.set_num_threads(cmd.num_threads)
    try:
        summary = Trainer(
            cfg, Task(model, dyn_cfg, step_loss, evaluate, select="best"), train, info
        ).run()
    finally:
        torch.set_num_threads(before)

    # Conditions: per class, the final frames of (the first n_conditions of) its episodes.
    by = "frames" if pos_rows is not None else "label"
    if ep_label is not None:
        finals = w.ends[data.starts]
        for c in range(len(classes)):
            rows = finals[ep_label == c][: cmd.n_conditions]
            tensors[f"label_{c}"] = torch.from_numpy(z_np[rows])
    if pos_rows is not None:
        tensors["positives"] = torch.from_numpy(z_np[pos_rows])
        for j, rows in enumerate(avoid_rows):
            tensors[f"avoid_{j}"] = torch.from_numpy(z_np[rows])
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(cmd.out / common.CONDITIONS))
    meta = {
        "kind": "dynamics",
        "dataset": common.dataset_info(data),
        "label_key": cmd.label_key,
        "classes": classes,
        "target": target,
        "avoid": avoid or [],
        "conditions_by": by,
        "n_avoid_sets": len(avoid_rows),
        "positive_frames": cmd.positive_frames or None,
        "avoid_frames": list(cmd.avoid_frames),
        "obs_keys": obs_keys,
        "obs_dims": [int(data.flat(k).shape[1]) for k in obs_keys],
        "action_key": cmd.action_key,
        "action_dim": int(w.action.shape[1]),
        "normalization": norm,
        "horizon": cmd.horizon,
        "chunk_start": cmd.chunk_start,
        "schedule": {
            "num_train_timesteps": dyn_cfg.schedule.num_train_timesteps,
            "beta_schedule": dyn_cfg.schedule.beta_schedule,
        },
        "phi": phi_meta,
        "sigma": cmd.sigma,
        "metric": "squared",
        "fit": {"command": PROG, **summary},
    }
    return common.write_scorer(cmd.out, meta, files)


def parse(argv: list[str], prog: str = PROG) -> FitDynamicsCommand:
    return parse_typed(FitDynamicsCommand, argv, prog)


def run(cmd: FitDynamicsCommand) -> int:
    existed = Path(cmd.out).exists()
    try:
        meta = fit(cmd)
    except CliError:
        raise
    except BaseException:
        common.clean_on_error(Path(cmd.out), existed)
        raise
    print(json.dumps({k: meta[k] for k in ("kind", "phi", "classes", "target", "avoid", "sha256")}))
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg fit dynamics``: a user error is one line on stderr and status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
