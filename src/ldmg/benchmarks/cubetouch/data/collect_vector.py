"""``ldmg cubes collect --backend vector``: the same demonstrations as the pymunk backend, batched.

Each shard is a *lane*: the shard's procedure of :func:`~ldmg.benchmarks.cubetouch.data.collect_pymunk.collect_shard`
under its protocol (the ``ldmg`` schedule: draw a layout, try each cube up to
``MAX_FAILURES`` times, drop the layout if one cube keeps failing; or DynaGuide's sequential
one) written as a generator over the shard's own generator
``default_rng(SeedSequence([seed, shard]))``. A lane yields one candidate demo at a time and
is sent its result; the candidates of all lanes in flight are stepped together in one
:class:`~ldmg.benchmarks.cubetouch.sim.vector.VectorCubeTouch` (exact, so the outcomes are the pymunk env's).

The expert is open-loop until contact, so a candidate's actions are known before it runs,
except for how many of its noise draws ``run_demo`` makes (one per step taken): the lane saves
its generator's state, draws the noise of all ``MAX_DEMO_STEPS`` steps, and once the candidate
has ended after ``T`` steps restores the state and draws ``T`` steps' noise again, leaving the
generator exactly where ``run_demo`` leaves it. Hence every shard file, and the assembled
store, is array-equal to the pymunk backend's for the same seed and shard size.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Generator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ldmg.benchmarks.cubetouch.data.expert import (
    _DENSE,
    CLEARANCE,
    MAX_DEMO_STEPS,
    MAX_PLAN_POINTS,
    MAX_PLAN_TRIES,
    PLAN_TOUCH_STEP,
    POINTS_PER_UNIT,
    BezierExpert,
    Demo,
    Plan,
    box_distance,
)
from ldmg.benchmarks.cubetouch.data.protocol import ProtocolConfig, get_protocol
from ldmg.benchmarks.cubetouch.data.schedules import demo_schedule, shard_arrays
from ldmg.benchmarks.cubetouch.sim.constants import AGENT_RADIUS, CUBE_MARGIN, WORLD, px_to_action
from ldmg.benchmarks.cubetouch.sim.vector import VectorCubeTouch
from ldmg.harness.shards import shard_path, write_atomic_npz

__all__ = ["collect_lanes", "plan", "run_jobs"]

_CHUNK = 16  # plan tries built and checked together

_STATE_KEYS = ("agent_pos", "agent_vel", "cube_pos", "cube_angle")
# What a lane is sent back for a candidate: steps taken, touched cube index (or -1), whether
# it left the arena, and the states before each action (the keys of _STATE_KEYS, (T, ...)).
Result = tuple[int, int, bool, dict[str, np.ndarray]]
Request = tuple[dict[str, np.ndarray], np.ndarray]


def plan(
    expert: BezierExpert, state: dict[str, np.ndarray], target: int, rng: np.random.Generator
) -> Plan:
    """``expert.plan(state, target, rng)``: the same plan and the same generator state after,
    found faster. The straight path is the same at every try, so it is built and checked once;
    the bent tries are built and checked in chunks of growing size, numpy over a chunk's tries
    in the expert's elementwise operations (every try's points and verdict are the expert's).
    A chunk draws its tries' coins and waypoints one by one as ``draw_path`` does; when a try
    passes, the generator is put back and the draws up to that try are made again."""
    if (expert.plan_checks, expert.waypoint, expert.path_length) != ("ldmg", "arena", "arc"):
        return expert.plan(state, target, rng)  # the fast path knows the ldmg expert only
    agent_xy = np.asarray(state["agent_pos"], np.float64)
    cube_xy = np.asarray(state["cube_pos"], np.float64)
    cube_angle = np.asarray(state["cube_angle"], np.float64)
    goal = cube_xy[target]
    t = np.linspace(0.0, 1.0, _DENSE)[:, None]
    lo, hi = CUBE_MARGIN, WORLD - CUBE_MARGIN

    def resample(curve: np.ndarray, cum: np.ndarray) -> np.ndarray:
        length = cum[-1]
        n = max(1, int(POINTS_PER_UNIT * length / (WORLD / 2)))
        s = length * np.arange(1, n + 1) / n
        return np.stack([np.interp(s, cum, curve[:, 0]), np.interp(s, cum, curve[:, 1])], -1)

    def cumulative(curve: np.ndarray) -> np.ndarray:  # (..., D, 2) -> (..., D)
        step = np.diff(curve, axis=-2)
        seg = np.hypot(step[..., 0], step[..., 1])
        zero = np.zeros((*seg.shape[:-1], 1))
        return np.concatenate([zero, np.cumsum(seg, axis=-1)], axis=-1)

    def ok(points: np.ndarray) -> bool:  # BezierExpert.plan_ok
        if len(points) > MAX_PLAN_POINTS:
            return False
        dist = box_distance(points, cube_xy, cube_angle)
        hits = np.flatnonzero(dist[:, target] < AGENT_RADIUS)
        if len(hits) == 0 or hits[0] + 1 < PLAN_TOUCH_STEP:
            return False
        others = np.delete(dist[: hits[0] + 1], target, axis=1)
        return bool(np.all(others >= AGENT_RADIUS + CLEARANCE))

    line = agent_xy + t * (goal - agent_xy)
    straight = resample(line, cumulative(line))
    straight_ok = ok(straight)
    done, size = 0, 2
    while done < MAX_PLAN_TRIES:
        size = min(2 * size, _CHUNK, MAX_PLAN_TRIES - done)
        saved = rng.bit_generator.state
        waypoints = [
            rng.uniform(lo, hi, size=2) if rng.random() < expert.waypoint_prob else None
            for _ in range(size)
        ]
        bent = [k for k, w in enumerate(waypoints) if w is not None]
        paths: dict[int, np.ndarray] = {}
        passed: list[int] = []
        if straight_ok and len(bent) < size:
            passed.append(next(k for k, w in enumerate(waypoints) if w is None))
        if bent:
            wp = np.stack([waypoints[k] for k in bent])[:, None, :]
            curves = (1 - t) ** 2 * agent_xy + 2 * (1 - t) * t * wp + t**2 * goal
            cums = cumulative(curves)
            for j, k in enumerate(bent):
                if passed and k > passed[0]:
                    break
                paths[k] = resample(curves[j], cums[j])
                if ok(paths[k]):
                    passed.append(k)
                    break
        if passed:
            k = min(passed)
            rng.bit_generator.state = saved
            for _ in range(k + 1):
                if rng.random() < expert.waypoint_prob:
                    rng.uniform(lo, hi, size=2)
            return Plan(paths.get(k, straight), waypoints[k], done + k + 1, True)
        done += size
    last = waypoints[-1]
    if last is None:
        return Plan(straight, None, MAX_PLAN_TRIES, False)
    curve = (1 - t) ** 2 * agent_xy + 2 * (1 - t) * t * last + t**2 * goal
    return Plan(resample(curve, cumulative(curve)), last, MAX_PLAN_TRIES, False)


def _candidate(
    state: dict[str, np.ndarray], target: int, rng: np.random.Generator, expert: BezierExpert
) -> Generator[Request, Result, Demo]:
    """``run_demo`` as a generator: yields the start state and all MAX_DEMO_STEPS actions
    (float32, (MAX_DEMO_STEPS, 2)), is sent the result, returns the :class:`Demo`."""
    plan_ = plan(expert, state, target, rng)
    saved = rng.bit_generator.state
    noise = rng.uniform(-expert.noise, expert.noise, size=(MAX_DEMO_STEPS, 2))
    idx = np.minimum(np.arange(MAX_DEMO_STEPS), len(plan_.points) - 1)
    actions = np.clip(px_to_action(plan_.points[idx]) + noise, -1.0, 1.0).astype(np.float32)
    length, touched, out, rec = yield state, actions
    rng.bit_generator.state = saved
    rng.uniform(-expert.noise, expert.noise, size=(length, 2))
    return Demo(
        **{k: rec[k].astype(np.float32) for k in _STATE_KEYS},
        action=actions[:length],
        target=int(target),
        touched_index=int(touched),
        out_of_bounds=bool(out),
        plan=plan_,
    )


def _lane(
    seed: int, shard: int, n_episodes: int, protocol: ProtocolConfig
) -> Generator[Request, Result, dict[str, Any]]:
    """One shard's collection: ``collect_shard`` under ``protocol`` (its expert and its demo
    schedule, :func:`~ldmg.benchmarks.cubetouch.data.schedules.demo_schedule`), with each attempt run as a
    candidate of the batch; returns the shard's arrays."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(shard)]))
    expert = BezierExpert(**protocol.expert_options())
    tally: Counter[str] = Counter()
    schedule = demo_schedule(protocol, rng, n_episodes, tally)
    try:
        request = next(schedule)
        while True:
            state, target = request
            demo = yield from _candidate(state, target, rng, expert)
            request = schedule.send(demo)
    except StopIteration as stop:
        flat, layout_of = stop.value
    return shard_arrays(flat, layout_of, tally)


