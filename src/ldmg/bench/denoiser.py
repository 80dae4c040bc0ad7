"""The denoiser against the machine's limit, side by side in one run.

    ldmg bench denoiser [--batches 1 50 500] [--threads 1] [--rounds 3] [--compile]
        [--placement] [--rollout-runs 50 --sequential-runs 10] [--out results/bench_denoiser]

For the policy's UNet (default: the shipped one) it reports the FLOPs per sample
(``torch.utils.flop_counter``), then times, interleaved in ``--rounds`` rounds on the same
thread(s) (torch.utils.benchmark medians, no grad):

- the batched denoiser call at each batch, today's path (``policy.denoise``), and the levers
  measured beside it: :class:`ldmg.models.fast.FastUnet1D` (channels-last, every convolution
  one matrix product), a frozen TorchScript trace of the UNet, and with ``--compile`` both
  under ``torch.compile`` (inductor, a fixed batch);
- a 1024^3 float32 GEMM, the thread's dense-product ceiling, so each path's GFLOP/s is also
  a fraction of it;
- Mish on one (B, 128, 16) activation: ``F.mish`` against its fused formulations.

Then the op split of today's call at the largest batch (torch.profiler self CPU time: conv,
Mish, GroupNorm, the rest), and optionally (``--placement``) two 1-thread worker processes
against one 2-thread process on the same batched call, and (``--rollout-runs``) one cell
batched against one rollout at a time (:mod:`ldmg.bench.rollouts`' measurement), restated
against the denoiser's per-sample ceiling. Every figure comes with the machine, its load
average before and after, torch's version and the thread count: on a shared machine the
figures are loaded-machine figures, and the report says so.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch.utils import benchmark

from ldmg.harness.cli import parse_with_config
from ldmg.harness.results import cpu_model
from ldmg.models.fast import FastUnet1D
from ldmg.models.io import load_policy

PROG = "ldmg bench denoiser"
GEMM_N = 1024
OP_FAMILIES = {"conv": ("convolution",), "mish": ("mish",), "group_norm": ("group_norm",)}


@dataclass(frozen=True)
class DenoiserBenchCommand:
    """The UNet's GFLOP/s at each batch against the same thread's GEMM, with the levers
    beside today's path. --config FILE.json supplies any option."""

    batches: tuple[int, ...] = (1, 50, 500)
    """batch sizes of the denoiser call"""
    threads: int = 1
    """torch intra-op threads of the timings"""
    rounds: int = 3
    """interleaved rounds (each path and the GEMM once per round); the median is reported"""
    min_run_time: float = 0.3
    """seconds per measurement (torch.utils.benchmark blocked_autorange)"""
    compile: bool = False
    """also time torch.compile (inductor) of today's path and of the fast path (minutes)"""
    trace: bool = True
    """also time a frozen TorchScript trace of the UNet"""
    placement: bool = False
    """also time two 1-thread worker processes against one 2-thread process"""
    placement_batch: int = 50
    """the batch of the placement and contention measurements"""
    contention: bool = False
    """also time the call on 2 threads against 1 (and 2 with OMP_WAIT_POLICY=PASSIVE) beside
    --busy single-thread busy loops started for it"""
    busy: int = 2
    """busy loops of the contention measurement"""
    rollout_runs: int = 50
    """episodes of the batched cell of the rollouts comparison (0: skip it)"""
    sequential_runs: int = 10
    """episodes run one at a time in the rollouts comparison (the first of the same cell)"""
    layout: str = "cube_blockade"
    """the cell of the rollouts comparison"""
    method: str = "ldmg"
    policy: Path | None = None
    """policy checkpoint directory (default: the shipped one)"""
    classifier: Path | None = None
    """classifier checkpoint directory of the rollouts comparison (default: the shipped one)"""
    out: Path | None = Path("results/bench_denoiser")
    """write OUT.md and OUT.json"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        if not self.batches or any(isinstance(b, int) and b < 1 for b in self.batches):
            raise ValueError(f"batches must be >= 1, got {self.batches}")
        if isinstance(self.busy, int) and self.busy < 0:
            raise ValueError(f"busy must be >= 0, got {self.busy}")
        for name in ("threads", "rounds", "placement_batch", "sequential_runs"):
            value = getattr(self, name)
            if isinstance(value, int) and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if isinstance(self.rollout_runs, int) and self.rollout_runs < 0:
            raise ValueError(f"rollout_runs must be >= 0, got {self.rollout_runs}")
        if isinstance(self.min_run_time, float | int) and not self.min_run_time > 0:
            raise ValueError(f"min_run_time must be > 0, got {self.min_run_time}")


def parse(argv: list[str], prog: str = PROG) -> DenoiserBenchCommand:
    return parse_with_config(DenoiserBenchCommand, argv, prog)


def machine_info() -> dict[str, Any]:
    """What a speed figure needs beside it: CPU, cores usable, load, torch, threads, date."""
    return {
        "cpu": cpu_model(),
        "machine": platform.machine(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cores": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "loadavg": list(os.getloadavg()),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def denoise_inputs(policy: Any, b: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """UNet inputs at batch b: noisy chunks (b, horizon, action_dim) at level k = 50 and the
    global condition of random observations (b, obs_horizon, obs_dim) in [-1, 1]."""
    cfg = policy.config
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, cfg.horizon, cfg.action_dim, generator=g)
    k = torch.full((b,), 50)
    obs = torch.rand(b, cfg.obs_horizon, cfg.obs_dim, generator=g) * 2 - 1
    return x, k, policy.encode_obs(obs)


def flops_per_sample(unet: torch.nn.Module, args: tuple[torch.Tensor, ...]) -> float:
    """FLOPs of one call of ``unet(*args)`` divided by its batch (torch.utils.flop_counter:
    convolutions and matrix products, 2 per multiply-add; elementwise ops not counted)."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        unet(*args)
    return fc.get_total_flops() / args[0].shape[0]


