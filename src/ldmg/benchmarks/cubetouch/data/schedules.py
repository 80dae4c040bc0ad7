"""Demo schedules: which start states and target cubes a shard's collection attempts, in
order, and the shard's arrays built from the kept demos (shared by both backends)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Generator
from typing import Any

import numpy as np

from ldmg.benchmarks.cubetouch.data.expert import Demo
from ldmg.benchmarks.cubetouch.data.protocol import ProtocolConfig
from ldmg.benchmarks.cubetouch.data.store import STEP_KEYS
from ldmg.benchmarks.cubetouch.sim.layouts import LAYOUTS

__all__ = ["COUNTERS", "MAX_FAILURES", "OUTCOMES", "Schedule", "demo_schedule", "shard_arrays"]

MAX_FAILURES = 10  # tries per cube before its layout is dropped
OUTCOMES = ("ok", "wrong_cube", "too_early", "out_of_bounds", "timeout")
COUNTERS = (
    *(f"outcome_{k}" for k in OUTCOMES),
    "layouts_drawn",
    "layouts_dropped",
    "first_attempts",
    "first_attempt_successes",
    "unchecked_plans",
)


# A demo schedule is a generator: it yields (start state, target cube) for each attempt, is
# sent the attempt's Demo, and returns (the kept demos, their layout ids within the shard).
# collect_shard drives it with the pymunk env; collect_vector drives it with batched lanes.
Schedule = Generator[tuple[dict, int], Demo, tuple[list[Demo], np.ndarray]]


def shard_arrays(flat: list[Demo], layout_of: np.ndarray, tally: Counter) -> dict[str, Any]:
    """A shard file's arrays: the kept demos' steps, per-episode fields and the counters."""
    out: dict[str, Any] = {k: np.concatenate([getattr(d, k) for d in flat]) for k in STEP_KEYS}
    out["length"] = np.array([d.length for d in flat], np.int64)
    out["label"] = np.array([d.target for d in flat], np.int64)
    out["layout"] = np.asarray(layout_of, np.int64)
    out["waypoint"] = np.array([d.plan.waypoint is not None for d in flat], bool)
    for k in COUNTERS:
        out[k] = np.array(tally[k], np.int64)
    return out


def demo_schedule(
    proto: ProtocolConfig, rng: np.random.Generator, n_episodes: int, tally: Counter
) -> Schedule:
    """The protocol's demo schedule (see :data:`Schedule`), counting into ``tally``."""
    if proto.demo_schedule == "sequential":
        return _sequential(proto, rng, n_episodes, tally)
    return _per_layout(proto, rng, n_episodes, tally)


def _draw_start(proto: ProtocolConfig, rng: np.random.Generator, tally: Counter) -> dict:
    """A start state of the ``random`` layout, counted in ``tally``."""
    agent, cubes, angles = LAYOUTS["random"].sample(rng, **proto.layout_sample_kwargs())
    tally["layouts_drawn"] += 1
    return {"agent_pos": agent, "agent_vel": np.zeros(2), "cube_pos": cubes, "cube_angle": angles}


def _attempt(
    state: dict, target: int, tally: Counter, first: bool
) -> Generator[tuple[dict, int], Demo, Demo]:
    """One attempt from ``state`` toward ``target``: yields the request, is sent the Demo,
    counts it in ``tally`` and returns it."""
    demo = yield state, target
    tally[f"outcome_{demo.outcome}"] += 1
    tally["unchecked_plans"] += not demo.plan.checked
    if first:
        tally["first_attempts"] += 1
        tally["first_attempt_successes"] += demo.success
    return demo


def _per_layout(
    proto: ProtocolConfig, rng: np.random.Generator, n_episodes: int, tally: Counter
) -> Schedule:
    """This project's schedule: each layout is demonstrated toward all four cubes (labels
    0..3), up to 10 tries per cube; a layout where a cube fails 10 times is dropped whole."""
    kept: list[list[Demo]] = []
    while len(kept) < n_episodes // 4:
        state = _draw_start(proto, rng, tally)
        demos = []
        for target in range(4):
            for attempt in range(MAX_FAILURES):
                demo = yield from _attempt(state, target, tally, attempt == 0)
                if demo.success:
                    demos.append(demo)
                    break
            else:
                break
        if len(demos) < 4:
            tally["layouts_dropped"] += 1
            continue
        kept.append(demos)
    return [d for demos in kept for d in demos], np.repeat(np.arange(len(kept)), 4)


def _sequential(
    proto: ProtocolConfig, rng: np.random.Generator, n_episodes: int, tally: Counter
) -> Schedule:
    """DynaGuide's schedule: kept demo i targets cube i mod 4; a new layout is drawn before
    every demo with i mod 4 == 0 and after 10 failed tries in a row (counted as dropped; the
    demos already kept on it stay). Layout ids count the layouts that kept a demo."""
    flat: list[Demo] = []
    layout_of: list[int] = []
    n_ids, current = 0, -1
    state: dict = {}
    for i in range(n_episodes):
        if i % 4 == 0:
            state, current = _draw_start(proto, rng, tally), -1
        failures = 0
        while True:
            demo = yield from _attempt(state, i % 4, tally, failures == 0)
            if demo.success:
                break
            failures += 1
            if failures == MAX_FAILURES:
                tally["layouts_dropped"] += 1
                state, current, failures = _draw_start(proto, rng, tally), -1, 0
        if current < 0:
            current, n_ids = n_ids, n_ids + 1
        flat.append(demo)
        layout_of.append(current)
    return flat, np.asarray(layout_of)
