"""``ldmg cubes collect --backend pymunk``: one shard of demonstrations on the pymunk env."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from ldmg.benchmarks.cubetouch.data.expert import MAX_DEMO_STEPS, BezierExpert, run_demo
from ldmg.benchmarks.cubetouch.data.protocol import ProtocolConfig, get_protocol
from ldmg.benchmarks.cubetouch.data.schedules import demo_schedule, shard_arrays
from ldmg.harness.shards import shard_path, write_atomic_npz

__all__ = ["collect_shard", "work"]


def collect_shard(
    seed: int, shard_index: int, n_episodes: int, protocol: str | ProtocolConfig = "ldmg"
) -> dict[str, Any]:
    """Collect one shard (``n_episodes`` a multiple of 4) under ``protocol``'s expert, contact
    rule and demo schedule. Returns per-step arrays (the keys of :data:`STEP_KEYS`),
    per-episode ``length``, ``label``, ``layout`` (index of the kept layout inside the
    shard), ``waypoint`` (the plan bent through a waypoint), and counters."""
    from ldmg.benchmarks.cubetouch.sim.env import CubeTouchEnv

    proto = get_protocol(protocol)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(shard_index)]))
    env = CubeTouchEnv(obs_mode="state", max_episode_steps=MAX_DEMO_STEPS, **proto.env_kwargs())
    expert = BezierExpert(**proto.expert_options())
    tally: Counter[str] = Counter()
    schedule = demo_schedule(proto, rng, n_episodes, tally)
    try:
        request = next(schedule)
        while True:
            state, target = request
            request = schedule.send(run_demo(env, target, rng, expert, start_state=state))
    except StopIteration as stop:
        flat, layout_of = stop.value
    env.close()
    return shard_arrays(flat, layout_of, tally)


def work(job: tuple[int, int, int, str, dict]) -> tuple[int, int]:
    seed, s, n, shard_dir, protocol = job
    arrays = collect_shard(seed, s, n, protocol)
    write_atomic_npz(shard_path(Path(shard_dir), s), arrays)
    return s, n
