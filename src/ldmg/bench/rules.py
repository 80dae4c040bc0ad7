"""Benchmark of the guidance rules and of one full guided DDIM step.

    ldmg bench rules [--threads 1] [--out results/bench_guidance.md]

Prints (and optionally writes) three tables:
1. time per call of each rule at B = 50 for D in {32, 112, 1024} and J in {1, 3, 8};
2. rank-1 LDMG against the dense E D E^-1 construction;
3. one full guided DDIM step (denoiser + scorer + rule + scheduler step) per rule on a
   fixed small model (an MLP denoiser and an MLP classifier over a 16 x 2 chunk, J = 3),
   as ratios to Additive measured in the same run.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.utils import benchmark

from ldmg.guidance import get_rule, ldmg, ldmg_dense, rule_names
from ldmg.harness.cli import parse_with_config
from ldmg.sampler import GuidanceConfig, GuidedDDIMSampler
from ldmg.scorers import ClassifierScorer

RULE_FNS = {name: get_rule(name) for name in rule_names()}


def _time(fn, min_run_time: float) -> float:
    """Median seconds per call."""
    return (
        benchmark.Timer(stmt="fn()", globals={"fn": fn})
        .blocked_autorange(min_run_time=min_run_time)
        .median
    )


def _inputs(b: int, j: int, d: int, dtype=torch.float32):
    g = torch.Generator().manual_seed(0)
    return (
        torch.randn(b, d, generator=g, dtype=dtype),
        torch.rand(b, j, generator=g, dtype=dtype) + 0.1,
        torch.randn(b, j, d, generator=g, dtype=dtype),
    )


def rule_table(batch: int, min_run_time: float) -> list[str]:
    rows = ["| D | J | " + " | ".join(f"{r} (µs)" for r in RULE_FNS) + " |"]
    rows.append("|" + "---|" * (2 + len(RULE_FNS)))
    for d in (32, 112, 1024):
        for j in (1, 3, 8):
            f, dist, dg = _inputs(batch, j, d)
            ts = [
                _time(lambda fn=fn, a=(f, dist, dg): fn(*a), min_run_time)
                for fn in RULE_FNS.values()
            ]
            rows.append(f"| {d} | {j} | " + " | ".join(f"{t * 1e6:.1f}" for t in ts) + " |")
    return rows


def dense_table(batch: int, min_run_time: float) -> list[str]:
    rows = ["| D | J | rank-1 (µs) | dense E D E^-1 (µs) | speed-up |", "|---|---|---|---|---|"]
    # D = 1024 is left out of the dense column: one dense call takes about a minute.
    for d, j in [(32, 3), (112, 1), (112, 3), (112, 8)]:
        a = _inputs(batch, j, d)
        fast = _time(lambda a=a: ldmg(*a), min_run_time)
        slow = _time(lambda a=a: ldmg_dense(*a), min_run_time)
        rows.append(f"| {d} | {j} | {fast * 1e6:.1f} | {slow * 1e6:.0f} | {slow / fast:.0f}x |")
    return rows


class _Denoiser(torch.nn.Module):
    def __init__(self, d: int = 32, obs: int = 20, width: int = 256) -> None:
        super().__init__()
        self.net = torch.nn.Sequential(
            torch.nn.Linear(d + obs + 1, width),
            torch.nn.Mish(),
            torch.nn.Linear(width, width),
            torch.nn.Mish(),
            torch.nn.Linear(width, d),
        )

    def forward(self, x, k, cond):
        h = torch.cat([x.flatten(1), cond, k[:, None].float() / 100], 1)
        return self.net(h).view_as(x)


def step_table(batch: int, min_run_time: float, j: int = 3) -> list[str]:
    torch.manual_seed(0)
    model = _Denoiser()
    clf = torch.nn.Sequential(
        torch.nn.Linear(32 + 20, 256),
        torch.nn.Mish(),
        torch.nn.Linear(256, 256),
        torch.nn.Mish(),
        torch.nn.Linear(256, j + 1),
    )
    scorer = ClassifierScorer(
        lambda x, k, c: clf(torch.cat([x.flatten(1), c], 1)), 0, list(range(1, j + 1))
    )
    cond = torch.randn(batch, 20)
    x0 = torch.randn(batch, 16, 2)
    times = {}
    for rule in rule_names(with_none=True):
        sampler = GuidedDDIMSampler(guidance=GuidanceConfig(rule=rule, repeats=1))
        sampler.timesteps = [50]  # one DDIM step
        times[rule] = _time(
            lambda s=sampler: s.sample(model, cond, x0.shape, scorer=scorer, x_init=x0),
            min_run_time,
        )
    rows = ["| rule | one guided DDIM step (µs) | ratio to additive |", "|---|---|---|"]
    for rule, t in times.items():
        rows.append(f"| {rule} | {t * 1e6:.0f} | {t / times['additive']:.2f} |")
    return rows


PROG = "ldmg bench rules"


@dataclass(frozen=True)
class RulesBenchCommand:
    """Time each guidance rule, rank-1 LDMG against the dense construction, and one full
    guided DDIM step. --config FILE.json supplies any option."""

    batch: int = 50
    """samples per call (B)"""
    threads: int = 1
    """torch intra-op threads"""
    min_run_time: float = 0.3
    """seconds per measurement"""
    out: Path | None = None
    """also write the tables (markdown)"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        for name in ("batch", "threads"):
            value = getattr(self, name)
            if isinstance(value, int) and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if isinstance(self.min_run_time, float | int) and not self.min_run_time > 0:
            raise ValueError(f"min_run_time must be > 0, got {self.min_run_time}")


def parse(argv: list[str], prog: str = PROG) -> RulesBenchCommand:
    return parse_with_config(RulesBenchCommand, argv, prog)


def run(a: RulesBenchCommand) -> int:
    torch.set_num_threads(a.threads)
    head = (
        f"torch {torch.__version__}, {platform.processor() or platform.machine()}, "
        f"{a.threads} thread(s), B = {a.batch}, float32, median of blocked_autorange"
    )
    sections = [
        ("Time per call of each rule", rule_table(a.batch, a.min_run_time)),
        ("Rank-1 LDMG against the dense construction", dense_table(a.batch, a.min_run_time)),
        ("One full guided DDIM step, J = 3", step_table(a.batch, a.min_run_time)),
    ]
    text = [head, ""]
    for title, rows in sections:
        text += [f"### {title}", "", *rows, ""]
    out = "\n".join(text)
    print(out)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(out)
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg bench rules``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