def _median(fn: Callable[[], Any], min_run_time: float, threads: int) -> float:
    timer = benchmark.Timer(stmt="fn()", globals={"fn": fn}, num_threads=threads)
    return timer.blocked_autorange(min_run_time=min_run_time).median


def _no_grad(fn: Callable[..., Any], args: tuple[Any, ...]) -> Callable[[], Any]:
    def call() -> Any:
        with torch.no_grad():
            return fn(*args)

    return call


def mish_variants() -> dict[str, Callable[[torch.Tensor], torch.Tensor]]:
    """``F.mish`` and two fused formulations of it (same values within float rounding)."""

    def tanh_softplus(x: torch.Tensor) -> torch.Tensor:
        return x * torch.tanh(F.softplus(x))

    def one_exp(x: torch.Tensor) -> torch.Tensor:
        # tanh(softplus(x)) = n / (n + 2), n = e^x (e^x + 2); mish(x) = x for large x.
        e = torch.exp(torch.clamp(x, max=20.0))
        n = e * (e + 2)
        return x * n / (n + 2)

    return {"F.mish": F.mish, "x*tanh(softplus(x))": tanh_softplus, "one exp": one_exp}


def op_split(fn: Callable[..., Any], args: tuple[Any, ...], reps: int = 3) -> dict[str, float]:
    """Share of torch.profiler's self CPU time of ``reps`` calls per op family (conv, mish,
    group_norm, other); the shares sum to 1."""
    from torch.profiler import ProfilerActivity, profile

    with torch.no_grad():
        fn(*args)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(reps):
                fn(*args)
    shares = dict.fromkeys([*OP_FAMILIES, "other"], 0.0)
    for ev in prof.key_averages():
        fam = next((f for f, keys in OP_FAMILIES.items() if any(k in ev.key for k in keys)), None)
        shares[fam or "other"] += float(ev.self_cpu_time_total)
    total = sum(shares.values())
    return {f: v / total for f, v in shares.items()} if total > 0 else shares