def collect_lanes(
    seed: int,
    shards: Sequence[tuple[int, int]],
    on_done: Callable[[int, dict[str, Any]], None],
    protocol: str | ProtocolConfig = "ldmg",
) -> None:
    """Collect the shards ``(shard index, episodes)`` together under ``protocol``, one lane
    each; calls ``on_done(shard, arrays)`` as each finishes, with the arrays
    ``collect_shard`` returns for the same shard and protocol."""
    proto = get_protocol(protocol)
    lanes = [_lane(seed, s, n, proto) for s, n in shards]
    n_lanes = len(lanes)
    env = VectorCubeTouch("random", n_lanes, MAX_DEMO_STEPS, **proto.env_kwargs())
    steps = MAX_DEMO_STEPS
    actions = np.zeros((n_lanes, steps, 2), np.float32)
    rec = {
        "agent_pos": np.zeros((n_lanes, steps, 2)),
        "agent_vel": np.zeros((n_lanes, steps, 2)),
        "cube_pos": np.zeros((n_lanes, steps, 4, 2)),
        "cube_angle": np.zeros((n_lanes, steps, 4)),
    }
    t = np.zeros(n_lanes, np.int64)  # steps taken by each lane's current candidate
    live = np.zeros(n_lanes, dtype=bool)

    def start(rows: list[int], requests: list[Request]) -> None:
        if rows:
            env.reset([None] * len(rows), [{"state": r[0]} for r in requests], rows=rows)
            for i, (_, a) in zip(rows, requests, strict=True):
                actions[i] = a
            t[rows] = 0
            live[rows] = True

    start(list(range(n_lanes)), [next(lane) for lane in lanes])
    while live.any():
        rows = np.flatnonzero(live)
        k = t[rows]
        for key, value in env.batch_state(rows).items():
            rec[key][rows, k] = value
        res = env.step(actions[rows, k], rows)
        t[rows] += 1
        restart: list[int] = []
        requests: list[Request] = []
        for j in np.flatnonzero(res.terminated | res.truncated):
            i = int(rows[j])
            length = int(res.steps[j])
            result = (
                length,
                int(res.outcome[j]),
                bool(res.out_of_bounds[j]),
                {key: v[i, :length] for key, v in rec.items()},
            )
            try:
                requests.append(lanes[i].send(result))
                restart.append(i)
            except StopIteration as stop:
                live[i] = False
                on_done(shards[i][0], stop.value)
        start(restart, requests)
    env.close()


def _work_lanes(jobs: list[tuple]) -> int:
    seed, shard_dir, protocol = jobs[0][0], Path(jobs[0][3]), jobs[0][4]
    collect_lanes(
        seed,
        [(s, n) for _, s, n, *_ in jobs],
        lambda s, arrays: write_atomic_npz(shard_path(shard_dir, s), arrays),
        protocol,
    )
    return sum(n for _, _, n, *_ in jobs)


def run_jobs(jobs: list[tuple], workers: int) -> Generator[int, None, None]:
    """Collect the shard jobs ``(seed, shard, episodes, shard_dir, protocol dict)`` of
    ``collect`` with up to ``workers`` processes, each running its share of the shards as
    lanes of one batch (job i goes to process i mod workers) and writing each shard file as
    it finishes. Yields the episodes of each process's shards when that process is done."""
    groups = [jobs[w :: max(1, int(workers))] for w in range(max(1, int(workers)))]
    groups = [g for g in groups if g]
    if len(groups) <= 1:
        for g in groups:
            yield _work_lanes(g)
        return
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(processes=len(groups)) as pool:
        yield from pool.imap_unordered(_work_lanes, groups)
