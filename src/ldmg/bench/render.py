"""Rendering the image latent cache's frames: the per-frame PIL reference against render_batch.

    ldmg bench render [--frames 100000] [--reference-frames 2000] [--size 32]
        [--workers 1] [--seed 0]

The frames come as :func:`ldmg.benchmarks.cubetouch.training.latent_data.build_latent_cache` feeds
them: episodes one after
the other (random start, the agent on a curved path of 8..87 steps to a touch of one cube,
the cubes still, states through float32 as the dataset stores them), each followed by its
touch frame (the touched cube nudged), in batches of 4096 through
:func:`ldmg.benchmarks.cubetouch.scorers.latent.encoder.render_frames` with ``--workers`` processes.
The reference,
:func:`ldmg.benchmarks.cubetouch.sim.render.render_state` frame by frame, runs on the first
``--reference-frames`` frames, which both must render identically. Prints frames/s of both
and the time extrapolated to the 1.0M-frame cache.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ldmg.benchmarks.cubetouch.sim.constants import AGENT_RADIUS, CUBE_SIZE
from ldmg.benchmarks.cubetouch.sim.layouts import LAYOUTS
from ldmg.benchmarks.cubetouch.sim.render import render_state
from ldmg.harness.cli import parse_with_config

CACHE_FRAMES = 1_000_000
BATCH = 4096  # build_latent_cache's default batch


def episode_frames(n_frames: int, seed: int = 0) -> dict[str, np.ndarray]:
    """About ``n_frames`` episode-like states in cache order: agent_pos (N, 2), cube_pos
    (N, 4, 2), cube_angle (N, 4) float64, the cubes fixed within an episode but for its
    last (touch) frame."""
    rng = np.random.default_rng(seed)
    agent, cubes, angles = [], [], []
    total = 0
    while total < n_frames:
        start, xy, ang = LAYOUTS["random"].sample(rng)
        target = rng.integers(4)
        away = start - xy[target]
        contact = xy[target] + away / np.linalg.norm(away) * (AGENT_RADIUS + 0.5 * CUBE_SIZE)
        bend = 0.5 * (start + contact) + rng.normal(0.0, 40.0, 2)
        t = np.linspace(0.0, 1.0, int(rng.integers(8, 88)))[:, None]
        path = (1 - t) ** 2 * start + 2 * t * (1 - t) * bend + t**2 * contact
        touched_xy, touched_ang = xy.copy(), ang.copy()
        touched_xy[target] -= away / np.linalg.norm(away) * rng.uniform(0.1, 2.0)
        touched_ang[target] += rng.normal(0.0, 0.02)
        agent += [path, contact[None]]
        cubes += [np.broadcast_to(xy, (len(t), 4, 2)), touched_xy[None]]
        angles += [np.broadcast_to(ang, (len(t), 4)), touched_ang[None]]
        total += len(t) + 1
    stored = {
        "agent_pos": np.concatenate(agent),
        "cube_pos": np.concatenate(cubes),
        "cube_angle": np.concatenate(angles),
    }
    return {k: v.astype(np.float32).astype(np.float64) for k, v in stored.items()}


PROG = "ldmg bench render"


@dataclass(frozen=True)
class PerfRenderCommand:
    """The per-frame PIL renderer against render_batch on the latent cache's frames (speed,
    pixel equality). --config FILE.json supplies any option."""

    frames: int = 100_000
    """frames for render_batch"""
    reference_frames: int = 2000
    """frames for the per-frame reference (both must render them identically)"""
    size: int = 32
    """image side (px)"""
    workers: int = 1
    """render processes (the cache: 2)"""
    seed: int = 0
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        for name in ("frames", "reference_frames", "size", "workers"):
            value = getattr(self, name)
            if isinstance(value, int) and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")


def parse(argv: list[str], prog: str = PROG) -> PerfRenderCommand:
    return parse_with_config(PerfRenderCommand, argv, prog)


def run(a: PerfRenderCommand) -> int:
    from ldmg.benchmarks.cubetouch.scorers.latent.encoder import render_frames

    s = episode_frames(max(a.frames, a.reference_frames), a.seed)
    agent, cubes, angles = s["agent_pos"], s["cube_pos"], s["cube_angle"]
    n_ref = a.reference_frames
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs", flush=True)

    t0, c0 = time.perf_counter(), time.process_time()
    ref = np.stack([render_state(agent[i], cubes[i], angles[i], a.size) for i in range(n_ref)])
    t_ref, c_ref = (time.perf_counter() - t0) / n_ref, (time.process_time() - c0) / n_ref

    t0, c0 = time.perf_counter(), time.process_time()
    new = [
        render_frames(
            agent[b : b + BATCH], cubes[b : b + BATCH], angles[b : b + BATCH], a.size, a.workers
        )
        for b in range(0, a.frames, BATCH)
    ]
    t_new, c_new = (time.perf_counter() - t0) / a.frames, (time.process_time() - c0) / a.frames
    got = np.concatenate(new)[:n_ref].transpose(0, 2, 3, 1)
    differing = int((got != ref).any(-1).sum())

    print(f"load average after: {os.getloadavg()[0]:.2f}")
    print(
        f"{a.frames} frames at {a.size} x {a.size}, {a.workers} worker(s), "
        f"{len(np.unique(cubes[: a.frames].reshape(-1, 8), axis=0))} cube configurations"
    )
    for label, t, c in [("render_state per frame", t_ref, c_ref), ("render_batch", t_new, c_new)]:
        print(
            f"{label}: {1 / t:,.0f} frames/s, {CACHE_FRAMES:,} frames in {CACHE_FRAMES * t:.1f} s "
            f"(this process's CPU time: {CACHE_FRAMES * c:.1f} s)"
        )
    print(
        f"speed-up {t_ref / t_new:.1f}x; pixels differing on the first {n_ref} frames: {differing}"
    )
    return int(differing != 0)


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg bench render``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
