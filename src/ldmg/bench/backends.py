"""The two CubeTouch backends side by side: the vector backend against pymunk on the same
episodes (outcomes must match), and their env steps per CPU second (``ldmg bench backends``)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ldmg.benchmarks.cubetouch.sim.constants import CUBE_NAMES
from ldmg.benchmarks.cubetouch.sim.vector import BACKENDS, CHECK_LAYOUTS, drive, make_batch_env
from ldmg.harness.cli import parse_with_config


def compare_backends(
    episodes: int,
    seed: int = 0,
    num_envs: int = 1000,
    layouts: Sequence[str] = CHECK_LAYOUTS,
) -> list[dict[str, Any]]:
    """Run ``episodes`` episodes (split evenly over ``layouts``, in batches of ``num_envs``,
    horizons alternating 100 and 250) on both backends with :func:`drive`. Per layout: the
    episodes, mismatches (outcome, step count, out-of-bounds flag or final agent position or
    velocity not bit-identical), outcome counts, and env steps and CPU seconds per backend."""
    if episodes < len(layouts):
        raise ValueError(f"episodes: need at least one per layout ({len(layouts)}), got {episodes}")
    per_layout = episodes // len(layouts)
    report = []
    for li, name in enumerate(layouts):
        row: dict[str, Any] = {"layout": name, "episodes": 0, "mismatches": 0}
        row.update({f"{b}_{k}": 0 for b in BACKENDS for k in ("env_steps", "cpu_seconds")})
        counts = np.zeros(len(CUBE_NAMES) + 2, dtype=np.int64)
        done, batch = 0, 0
        while done < per_layout:
            n = min(num_envs, per_layout - done)
            seq = np.random.SeedSequence([int(seed), li, batch])
            seeds = [int(s) for s in seq.generate_state(n)]
            horizon = (100, 250)[batch % 2]
            results = {}
            for backend in BACKENDS:
                env = make_batch_env(backend, name, n, horizon)
                results[backend] = drive(env, seeds, seed=int(seq.generate_state(1)[0]))
                env.close()
                row[f"{backend}_env_steps"] += results[backend]["env_steps"]
                row[f"{backend}_cpu_seconds"] += results[backend]["cpu_seconds"]
            a, b = results["pymunk"], results["vector"]
            bad = (a["outcome"] != b["outcome"]) | (a["steps"] != b["steps"])
            bad |= a["out_of_bounds"] != b["out_of_bounds"]
            for k in ("agent_pos", "agent_vel"):
                bad |= np.any(a[k] != b[k], axis=1)
            row["mismatches"] += int(bad.sum())
            counts[:5] += np.bincount(a["outcome"] + 1, minlength=5)
            counts[5] += int(a["out_of_bounds"].sum())
            row["episodes"] += n
            done, batch = done + n, batch + 1
        row["outcomes"] = {"none": int(counts[0])}
        row["outcomes"].update({c: int(counts[1 + i]) for i, c in enumerate(CUBE_NAMES)})
        row["outcomes"]["out_of_bounds"] = int(counts[-1])
        report.append(row)
    return report


def _markdown(report: list[dict[str, Any]], seed: int, num_envs: int, wall: float) -> str:
    import os

    lines = [
        f"Vector vs pymunk CubeTouch backends (seed {seed}, batches of {num_envs}, "
        f"load average {os.getloadavg()[0]:.2f}, wall {wall:.0f} s); env steps per CPU "
        "second of this process inside reset and step",
        "",
        "| layout | episodes | mismatches | outcomes (none/B/R/G/Y, oob) | pymunk steps/s "
        "| vector steps/s | speed-up |",
        "|---|---|---|---|---|---|---|",
    ]
    total = dict.fromkeys(("episodes", "mismatches", "ps", "pt", "vs", "vt"), 0.0)
    for r in report:
        o = r["outcomes"]
        ps, pt = r["pymunk_env_steps"], r["pymunk_cpu_seconds"]
        vs, vt = r["vector_env_steps"], r["vector_cpu_seconds"]
        lines.append(
            f"| {r['layout']} | {r['episodes']} | {r['mismatches']} | {o['none']}/{o['blue']}/"
            f"{o['red']}/{o['green']}/{o['yellow']}, {o['out_of_bounds']} | {ps / pt:,.0f} "
            f"| {vs / vt:,.0f} | {(vs / vt) / (ps / pt):.1f}x |"
        )
        for k, v in zip(
            ("episodes", "mismatches", "ps", "pt", "vs", "vt"),
            (r["episodes"], r["mismatches"], ps, pt, vs, vt),
            strict=True,
        ):
            total[k] += v
    rate_p, rate_v = total["ps"] / total["pt"], total["vs"] / total["vt"]
    lines.append(
        f"| **all** | {total['episodes']:.0f} | {total['mismatches']:.0f} | | {rate_p:,.0f} "
        f"| {rate_v:,.0f} | {rate_v / rate_p:.1f}x |"
    )
    return "\n".join(lines)


PROG = "ldmg bench backends"


@dataclass(frozen=True)
class VectorCheckCommand:
    """Check the vector backend against pymunk episode by episode (outcome, step,
    positions) and time both. --config FILE.json supplies any option."""

    episodes: int = 10_000
    seed: int = 0
    num_envs: int = 1000
    """episodes per batch"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        for name in ("episodes", "num_envs"):
            value = getattr(self, name)
            if isinstance(value, int) and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")


def parse(argv: list[str], prog: str = PROG) -> VectorCheckCommand:
    return parse_with_config(VectorCheckCommand, argv, prog)


def run(args: VectorCheckCommand) -> int:
    t0 = time.perf_counter()
    report = compare_backends(args.episodes, args.seed, args.num_envs)
    print(_markdown(report, args.seed, args.num_envs, time.perf_counter() - t0))
    return 1 if sum(r["mismatches"] for r in report) else 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg bench backends``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
