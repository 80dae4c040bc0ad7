"""``ldmg study calvin-diagnose [--alpha A] [--n N] [--seed S] [--phi image]``: the
scorer's distances
at the fixed start for N unguided chunks of the shipped policy (d+, each obstacle's eq. 4
soft-min d_j, the share of chunks with d_j <= 0, where Gamma_j = 1 and LDMG's lambda_n = 0,
the mean cosine between f and each grad d_j (the direction away from obstacle j), and the
mean norms of f and grad d_j), printed as JSON. ``--phi image``: the shipped image phi's
h_theta, sets and encoder (z_t from the rendered start frame)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from ldmg.harness.cli import parse_typed

__all__ = ["DiagnoseConfig", "diagnose", "main", "parse"]


@dataclass(frozen=True)
class DiagnoseConfig:
    """Distances of the latent scorer at the fixed start (shipped models)."""

    alpha: float = 1.0
    """the l2 distance's temperature"""
    n: int = 50
    """unguided chunks sampled"""
    seed: int = 0
    """the sampler's seed"""
    repeats: int = 4
    """M same-k repeats of the unguided sampler"""
    phi: Literal["state", "image"] = "state"
    """the scorer's phi (the shipped models of that phi)"""

    def __post_init__(self) -> None:
        if not 0 < self.alpha < 1e6:
            raise ValueError(f"alpha must be in (0, 1e6), got {self.alpha}")
        if not 1 <= self.n <= 10_000:
            raise ValueError(f"n must be in [1, 10000], got {self.n}")


def diagnose(cfg: DiagnoseConfig) -> dict:
    from ldmg.benchmarks.calvin.evaluation.rollout import (
        CalvinBatchEnv,
        default_paths,
        env_pool,
        load_guidance_sets,
        make_scorer,
    )
    from ldmg.benchmarks.calvin.training.recipes import DYNAMICS_KIND
    from ldmg.guidance import cosine
    from ldmg.models.io import load_checkpoint
    from ldmg.sampler import GuidanceConfig, GuidedDDIMSampler

    torch.set_num_threads(1)
    p = default_paths(cfg.phi)
    policy = load_checkpoint(p["policy"], "policy")
    dynamics = load_checkpoint(p["dynamics"], DYNAMICS_KIND)
    encoder, image_phi = None, None
    if cfg.phi == "image":
        from ldmg.benchmarks.calvin.models.image_phi import ImagePhi, load_encoder, renderer_for

        encoder = load_encoder(p["encoder"])
        image_phi = ImagePhi(encoder, renderer_for(encoder.config.image_size))
    sets = load_guidance_sets(p["sets"], encoder.latent_dim if encoder is not None else 10)
    first = CalvinBatchEnv(env_pool(1)).reset([0])
    obs = torch.as_tensor(np.repeat(first[:, None], policy.config.obs_horizon, 1))
    obs = obs.repeat(cfg.n, 1, 1)
    sampler = GuidedDDIMSampler(
        policy.config.schedule, GuidanceConfig(rule="none", scale=0.0, repeats=cfg.repeats)
    )
    gen = torch.Generator().manual_seed(cfg.seed)
    chunk = policy.predict_action(obs, sampler=sampler, generator=gen)["action_pred"]
    s = make_scorer(dynamics, sets, cfg.alpha, encoder=image_phi)(
        chunk, torch.zeros(cfg.n, dtype=torch.long), policy.make_cond(obs)
    )
    d = s.dist.numpy()
    names = ("switch_on", "button_on")
    return {
        "phi": cfg.phi,
        "alpha": cfg.alpha,
        "n": cfg.n,
        "d_pos_mean": float(s.d_pos.mean()),
        "d_j_mean": dict(zip(names, d.mean(0).round(4).tolist(), strict=True)),
        "d_j_min": dict(zip(names, d.min(0).round(4).tolist(), strict=True)),
        "d_j_max": dict(zip(names, d.max(0).round(4).tolist(), strict=True)),
        "share_d_j_le_0": dict(zip(names, (d <= 0).mean(0).round(4).tolist(), strict=True)),
        "cos_f_grad_d_j_mean": dict(
            zip(
                names, [float(cosine(s.f, s.dist_grad[:, j]).mean()) for j in range(2)], strict=True
            )
        ),
        "f_norm_mean": float(s.f.norm(dim=1).mean()),
        "dist_grad_norm_mean": dict(
            zip(names, s.dist_grad.norm(dim=2).mean(0).numpy().round(4).tolist(), strict=True)
        ),
    }


PROG = "ldmg study calvin-diagnose"


def parse(argv: list[str], prog: str = PROG) -> DiagnoseConfig:
    return parse_typed(DiagnoseConfig, argv, prog)


def run(cfg: DiagnoseConfig) -> int:
    print(json.dumps(diagnose(cfg), indent=1))
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg study calvin-diagnose``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a
    user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
