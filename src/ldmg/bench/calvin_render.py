"""CPU time of one static-camera frame of CALVIN's table D per render size
(``ldmg bench calvin-render``)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ldmg.benchmarks.calvin.sim.render import StaticRenderer
from ldmg.benchmarks.calvin.sim.scene import INITIAL_JOINTS
from ldmg.harness.cli import parse_typed


def _states(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n states near the fixed start: jittered arm joints, articulations drawn in range."""
    rng = np.random.default_rng(seed)
    robot = np.zeros((n, 15))
    robot[:, 6] = 0.08
    robot[:, 7:14] = np.asarray(INITIAL_JOINTS) + 0.2 * rng.standard_normal((n, 7))
    scene = np.zeros((n, 6))
    scene[:, 0] = rng.uniform(0, 0.28, n)
    scene[:, 1] = rng.uniform(0, 0.22, n)
    scene[:, 4:6] = rng.integers(0, 2, (n, 2))
    return robot, scene


def measure(sizes: tuple[int, ...], frames: int = 40, seed: int = 0) -> dict[int, dict[str, Any]]:
    """CPU (``process_time``) and wall ms per frame at each size: ``frames`` states rendered
    once each after one warm-up frame."""
    robot, scene = _states(frames, seed)
    out = {}
    for size in sizes:
        r = StaticRenderer(size)
        r.render(robot[:1], scene[:1])
        c0, t0 = time.process_time(), time.perf_counter()
        r.render(robot, scene)
        out[int(size)] = {
            "cpu_ms": 1000 * (time.process_time() - c0) / frames,
            "wall_ms": 1000 * (time.perf_counter() - t0) / frames,
            "frames": frames,
        }
        r.close()
    return out


@dataclass(frozen=True)
class CalvinRenderCommand:
    """CPU and wall time of one static-camera frame of CALVIN's table D at each size."""

    sizes: tuple[int, ...] = (32, 48, 64, 84, 128, 200)
    """render sizes (pixels, square)"""
    frames: int = 40
    """frames per size, in [1, 10000]"""

    def __post_init__(self) -> None:
        if not self.sizes or any(not 8 <= s <= 1024 for s in self.sizes):
            raise ValueError(f"sizes must be in [8, 1024], got {self.sizes}")
        if not 1 <= self.frames <= 10_000:
            raise ValueError(f"frames must be in [1, 10000], got {self.frames}")


PROG = "ldmg bench calvin-render"


def parse(argv: list[str], prog: str = PROG) -> CalvinRenderCommand:
    return parse_typed(CalvinRenderCommand, argv, prog)


def run(cmd: CalvinRenderCommand) -> int:
    import os

    load = os.getloadavg()
    res = measure(cmd.sizes, cmd.frames)
    print(f"load average at start {load[0]:.2f}, at end {os.getloadavg()[0]:.2f}")
    print("| size (px) | CPU ms / frame | wall ms / frame |\n|---|---|---|")
    for s, r in res.items():
        print(f"| {s} | {r['cpu_ms']:.1f} | {r['wall_ms']:.1f} |")
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg bench calvin-render``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user
    error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