def gemm_shapes(fn: Callable[..., Any], args: tuple[Any, ...]) -> list[tuple[int, int, int]]:
    """(M, K, N) of every matrix product (aten::mm, aten::addmm) one call of ``fn(*args)``
    runs, from torch.profiler's recorded shapes."""
    from torch.profiler import ProfilerActivity, profile

    with torch.no_grad(), profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        fn(*args)
    shapes = []
    for ev in prof.events():
        if ev.name in ("aten::mm", "aten::addmm"):
            # addmm(bias, mat1, mat2, beta, alpha); mm(mat1, mat2)
            a, b = ev.input_shapes[1:3] if ev.name == "aten::addmm" else ev.input_shapes[:2]
            shapes.append((int(a[0]), int(a[1]), int(b[1])))
    return shapes


def gemms_alone(shapes: list[tuple[int, int, int]]) -> Callable[[], None]:
    """One call runs a product of each of ``shapes`` on random operands (out= buffers): the
    fast path's matrix products with nothing around them."""
    ops = [(torch.randn(m, k), torch.randn(k, n), torch.empty(m, n)) for m, k, n in shapes]

    def call() -> None:
        for a, b, out in ops:
            torch.mm(a, b, out=out)

    return call


def build_paths(policy: Any, compile: bool, trace: bool, batches: tuple[int, ...]) -> dict:
    """name -> (batch -> callable(x, k, cond) of the UNet). Today's path first."""
    unet = policy.unet
    fast = FastUnet1D(unet)
    paths: dict[str, Any] = {"today (eager)": unet, "fast (channels-last matmul)": fast}
    alone = {}
    for b in batches:
        call = gemms_alone(gemm_shapes(fast, denoise_inputs(policy, b)))
        alone[b] = lambda *args, call=call: call()
    paths["fast's matrix products alone (a bound)"] = alone
    if trace:
        traced = {}
        for b in batches:
            with torch.no_grad():
                tr = torch.jit.trace(unet, denoise_inputs(policy, b), check_trace=False)
                traced[b] = torch.jit.freeze(tr.eval())
        paths["TorchScript trace + freeze"] = traced
    if compile:
        paths["today + torch.compile"] = torch.compile(unet, dynamic=False)
        paths["fast + torch.compile"] = torch.compile(fast, dynamic=False)
    return paths


def _at(path: Any, b: int) -> Any:
    return path[b] if isinstance(path, dict) else path


def time_paths(
    policy: Any, paths: dict, batches: tuple[int, ...], rounds: int, mrt: float, threads: int
) -> tuple[dict, list[float], dict]:
    """Interleaved medians: ``times[name][b]`` (s per call), the GEMM's s per call of each
    round, and each path's largest deviation from today's output per batch."""
    a, b_ = torch.randn(GEMM_N, GEMM_N), torch.randn(GEMM_N, GEMM_N)
    inputs = {b: denoise_inputs(policy, b) for b in batches}
    runs: dict[str, dict[int, list[float]]] = {n: {b: [] for b in batches} for n in paths}
    gemm: list[float] = []
    err: dict[str, dict[int, float | None]] = {n: {} for n in paths}
    with torch.no_grad():
        for b in batches:
            ref = policy.unet(*inputs[b])
            for name, path in paths.items():
                out = _at(path, b)(*inputs[b])
                err[name][b] = None if out is None else float((out - ref).abs().max())
    for _ in range(rounds):
        gemm.append(_median(lambda: torch.mm(a, b_), mrt, threads))
        for b in batches:
            for name, path in paths.items():
                runs[name][b].append(_median(_no_grad(_at(path, b), inputs[b]), mrt, threads))
    times = {n: {b: statistics.median(ts) for b, ts in per.items()} for n, per in runs.items()}
    return times, gemm, err


def _placement_worker(args: tuple[str | None, int, int, float, Any, Any]) -> float:
    """A worker process: seconds per batched denoiser call on ``threads`` threads, timed
    after the start barrier so that both workers run at once."""
    policy_dir, threads, batch, seconds, barrier, _ = args
    torch.set_num_threads(threads)
    policy = load_policy(policy_dir)
    call = _no_grad(policy.unet, denoise_inputs(policy, batch))
    call()
    barrier.wait()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        call()
        n += 1
    return (time.perf_counter() - t0) / n


