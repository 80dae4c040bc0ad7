"""What one oracle-guided denoiser call costs, and what the two shortcuts save.

    ldmg bench oracle [--batch 200] [--repeats 20] [--threads 1]
        [--out results/bench_oracle.md]

Times, on random scenes and chunks of ``--batch`` rows (the shipped policy's UNet for
eps), the pieces of one oracle-guided call with the defaults (path, 10 px, x0_hat with eps
detached, straight-through clip):

- the oracle's gradient by autograd through the 10 * n_action_steps PD substeps (how
  :class:`~ldmg.benchmarks.cubetouch.scorers.oracle.OracleScorer` computed it before
  :func:`path_jacobian`);
- the same gradient from a simulation without autograd chained through the PD law's
  constant Jacobian (the scorer's path now; equal in float32 bit for bit, checked here);
- one UNet call, which the oracle no longer makes for x0_hat when the sampler hands it the
  eps of the same call (``takes_eps``).

Each time is the median over ``--repeats`` calls after 3 warm-up calls.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from ldmg.benchmarks.cubetouch.scorers.oracle import OracleConfig, OracleScorer
from ldmg.harness.cli import parse_with_config
from ldmg.models.io import default_policy_path, load_policy
from ldmg.scorers import batched_gradients

PROG = "ldmg bench oracle"


@dataclass(frozen=True)
class BenchOracleCommand:
    """Time one oracle-guided call's pieces; prints a markdown table (and writes --out)."""

    batch: int = 200
    """rows per call (episodes advanced together), in [1, 4096]"""
    repeats: int = 20
    """timed calls per piece, in [1, 1000]"""
    threads: int = 1
    """torch threads, >= 1"""
    seed: int = 0
    out: Path | None = None
    """also write the table to this markdown file"""

    def __post_init__(self) -> None:
        for name, lo, hi in (("batch", 1, 4096), ("repeats", 1, 1000), ("threads", 1, 256)):
            v = getattr(self, name)
            if isinstance(v, int) and not lo <= v <= hi:
                raise ValueError(f"{name} must be in [{lo}, {hi}], got {v}")


def _median_ms(fn, repeats: int) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def bench(cmd: BenchOracleCommand) -> str:
    """Run the timings; returns the markdown report."""
    torch.set_num_threads(cmd.threads)
    policy = load_policy(default_policy_path())
    g = torch.Generator().manual_seed(cmd.seed)
    b = cmd.batch
    agent = torch.rand(b, 2, generator=g) * 400 + 56
    vel = torch.randn(b, 2, generator=g) * 100
    cubes = torch.rand(b, 4, 2, generator=g) * 400 + 56
    angle = torch.rand(b, 4, generator=g) * 3
    obs = torch.rand(b, policy.config.obs_horizon, policy.config.obs_dim, generator=g) * 2 - 1
    cond = policy.make_cond(obs)
    n = policy.config.n_action_steps
    scorer = OracleScorer(
        agent,
        vel,
        cubes,
        angle,
        0,
        [1, 2, 3],
        n,
        OracleConfig(),
        policy.denoise,
        policy.noise_scheduler.alphas_cumprod,
    )
    x = torch.randn(b, policy.config.horizon, policy.config.action_dim, generator=g)
    k = torch.randint(0, len(policy.noise_scheduler.alphas_cumprod), (b,), generator=g)
    with torch.no_grad():
        eps = policy.denoise(x, k, cond)

    def autograd_call() -> torch.Tensor:
        with torch.enable_grad():
            xx = x.detach().requires_grad_(True)
            values = scorer.distances(scorer.clean_estimate(xx, k, cond, eps))
            return batched_gradients(values, xx)

    def linear_call() -> torch.Tensor:
        s = scorer(x, k, cond, eps=eps)
        return torch.cat([s.f[:, None], s.dist_grad], dim=1)

    def unet_call() -> torch.Tensor:
        with torch.no_grad():
            return policy.denoise(x, k, cond)

    equal = torch.equal(autograd_call().float(), linear_call())
    t_auto = _median_ms(autograd_call, cmd.repeats)
    t_lin = _median_ms(linear_call, cmd.repeats)
    t_unet = _median_ms(unet_call, cmd.repeats)
    before = t_unet + t_unet + t_auto  # the sampler's eps, the oracle's own eps, autograd
    after = t_unet + t_lin  # the sampler's eps, handed over; the linear gradient
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lines = [
        f"torch {torch.__version__}, {platform.machine()}, {cmd.threads} thread(s), "
        f"B = {b}, n_action_steps = {n}, median of {cmd.repeats} calls; load average "
        f"{load:.1f} at the end; `{PROG} --batch {b} --repeats {cmd.repeats} "
        f"--threads {cmd.threads}`",
        "",
        "| piece | ms per call |",
        "|---|---|",
        f"| oracle gradient, autograd through the {10 * n} substeps | {t_auto:.1f} |",
        f"| oracle gradient, linear (no autograd in the simulation) | {t_lin:.1f} |",
        f"| policy UNet, one call | {t_unet:.1f} |",
        f"| **one guided call before** (UNet + oracle's own UNet + autograd) | {before:.1f} |",
        f"| **one guided call now** (UNet, eps handed over, + linear) | {after:.1f} |",
        "",
        f"Speed-up of a guided call: {before / after:.2f}x. Linear gradients equal to "
        f"autograd's in float32 bit for bit: {'yes' if equal else 'NO'}.",
    ]
    return "\n".join(lines) + "\n"


def parse(argv: list[str], prog: str = PROG) -> BenchOracleCommand:
    return parse_with_config(BenchOracleCommand, argv, prog)


def run(cmd: BenchOracleCommand) -> int:
    report = bench(cmd)
    print(report, end="")
    if cmd.out is not None:
        cmd.out.parent.mkdir(parents=True, exist_ok=True)
        cmd.out.write_text(report)
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg bench oracle``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
