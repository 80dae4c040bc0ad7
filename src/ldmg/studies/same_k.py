"""What DynaGuide's same-k loop does to an *ideal* denoiser: a Gaussian-mixture check.

    ldmg study same-k [--samples 4000] [--out results/same_k]

For action chunks x0 ~ sum_c (1/C) N(mu_c, sigma^2 I) the minimum-mean-squared-error noise
predictor is known in closed form (:class:`MixtureDenoiser`), so this measures the sampling
loop itself, with no model error: any model that fits the data better only gets closer to
this denoiser. Each mode mu_c is a constant chunk of speed ``speed`` toward direction
2 pi c / C + pi / 4 (CubeTouch's velocity actions, one mode per cube), T x Da = 16 x 2.

The loops compared (``ldmg.sampler.GuidedDDIMSampler`` with rule "none", s = 0, the
project's schedule: DDIM 10 of 100, squaredcos_cap_v2, clip_sample):

- plain DDIM (M = 1), which the ideal denoiser samples from the data distribution up to
  the discretisation of 10 steps;
- DynaGuide's same-k repeats (M = 2, 4): the DDIM step from level k to k - 10 applied M
  times with the same k;
- re-noised repeats (M = 4): q(x_k | x_{k-10}) between the repeats.

Per loop: the mean action norm relative to ``speed`` (1 = the data's), the share of
samples closer to the mixture mean (all modes averaged: a standing agent) than to their
nearest mode, the spread around the nearest mode relative to sigma, and the mode shares.
"""

from __future__ import annotations

import json
import math
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import Tensor

from ldmg.harness.cli import parse_with_config
from ldmg.sampler import GuidanceConfig, GuidedDDIMSampler
from ldmg.schedule import NoiseScheduleConfig

PROG = "ldmg study same-k"

LOOPS: dict[str, tuple[int, str]] = {
    "plain DDIM (M = 1)": (1, "same_k"),
    "same-k M = 2": (2, "same_k"),
    "same-k M = 4": (4, "same_k"),
    "re-noise M = 4": (4, "renoise"),
}


def mode_means(modes: int, speed: float, horizon: int = 16) -> Tensor:
    """(C, T, 2): mode c is the constant action speed * (cos, sin)(2 pi c / C + pi / 4)."""
    angles = torch.arange(modes, dtype=torch.float64) * (2 * math.pi / modes) + math.pi / 4
    step = torch.stack([angles.cos(), angles.sin()], dim=-1) * speed  # (C, 2)
    return step[:, None, :].expand(modes, horizon, 2).clone()


class MixtureDenoiser:
    """The exact eps-prediction E[eps | x_k] for x0 ~ mean of N(mu_c, sigma^2 I).

    means: (C, T, Da); alphas_cumprod: (K,) the schedule's alpha_bar. Called as any
    ldmg denoiser: ``(x (B, T, Da), k (B,) long, cond) -> eps (B, T, Da)``.
    """

    def __init__(self, means: Tensor, sigma: float, alphas_cumprod: Tensor) -> None:
        if sigma <= 0:
            raise ValueError(f"sigma must be > 0, got {sigma}")
        self.means = means.to(torch.float64)
        self.sigma = float(sigma)
        self.alphas_cumprod = alphas_cumprod.to(torch.float64)

    def posterior_mean(self, x: Tensor, k: Tensor) -> Tensor:
        """E[x0 | x_k = x], (B, T, Da)."""
        a = self.alphas_cumprod[k].view(-1, 1, 1, 1)  # (B, 1, 1, 1)
        xd = x.to(torch.float64)[:, None]  # (B, 1, T, Da)
        mu = self.means[None]  # (1, C, T, Da)
        var = a * self.sigma**2 + (1 - a)
        logw = -((xd - a.sqrt() * mu) ** 2).sum(dim=(2, 3)) / (2 * var.view(-1, 1))  # (B, C)
        w = torch.softmax(logw, dim=1)[:, :, None, None]
        per_mode = mu + a.sqrt() * self.sigma**2 / var * (xd - a.sqrt() * mu)
        return (w * per_mode).sum(dim=1)

    def __call__(self, x: Tensor, k: Tensor, cond: object = None) -> Tensor:
        a = self.alphas_cumprod[k].view(-1, 1, 1)
        eps = (x.to(torch.float64) - a.sqrt() * self.posterior_mean(x, k)) / (1 - a).sqrt()
        return eps.to(x.dtype)


@dataclass(frozen=True)
class LoopStats:
    """Summary of N sampled chunks against the mixture (see the module docstring)."""

    loop: str
    repeats: int
    repeat_mode: str
    speed_ratio: float
    collapsed: float
    spread: float
    mode_shares: list[float]


