"""Held-out validation of a trained h_theta on any latent cache of its encoder.

    ldmg cubes heldout --dynamics
    runs/latent/dynamics_image_endpoint/model \\
        --latent-cache runs/latent/cache_image.safetensors --max-episodes 12000

scores the model on the held-out layouts of the classifier's layout split (the same rule as
training: ``--val-fraction``, ``--split-seed``, ``--max-episodes``), so models trained on
different episode counts can be compared on one held-out set: ``acc_k`` and ``mse_k`` as
:func:`ldmg.benchmarks.cubetouch.training.latent.dynamics_metrics` at each ``--ks`` level, and
``acc_k0`` by the
window's position in its segment (step / segment length, in tenths), which separates the
windows whose outcome is still open from those where it is settled.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
import tyro

from ldmg.benchmarks.cubetouch.data.store import CubeDataset
from ldmg.benchmarks.cubetouch.scorers.latent.io import load_dynamics
from ldmg.benchmarks.cubetouch.training.latent import (
    VAL_SEED,
    dynamics_metrics,
    outcome_hits,
    predict_frames,
    split_episodes,
)
from ldmg.benchmarks.cubetouch.training.latent_data import LatentCache, LatentWindows
from ldmg.harness.cli import legacy_argv, parse_with_config
from ldmg.models.dynamics import LatentDynamics
from ldmg.training.data import fixed_indices


def heldout_windows(
    cache: LatentCache,
    dataset: CubeDataset,
    val_episodes: np.ndarray,
    n_frames: int,
    horizon: int = 16,
) -> LatentWindows:
    """The windows of ``val_episodes`` in ``cache``; raises ValueError naming the first
    held-out episode the cache lacks."""
    where = {int(e): p for p, e in enumerate(cache.episodes)}
    missing = [int(e) for e in val_episodes if int(e) not in where]
    if missing:
        raise ValueError(
            f"the latent cache lacks {len(missing)} of the {len(val_episodes)} held-out "
            f"episodes (first: {missing[0]}); build it with the same --max-episodes or more"
        )
    pos = np.array([where[int(e)] for e in val_episodes], np.int64)
    return LatentWindows(cache, dataset, pos, horizon=horizon, n_frames=n_frames)


@torch.no_grad()
def accuracy_by_position(
    model: LatentDynamics, windows: LatentWindows, idx: np.ndarray, bins: int = 10
) -> list[dict[str, float]]:
    """Clean-chunk outcome accuracy of ``windows[idx]`` in ``bins`` equal bins of
    step / segment length; each row: ``lo``, ``hi``, ``n``, ``acc_k0``."""
    batch = windows.gather(idx)
    z = torch.from_numpy(batch["obs"])
    a = torch.from_numpy(np.asarray(batch["action"], np.float32))
    pred = predict_frames(model, z, a, torch.zeros(len(z), dtype=torch.long))
    ok = outcome_hits(pred, *windows.outcome_latents(idx)).numpy()
    frac = batch["step"] / windows.segment_lengths(idx)
    which = np.minimum((frac * bins).astype(np.int64), bins - 1)
    return [
        {
            "lo": b / bins,
            "hi": (b + 1) / bins,
            "n": int((which == b).sum()),
            "acc_k0": float(ok[which == b].mean()) if (which == b).any() else float("nan"),
        }
        for b in range(bins)
    ]


def evaluate(
    dynamics: str | Path,
    latent_cache: str | Path,
    data: str | Path,
    max_episodes: int | None,
    val_fraction: float = 0.1,
    split_seed: int = 0,
    val_windows: int = 20_000,
    ks: tuple[int, ...] = (0, 50, 90),
) -> dict[str, Any]:
    """The held-out report of one dynamics checkpoint (see the module docstring)."""
    model = load_dynamics(dynamics).eval()
    cache = LatentCache.load(latent_cache)
    want = model.checkpoint["extra"].get("encoder", {}).get("sha256")
    have = cache.meta.get("encoder_sha256")
    if want != have:
        raise ValueError(
            f"{latent_cache} holds latents of encoder sha256 {have}, but {dynamics} was "
            f"trained on encoder {want}"
        )
    ds = CubeDataset(data)
    split = SimpleNamespace(
        val_fraction=val_fraction, split_seed=split_seed, max_episodes=max_episodes
    )
    _, val_eps = split_episodes(split, ds)
    windows = heldout_windows(
        cache, ds, val_eps, model.config.n_frames, horizon=model.config.horizon
    )
    idx = fixed_indices(len(windows), val_windows, VAL_SEED)
    layouts = len(np.unique(ds.layout_ids[val_eps]))
    return {
        "dynamics": str(dynamics),
        "latent_cache": str(latent_cache),
        "held_out": {"episodes": len(val_eps), "layouts": layouts, "windows": len(idx)},
        "metrics": dynamics_metrics(model, windows, idx, ks, VAL_SEED),
        "acc_k0_by_position": accuracy_by_position(model, windows, idx),
    }


PROG = "ldmg cubes heldout"


@dataclass(frozen=True)
class HeldoutCommand:
    """Held-out validation of a trained h_theta on a latent cache of its encoder.
    --config FILE.json supplies any option; --ks also takes one comma-separated value."""

    dynamics: Path
    """a dynamics checkpoint directory"""
    latent_cache: Path
    """a cache of the same encoder"""
    data: Path = Path("data/cubes.zarr")
    max_episodes: int = 12_000
    """episodes of the layout split (0: all)"""
    val_fraction: float = 0.1
    split_seed: int = 0
    val_windows: int = 20_000
    ks: tuple[int, ...] = (0, 50, 90)
    """noise levels"""
    out: Path | None = None
    """also write the report as JSON"""
    threads: int = 1
    """torch threads"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        if isinstance(self.max_episodes, int) and self.max_episodes < 0:
            raise ValueError(f"max_episodes must be >= 0, got {self.max_episodes}")
        for name in ("val_windows", "threads"):
            value = getattr(self, name)
            if isinstance(value, int) and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if isinstance(self.ks, tuple) and (not self.ks or min(self.ks) < 0):
            raise ValueError(f"ks must be noise levels >= 0, got {self.ks}")


def parse(argv: list[str], prog: str = PROG) -> HeldoutCommand:
    base = HeldoutCommand(tyro.MISSING, tyro.MISSING)
    return parse_with_config(HeldoutCommand, legacy_argv(argv, comma_lists=("--ks",)), prog, base)


def run(a: HeldoutCommand) -> int:
    torch.set_num_threads(a.threads)
    ks = a.ks
    report = evaluate(
        a.dynamics,
        a.latent_cache,
        a.data,
        a.max_episodes or None,
        a.val_fraction,
        a.split_seed,
        a.val_windows,
        ks,
    )
    h, m = report["held_out"], report["metrics"]
    print(f"{a.dynamics}: {h['windows']} windows of {h['layouts']} held-out layouts")
    print("  " + "  ".join(f"acc_k{k} {m[f'acc_k{k}']:.4f}" for k in ks))
    for row in report["acc_k0_by_position"]:
        print(
            f"  position {row['lo']:.1f}-{row['hi']:.1f}: acc_k0 {row['acc_k0']:.3f} (n {row['n']})"
        )
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=2) + "\n")
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg cubes heldout``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