def placement(policy_dir: Path | None, batch: int, seconds: float = 3.0) -> dict[str, float]:
    """Samples per second of the batched call: two 1-thread processes at once against one
    2-thread process (spawned, so each starts its own OpenMP runtime)."""
    ctx = mp.get_context("spawn")
    path = None if policy_dir is None else str(policy_dir)
    out = {}
    for label, workers, threads in (("two 1-thread workers", 2, 1), ("one 2-thread process", 1, 2)):
        with ctx.Manager() as m:
            barrier = m.Barrier(workers)
            with ctx.Pool(workers) as pool:
                jobs = [(path, threads, batch, seconds, barrier, i) for i in range(workers)]
                per_call = pool.map(_placement_worker, jobs)
        out[label] = sum(batch / t for t in per_call)
    return out


def _threads_worker(args: tuple[str | None, int, tuple[int, ...], int, float]) -> dict:
    """Median seconds of the batched UNet call per thread count, interleaved rounds."""
    policy_dir, batch, threads, rounds, mrt = args
    policy = load_policy(policy_dir)
    call = _no_grad(policy.unet, denoise_inputs(policy, batch))
    times: dict[int, list[float]] = {n: [] for n in threads}
    for _ in range(rounds):
        for n in threads:
            torch.set_num_threads(n)
            times[n].append(_median(call, mrt, n))
    return {str(n): statistics.median(ts) for n, ts in times.items()}


def contention(
    policy_dir: Path | None, batch: int, busy: int, rounds: int, mrt: float
) -> dict[str, Any]:
    """The batched call on torch's default of 2 threads against 1 thread (interleaved), and
    on 2 threads with OMP_WAIT_POLICY=PASSIVE (OpenMP's threads sleep at once instead of
    spinning), each in a fresh spawned process (the wait policy is read when OpenMP loads),
    beside ``busy`` single-thread busy loops started here and stopped after."""
    import subprocess
    import sys

    ctx = mp.get_context("spawn")
    path = None if policy_dir is None else str(policy_dir)
    loops = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(busy)]
    out: dict[str, Any] = {"batch": batch, "busy_loops": busy, "load_before": os.getloadavg()}
    try:
        for label, policy_env, threads in (
            ("default wait policy", None, (2, 1)),
            ("OMP_WAIT_POLICY=PASSIVE", "PASSIVE", (2,)),
        ):
            old = os.environ.get("OMP_WAIT_POLICY")
            if policy_env:
                os.environ["OMP_WAIT_POLICY"] = policy_env
            try:
                with ctx.Pool(1) as pool:
                    out[label] = pool.apply(_threads_worker, ((path, batch, threads, rounds, mrt),))
            finally:
                if old is None:
                    os.environ.pop("OMP_WAIT_POLICY", None)
                else:
                    os.environ["OMP_WAIT_POLICY"] = old
    finally:
        for p in loops:
            p.kill()
            p.wait()
    out["load_after"] = os.getloadavg()
    return out


def rollouts_vs_ceiling(a: DenoiserBenchCommand, policy: Any) -> dict[str, Any]:
    """One cell batched (vector backend) against one rollout at a time (pymunk, the first
    ``sequential_runs`` episodes of the same cell), as :mod:`ldmg.bench.rollouts` runs it;
    with the denoiser's own per-sample speed-up at the batch (its ceiling)."""
    from ldmg.bench.rollouts import denoiser_ratio
    from ldmg.benchmarks.cubetouch.evaluation.models import load_models
    from ldmg.benchmarks.cubetouch.evaluation.rollout import EvalSettings, run_cell

    pol, clf, _ = load_models(a.policy, a.classifier)
    rates = {}
    for label, runs, batch, backend in (
        ("batched", a.rollout_runs, 0, "vector"),
        ("one at a time", a.sequential_runs, 1, "pymunk"),
    ):
        s = EvalSettings(batch=batch, backend=backend)
        r = run_cell(pol, clf, a.layout, a.method, runs, 0, s, progress=False)
        rates[label] = {"runs": runs, "wall_s": r.wall_s, "rollouts_per_s": runs / r.wall_s}
    speedup = rates["batched"]["rollouts_per_s"] / rates["one at a time"]["rollouts_per_s"]
    den = denoiser_ratio(pol, a.rollout_runs, min_run_time=a.min_run_time)
    return {
        "cell": f"{a.layout} / {a.method}, seed 0",
        "modes": rates,
        "speedup": speedup,
        "denoiser_ceiling": den["per_sample_ratio"],
        "fraction_of_ceiling": speedup / den["per_sample_ratio"],
    }