def chunk_stats(x: Tensor, means: Tensor, sigma: float, speed: float) -> dict:
    """x: (N, T, Da) samples; means: (C, T, Da). Returns speed_ratio, collapsed, spread
    (median distance to the nearest mode over sigma sqrt(T Da)) and mode_shares."""
    x = x.to(torch.float64)
    mu = means.to(torch.float64)
    dist = ((x[:, None] - mu[None]) ** 2).sum(dim=(2, 3)).sqrt()  # (N, C)
    near, idx = dist.min(dim=1)
    centre = mu.mean(dim=0)
    to_centre = ((x - centre) ** 2).sum(dim=(1, 2)).sqrt()
    shares = torch.bincount(idx, minlength=mu.shape[0]).double() / x.shape[0]
    dims = x.shape[1] * x.shape[2]
    return {
        "speed_ratio": float(x.norm(dim=-1).mean() / speed),
        "collapsed": float((to_centre < near).double().mean()),
        "spread": float(near.median() / (sigma * math.sqrt(dims))),
        "mode_shares": [round(float(s), 4) for s in shares],
    }


def run_loops(modes: int, sigma: float, speed: float, samples: int, seed: int) -> list[LoopStats]:
    """Sample ``samples`` chunks with every loop of :data:`LOOPS` from the same noise."""
    schedule = NoiseScheduleConfig()
    means = mode_means(modes, speed)
    out = []
    for name, (repeats, mode) in LOOPS.items():
        sampler = GuidedDDIMSampler(
            schedule, GuidanceConfig(rule="none", repeats=repeats, repeat_mode=mode)
        )
        model = MixtureDenoiser(means, sigma, sampler.scheduler.alphas_cumprod)
        gen = torch.Generator().manual_seed(seed)
        x = sampler.sample(model, None, (samples, 16, 2), generator=gen).actions
        out.append(LoopStats(name, repeats, mode, **chunk_stats(x, means, sigma, speed)))
    return out


@dataclass(frozen=True)
class SameKCommand:
    """Sample an exact Gaussian-mixture denoiser under plain DDIM, same-k and re-noised
    repeats. --config FILE.json supplies any option."""

    samples: int = 4000
    """chunks per loop and case"""
    modes: tuple[int, ...] = (4, 1)
    """mixture components C (4: one per cube at the start; 1: once the agent has chosen)"""
    sigmas: tuple[float, ...] = (0.02, 0.05, 0.1, 0.2)
    """per-entry standard deviation of each component"""
    speed: float = 0.6
    """norm of each mode's actions (CubeTouch actions lie in [-1, 1]^2)"""
    seed: int = 0
    threads: int = 1
    """torch intra-op threads"""
    out: Path | None = None
    """write OUT/same_k.json and OUT/same_k.md"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        if isinstance(self.samples, int) and not 10 <= self.samples <= 1_000_000:
            raise ValueError(f"samples must be in [10, 1000000], got {self.samples}")
        for c in self.modes:
            if not 1 <= c <= 64:
                raise ValueError(f"modes must each be in [1, 64], got {c}")
        for s in self.sigmas:
            if not 0 < s <= 1:
                raise ValueError(f"sigmas must each be in (0, 1], got {s}")
        if not 0 < self.speed <= 1:
            raise ValueError(f"speed must be in (0, 1], got {self.speed}")
        if isinstance(self.threads, int) and self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")


def parse(argv: list[str], prog: str = PROG) -> SameKCommand:
    return parse_with_config(SameKCommand, argv, prog)


def run(a: SameKCommand) -> int:
    torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    cases = []
    rows = [
        "| C | sigma | loop | action norm / data's | closer to the mixture mean | "
        "spread / sigma | mode shares |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in a.modes:
        for sigma in a.sigmas:
            stats = run_loops(c, sigma, a.speed, a.samples, a.seed)
            cases.append({"modes": c, "sigma": sigma, "loops": [asdict(s) for s in stats]})
            for s in stats:
                shares = " / ".join(f"{100 * v:.0f}" for v in s.mode_shares)
                rows.append(
                    f"| {c} | {sigma} | {s.loop} | {s.speed_ratio:.2f} | "
                    f"{100 * s.collapsed:.1f}% | {s.spread:.2f} | {shares} |"
                )
    wall = time.perf_counter() - t0
    head = (
        f"Exact mixture denoiser, {a.samples} chunks per row, speed {a.speed}, seed {a.seed}; "
        f"torch {torch.__version__}, {platform.machine()}, {a.threads} thread(s), {wall:.1f} s"
    )
    text = "\n".join([head, "", *rows]) + "\n"
    print(text)
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        record = {"command": asdict(a) | {"out": str(a.out), "config": None}, "cases": cases}
        record["wall_s"] = round(wall, 2)
        (a.out / "same_k.json").write_text(json.dumps(record, indent=2) + "\n")
        (a.out / "same_k.md").write_text(text)
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg study same-k``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
