"""Batched evaluation against one rollout at a time, side by side in one run.

    python -m ldmg.cubes.perf [--layout cube_blockade --method ldmg --runs 50]
        [--sequential-runs N] [--threads 1] [--out results/bench_rollouts.md]

Both modes run the same cell (same layout, method, settings, seed, so the same start
states): batched on the vectorised backend, and one at a time on the pymunk reference env,
as DynaGuide's scripts run (a batch of one). Reports rollouts and env steps per second for
each, the speed-up, and the profile's top entries of the batched run (what is left to cut).
It also times one denoiser call at batch 1 and at batch ``--runs`` (:func:`denoiser_ratio`):
the per-sample speed-up the UNet alone allows, a ceiling on the rollouts' speed-up since the
denoiser is most of both modes' time.
"""

from __future__ import annotations

import cProfile
import io
import platform
import pstats
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from ldmg.cubes.evaluation.models import load_models
from ldmg.cubes.evaluation.rollout import METHODS, EvalSettings, run_cell
from ldmg.harness.cli import module_main, parse_with_config

PROG = "python -m ldmg.cubes.perf"


@dataclass(frozen=True)
class PerfCommand:
    """One cell batched on the vector backend against one rollout at a time on pymunk, with
    a profile of the batched run. --config FILE.json supplies any option."""

    layout: str = "cube_blockade"
    """a built-in layout or a layout JSON file"""
    method: str = "ldmg"
    """the guidance method (none, additive, perp_neg, ldmg, ...)"""
    runs: int = 50
    """episodes in the batched run"""
    sequential_runs: int | None = None
    """episodes run one at a time (default: --runs; the first of the same cell)"""
    seed: int = 0
    threads: int = 1
    """torch threads"""
    policy: Path | None = None
    """policy checkpoint directory (default: the bundled one)"""
    classifier: Path | None = None
    """classifier checkpoint directory (default: the bundled one)"""
    out: Path | None = None
    """also write the report (markdown)"""
    profile_top: int = 15
    """profile entries to report"""
    profile_runs: int = 100
    """episodes of the profiled run"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        if isinstance(self.method, str) and self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        for name in ("runs", "sequential_runs", "threads", "profile_top", "profile_runs"):
            value = getattr(self, name)
            if isinstance(value, int) and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")


def parse(argv: list[str], prog: str = PROG) -> PerfCommand:
    return parse_with_config(PerfCommand, argv, prog)


def main(argv: list[str] | None = None) -> int:
    return module_main(PROG, parse, run, argv)


def denoiser_ratio(policy: torch.nn.Module, batch: int, reps: int = 5) -> dict[str, float]:
    """Seconds of one call of ``policy.denoise`` (no grad) at batch 1 and at ``batch``, and
    the per-sample speed-up ``t1 / (t_batch / batch)``, for a state-observation policy.
    Inputs: noisy chunks (B, horizon, action_dim) at level k = 50, conditioned on random
    observations (B, obs_horizon, obs_dim) in [-1, 1]; each size is warmed up
    once, then the fastest of ``reps`` rounds (of 20 calls at batch 1, 1 call at ``batch``)
    is kept."""
    cfg = policy.config

    def timed(b: int, calls: int) -> float:
        x = torch.randn(b, cfg.horizon, cfg.action_dim)
        k = torch.full((b,), 50)
        cond = policy.make_cond(torch.rand(b, cfg.obs_horizon, cfg.obs_dim) * 2 - 1)
        with torch.no_grad():
            policy.denoise(x, k, cond)
            best = float("inf")
            for _ in range(reps):
                t = time.perf_counter()
                for _ in range(calls):
                    policy.denoise(x, k, cond)
                best = min(best, (time.perf_counter() - t) / calls)
        return best

    t1, tb = timed(1, 20), timed(int(batch), 1)
    return {"batch": int(batch), "t1_s": t1, "tbatch_s": tb, "per_sample_ratio": t1 * batch / tb}


def run(a: PerfCommand) -> int:
    torch.set_num_threads(a.threads)
    policy, classifier, _ = load_models(a.policy, a.classifier)
    rows = []
    seq = a.sequential_runs or a.runs
    modes = [("batched, vector", a.runs, 0, "vector"), ("one at a time, pymunk", seq, 1, "pymunk")]
    for label, runs, batch, backend in modes:
        s = EvalSettings(batch=batch, backend=backend)
        r = run_cell(policy, classifier, a.layout, a.method, runs, a.seed, s, progress=True)
        steps = int(r.steps.sum())
        rows.append((label, runs, r.wall_s, runs / r.wall_s, steps / r.wall_s))
        print(f"{label}: {runs} rollouts in {r.wall_s:.1f} s", flush=True)
    # The profile is a separate, smaller batched run (the profiler slows Python calls down).
    prof = cProfile.Profile()
    prof.enable()
    run_cell(policy, classifier, a.layout, a.method, a.profile_runs, a.seed, EvalSettings())
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(a.profile_top)
    profile_text = buf.getvalue()
    speedup = rows[0][3] / rows[1][3]
    state_policy = getattr(getattr(policy, "config", None), "obs_type", None) == "state"
    den = denoiser_ratio(policy, a.runs) if state_policy else None
    text = [
        f"{a.layout} / {a.method}, paper settings, seed {a.seed}; torch {torch.__version__}, "
        f"{a.threads} thread(s), {platform.machine()}",
        "",
        "| mode | rollouts | wall (s) | rollouts/s | env steps/s |",
        "|---|---|---|---|---|",
        *[f"| {lab} | {n} | {w:.1f} | {rps:.2f} | {sps:.0f} |" for lab, n, w, rps, sps in rows],
        "",
        f"Speed-up of batched over one at a time: {speedup:.1f}x (rollouts per second), "
        f"{rows[0][4] / rows[1][4]:.1f}x (env steps per second).",
        "",
        (
            f"One denoiser call (no grad): {1e3 * den['t1_s']:.2f} ms at batch 1, "
            f"{1e3 * den['tbatch_s']:.1f} ms at batch {den['batch']}: "
            f"{den['per_sample_ratio']:.1f}x per sample, the ceiling the UNet alone allows."
            if den
            else "One denoiser call: not timed (a state-observation policy only)."
        ),
        "",
        f"Top {a.profile_top} entries of the profile of a batched run of {a.profile_runs} "
        "episodes (by own time; the profiler's overhead inflates small Python calls):",
        "",
        "```",
        *_profile_rows(profile_text),
        "```",
    ]
    out = "\n".join(text)
    print(out)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(out + "\n")
    return 0


def _profile_rows(text: str) -> list[str]:
    """The table part of a pstats report (header line onwards), paths shortened."""
    lines = text.splitlines()
    start = next((i for i, ln in enumerate(lines) if ln.strip().startswith("ncalls")), 0)
    return [ln.replace(str(Path(torch.__file__).parent.parent), "") for ln in lines[start:] if ln]


if __name__ == "__main__":
    raise SystemExit(main())