def run(a: DenoiserBenchCommand) -> int:
    torch.set_num_threads(a.threads)
    before = machine_info()
    policy = load_policy(a.policy)
    if policy.config.obs_type != "state":
        raise ValueError("ldmg bench denoiser times state-observation policies")
    batches = tuple(sorted(set(a.batches)))
    flops = flops_per_sample(policy.unet, denoise_inputs(policy, max(batches)))
    paths = build_paths(policy, a.compile, a.trace, batches)
    times, gemm, err = time_paths(policy, paths, batches, a.rounds, a.min_run_time, a.threads)
    gemm_s = statistics.median(gemm)
    gemm_gflops = 2 * GEMM_N**3 / gemm_s / 1e9
    big = max(batches)
    mish_x = torch.randn(big, 128, 16)
    mish = {}
    for _ in range(a.rounds):
        for name, f in mish_variants().items():
            mish.setdefault(name, []).append(
                _median(lambda f=f: f(mish_x), a.min_run_time, a.threads)
            )
    mish_ms = {n: 1e3 * statistics.median(ts) for n, ts in mish.items()}
    shares = op_split(policy.unet, denoise_inputs(policy, big))
    result: dict[str, Any] = {
        "command": PROG,
        "policy": {"sha256": policy.checkpoint["sha256"], "down_dims": policy.config.down_dims},
        "machine_before": before,
        "threads": a.threads,
        "rounds": a.rounds,
        "mflop_per_sample": flops / 1e6,
        "gemm": {
            "n": GEMM_N,
            "gflops": gemm_gflops,
            "gflops_rounds": [2 * GEMM_N**3 / t / 1e9 for t in gemm],
        },
        "paths": {
            name: {
                str(b): {
                    "ms": 1e3 * t,
                    "gflops": flops * b / t / 1e9,
                    "fraction_of_gemm": flops * b / t / 1e9 / gemm_gflops,
                    "max_abs_diff_to_today": err[name][b],
                }
                for b, t in per.items()
            }
            for name, per in times.items()
        },
        "per_sample_speedup": {
            name: {str(b): per[min(batches)] * b / (per[b] * min(batches)) for b in batches}
            for name, per in times.items()
        },
        "mish_ms": {"shape": [big, 128, 16], **mish_ms},
        "op_split": {"batch": big, **shares},
    }
    if a.placement:
        result["placement"] = {
            "batch": a.placement_batch,
            "samples_per_s": placement(a.policy, a.placement_batch),
        }
    if a.contention:
        result["contention"] = contention(
            a.policy, a.placement_batch, a.busy, a.rounds, a.min_run_time
        )
    if a.rollout_runs:
        result["rollouts"] = rollouts_vs_ceiling(a, policy)
    torch.set_num_threads(a.threads)
    result["machine_after"] = machine_info()
    text = report(result)
    print(text)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.with_suffix(".md").write_text(text + "\n")
        a.out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    return 0


