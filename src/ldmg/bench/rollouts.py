"""Batched evaluation against one rollout at a time, side by side in one run.

    ldmg bench rollouts [--layout cube_blockade --method ldmg --runs 50]
        [--sequential-runs N] [--threads 1] [--compiled] [--out results/bench_rollouts.md]

Both modes run the same cell (same layout, method, settings, seed, so the same start
states): batched on the vectorised backend, and one at a time on the pymunk reference env,
as DynaGuide's scripts run (a batch of one). Reports rollouts and env steps per second for
each, the speed-up, and the profile's top entries of the batched run (what is left to cut).
It also times one denoiser call at batch 1 and at batch ``--runs`` (:func:`denoiser_ratio`):
the per-sample speed-up the UNet alone allows, a ceiling on the rollouts' speed-up since the
denoiser is most of both modes' time, with the shares of the batched call's time per op
family and the speed-up left were everything but the convolutions free. ``--compiled`` also
times ``torch.compile`` of the denoiser in both modes.
"""

from __future__ import annotations

import cProfile
import io
import platform
import pstats
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.utils import benchmark

from ldmg.benchmarks.cubetouch.evaluation.models import load_models
from ldmg.benchmarks.cubetouch.evaluation.rollout import METHODS, EvalSettings, run_cell
from ldmg.harness.cli import parse_with_config

PROG = "ldmg bench rollouts"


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
    compiled: bool = False
    """also time torch.compile(policy.denoise) at batch 1 and --runs (needs a C++ compiler)"""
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


def _denoise_inputs(policy: torch.nn.Module, b: int) -> tuple[torch.Tensor, ...]:
    """Noisy chunks (b, horizon, action_dim) at level k = 50 and the conditioning of random
    observations (b, obs_horizon, obs_dim) in [-1, 1]."""
    cfg = policy.config
    x = torch.randn(b, cfg.horizon, cfg.action_dim)
    k = torch.full((b,), 50)
    cond = policy.make_cond(torch.rand(b, cfg.obs_horizon, cfg.obs_dim) * 2 - 1)
    return x, k, cond


def _median_time(fn, args: tuple[torch.Tensor, ...], min_run_time: float) -> float:
    """Median seconds per call of ``fn(*args)`` without grad (torch.utils.benchmark's
    blocked autorange, on the command's torch threads), after one untimed call (which is
    where ``torch.compile`` compiles)."""

    def call() -> None:
        with torch.no_grad():
            fn(*args)

    call()
    timer = benchmark.Timer(
        stmt="call()", globals={"call": call}, num_threads=torch.get_num_threads()
    )
    return timer.blocked_autorange(min_run_time=min_run_time).median


# Op families of the UNet's own time at the large batch (torch.profiler's self CPU time).
OP_FAMILIES = {"conv": ("convolution",), "mish": ("mish",), "group_norm": ("group_norm",)}


def _op_shares(fn, args: tuple[torch.Tensor, ...], reps: int) -> dict[str, float]:
    """Share of self CPU time of ``reps`` calls of ``fn(*args)`` per op family of
    :data:`OP_FAMILIES` (the rest under ``"other"``); the shares sum to 1."""
    from torch.profiler import ProfilerActivity, profile

    with torch.no_grad():
        fn(*args)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(reps):
                fn(*args)
    total, shares = 0.0, dict.fromkeys([*OP_FAMILIES, "other"], 0.0)
    for ev in prof.key_averages():
        t = float(ev.self_cpu_time_total)
        total += t
        fam = next((f for f, keys in OP_FAMILIES.items() if any(k in ev.key for k in keys)), None)
        shares[fam or "other"] += t
    return {f: v / total for f, v in shares.items()} if total > 0 else shares


