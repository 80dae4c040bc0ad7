"""The ``lerobot-train`` recipe matched to the project's shipped CubeTouch policy.

LeRobot's own training entry point trains the LeRobot ``DiffusionPolicy`` on an exported
dataset (``ldmg cubes export-lerobot --split train``): offline (``HF_HUB_OFFLINE=1``, the
dataset's local root, no hub push, no Trackio), on CPU. :data:`RECIPE` holds the flags; the
shipped policy's values they match (``src/ldmg/assets/checkpoints/policy/config.json``,
``results/sizing/size_s28k_seed1.json``):

- horizon 16, 2 observation steps, 14 executed actions (LeRobot's chunk starts one step
  before the latest observation, as the project's DynaGuide-protocol policy does);
- UNet down_dims (32, 64, 128), kernel 5, 8 groups, step embedding 64;
- 100 training timesteps, squaredcos_cap_v2, clip 1, epsilon prediction; DDIM, 10 steps;
- 28 000 steps, batch 128, lr 1e-3 with 500 warm-up steps then cosine, AdamW-like betas
  (0.9, 0.999), weight decay 1e-6, seed 1; EMA of the weights with the project's warm-up
  (power 0.75, at most 0.9999; LeRobot's ``--ema.type=warmup``);
- every window used (``drop_n_last_frames 0``: the project trains on every step, the chunk
  padded past the episode's end with copies, as LeRobot pads);
- min-max normalisation of state, environment state and action (the project's policy
  normalises its observation to [-1, 1] from the training range).

What differs and is LeRobot's: its data loader (delta timestamps, ``action_is_pad``), its
optimizer and cosine scheduler implementations, no held-out layouts during training (the
export's ``--split train`` keeps the project's training layouts, the held-out ones are
``--split val``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

REPO_ID = "ldmg/cubetouch"

# flag -> value, in the order the docs show them
RECIPE: dict[str, str] = {
    "policy.type": "diffusion",
    "policy.device": "cpu",
    "policy.push_to_hub": "false",
    "policy.horizon": "16",
    "policy.n_obs_steps": "2",
    "policy.n_action_steps": "14",
    "policy.drop_n_last_frames": "0",
    "policy.down_dims": "[32,64,128]",
    "policy.kernel_size": "5",
    "policy.n_groups": "8",
    "policy.diffusion_step_embed_dim": "64",
    "policy.noise_scheduler_type": "DDIM",
    "policy.num_train_timesteps": "100",
    "policy.num_inference_steps": "10",
    "policy.normalization_mapping": (
        '{"VISUAL": "MEAN_STD", "STATE": "MIN_MAX", "ENV": "MIN_MAX", "ACTION": "MIN_MAX"}'
    ),
    "policy.optimizer_lr": "1e-3",
    "policy.optimizer_betas": "[0.9,0.999]",
    "policy.optimizer_weight_decay": "1e-6",
    "policy.scheduler_warmup_steps": "500",
    "ema.type": "warmup",
    "ema.power": "0.75",
    "ema.max_decay": "0.9999",
    "steps": "28000",
    "batch_size": "128",
    "seed": "1",
    "num_workers": "0",
    "save_freq": "2000",
    "log_freq": "100",
    "trackio.enable": "false",
}


def train_argv(
    dataset_root: str | Path, output_dir: str | Path, overrides: Mapping[str, str] | None = None
) -> list[str]:
    """``lerobot-train``'s arguments for the recipe on ``dataset_root`` into ``output_dir``
    (``overrides`` replace or add flags, e.g. ``{"steps": "2"}``). The trained policy is
    ``OUTPUT_DIR/checkpoints/last/pretrained_model`` (``--policy lerobot:...``)."""
    flags = {
        "dataset.repo_id": REPO_ID,
        "dataset.root": str(dataset_root),
        **RECIPE,
        "output_dir": str(output_dir),
        **(overrides or {}),
    }
    return [f"--{k}={v}" for k, v in flags.items()]


def command(dataset_root: str, output_dir: str) -> str:
    """The recipe as one shell command (what docs/guides/lerobot-path.md shows)."""
    args = " \\\n  ".join(
        f"--{a[2:].split('=', 1)[0]}='{a.split('=', 1)[1]}'" if any(c in a for c in "[{ ") else a
        for a in train_argv(dataset_root, output_dir)
    )
    return f"HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 lerobot-train \\\n  {args}"