def report(r: dict[str, Any]) -> str:
    """The markdown report of :func:`run`'s result."""
    m0, m1 = r["machine_before"], r["machine_after"]
    load = ", ".join(f"{v:.2f}" for v in m0["loadavg"])
    load1 = ", ".join(f"{v:.2f}" for v in m1["loadavg"])
    batches = list(next(iter(r["paths"].values())))
    lines = [
        f"# ldmg bench denoiser ({m0['date_utc']})",
        "",
        f"{m0['cpu']} ({m0['cpu_capability']}), {m0['cores']} cores ({m0['affinity']} usable), "
        f"torch {m0['torch']}, {r['threads']} thread(s); load average {load} before, "
        f"{load1} after (1, 5, 15 min). On a shared machine these are loaded-machine figures; "
        f"compare the rows of one run, not runs.",
        "",
        f"Policy sha256 {r['policy']['sha256'][:12]}..., UNet down_dims "
        f"{tuple(r['policy']['down_dims'])}: {r['mflop_per_sample']:.2f} MFLOP per sample "
        f"(torch.utils.flop_counter). Same-thread {r['gemm']['n']}^3 float32 GEMM: "
        f"{r['gemm']['gflops']:.1f} GFLOP/s (median of {r['rounds']} interleaved rounds: "
        + ", ".join(f"{g:.1f}" for g in r["gemm"]["gflops_rounds"])
        + ").",
        "",
        "| path | " + " | ".join(f"batch {b}: ms, GFLOP/s, of GEMM" for b in batches) + " | "
        "max abs diff to today |",
        "|---|" + "---|" * len(batches) + "---|",
    ]
    for name, per in r["paths"].items():
        cells = [
            f"{v['ms']:.2f}, {v['gflops']:.1f}, {100 * v['fraction_of_gemm']:.0f}%"
            for v in per.values()
        ]
        diffs = [v["max_abs_diff_to_today"] for v in per.values()]
        diff = "–" if None in diffs else f"{max(diffs):.1e}"
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {diff} |")
    lines += ["", "Per-sample speed-up of the batched call over batch " + batches[0] + ":"]
    for name, per in r["per_sample_speedup"].items():
        lines.append(f"- {name}: " + ", ".join(f"{v:.1f}x at {b}" for b, v in per.items()))
    sh, mi = r["op_split"], r["mish_ms"]
    shape = "x".join(str(s) for s in mi["shape"])
    lines += [
        "",
        f"Op split of today's call at batch {sh['batch']} (torch.profiler self CPU time): "
        f"conv {100 * sh['conv']:.0f}%, Mish {100 * sh['mish']:.0f}%, GroupNorm "
        f"{100 * sh['group_norm']:.0f}%, rest {100 * sh['other']:.0f}%.",
        "",
        f"Mish on one {shape} activation: "
        + ", ".join(f"{n} {v:.2f} ms" for n, v in mi.items() if n != "shape")
        + ".",
    ]
    if "placement" in r:
        p = r["placement"]
        lines += [
            "",
            f"Placement, batch {p['batch']}: "
            + ", ".join(f"{n} {v:.0f} samples/s" for n, v in p["samples_per_s"].items())
            + " (all at once on this machine's cores).",
        ]
    if "contention" in r:
        c = r["contention"]
        d, pas = c["default wait policy"], c["OMP_WAIT_POLICY=PASSIVE"]
        lines += [
            "",
            f"Contention, batch {c['batch']}, beside {c['busy_loops']} busy loops (load "
            f"{c['load_before'][0]:.1f} before, {c['load_after'][0]:.1f} after): "
            f"{1e3 * d['2']:.1f} ms on 2 threads, {1e3 * d['1']:.1f} ms on 1 thread, "
            f"{1e3 * pas['2']:.1f} ms on 2 threads with OMP_WAIT_POLICY=PASSIVE.",
        ]
    if "rollouts" in r:
        ro = r["rollouts"]
        md = ro["modes"]
        lines += [
            "",
            f"Rollouts ({ro['cell']}): batched {md['batched']['runs']} runs at "
            f"{md['batched']['rollouts_per_s']:.2f} rollouts/s, one at a time "
            f"{md['one at a time']['runs']} runs at {md['one at a time']['rollouts_per_s']:.2f} "
            f"rollouts/s: {ro['speedup']:.1f}x; the denoiser's own per-sample speed-up at batch "
            f"{md['batched']['runs']} is {ro['denoiser_ceiling']:.1f}x, so the loop is at "
            f"{100 * ro['fraction_of_ceiling']:.0f}% of the denoiser's ceiling.",
        ]
    return "\n".join(lines)


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg bench denoiser``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user
    error is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