def denoiser_ratio(
    policy: torch.nn.Module, batch: int, min_run_time: float = 1.0, compiled: bool = False
) -> dict:
    """Seconds of one call of ``policy.denoise`` (no grad) at batch 1 and at ``batch``, and
    the per-sample speed-up ``t1 / (t_batch / batch)``, for a state-observation policy.
    Inputs: noisy chunks (B, horizon, action_dim) at level k = 50, conditioned on random
    observations (B, obs_horizon, obs_dim) in [-1, 1]; each time is the median over at least
    ``min_run_time`` seconds of calls (torch.utils.benchmark).

    Also the shares of the batched call's time per op family (``shares``: conv, mish,
    group_norm, other) and ``conv_ceiling = t1 * batch / (t_batch * shares["conv"])``: the
    per-sample speed-up if everything but the convolutions cost nothing at ``batch`` and the
    batch-1 call stayed as it is. With ``compiled``, the same two timings of
    ``torch.compile(policy.denoise)`` (inductor; needs a C++ compiler) as ``t1_compiled_s``
    and ``tbatch_compiled_s``."""
    x1, xb = _denoise_inputs(policy, 1), _denoise_inputs(policy, int(batch))
    t1 = _median_time(policy.denoise, x1, min_run_time)
    tb = _median_time(policy.denoise, xb, min_run_time)
    shares = _op_shares(policy.denoise, xb, 3)
    out: dict = {
        "batch": int(batch),
        "t1_s": t1,
        "tbatch_s": tb,
        "per_sample_ratio": t1 * batch / tb,
        "shares": shares,
        "conv_ceiling": t1 * batch / (tb * shares["conv"]) if shares["conv"] > 0 else float("inf"),
    }
    if compiled:
        fn = torch.compile(policy.denoise, dynamic=False)
        out["tbatch_compiled_s"] = _median_time(fn, xb, min_run_time)
        out["t1_compiled_s"] = _median_time(fn, x1, min_run_time)
    return out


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
    den = denoiser_ratio(policy, a.runs, compiled=a.compiled) if state_policy else None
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
        *(_denoiser_lines(den) if den else ["One denoiser call: not timed (state policy only)."]),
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


def _denoiser_lines(den: dict) -> list[str]:
    """The report's paragraph on one denoiser call (:func:`denoiser_ratio`'s result)."""
    sh = den["shares"]
    lines = [
        f"One denoiser call (no grad): {1e3 * den['t1_s']:.2f} ms at batch 1, "
        f"{1e3 * den['tbatch_s']:.1f} ms at batch {den['batch']}: "
        f"{den['per_sample_ratio']:.1f}x per sample, the ceiling the UNet alone allows. "
        f"Of the batched call's time, convolutions take {100 * sh['conv']:.0f}%, Mish "
        f"{100 * sh['mish']:.0f}%, GroupNorm {100 * sh['group_norm']:.0f}%, the rest "
        f"{100 * sh['other']:.0f}% (torch.profiler, self CPU time). Were everything but the "
        f"convolutions free at batch {den['batch']}, and the batch-1 call as it is, the "
        f"per-sample speed-up would be {den['conv_ceiling']:.1f}x.",
    ]
    if "t1_compiled_s" in den:
        c1, cb = den["t1_compiled_s"], den["tbatch_compiled_s"]
        lines += [
            "",
            f"Compiled (torch.compile, inductor): {1e3 * c1:.2f} ms at batch 1, {1e3 * cb:.1f} ms "
            f"at batch {den['batch']}: {c1 * den['batch'] / cb:.1f}x per sample compiled in both "
            f"modes, {den['t1_s'] * den['batch'] / cb:.1f}x with the batch-1 call left eager.",
        ]
    return lines


def _profile_rows(text: str) -> list[str]:
    """The table part of a pstats report (header line onwards), paths shortened."""
    lines = text.splitlines()
    start = next((i for i, ln in enumerate(lines) if ln.strip().startswith("ncalls")), 0)
    return [ln.replace(str(Path(torch.__file__).parent.parent), "") for ln in lines[start:] if ln]


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg bench rollouts``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
