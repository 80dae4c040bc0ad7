"""Batched CubeTouch backends: N episodes of one layout stepped together.

:class:`VectorCubeTouch` is exact: every episode gives bit-identical observations, agent
positions and velocities, outcomes and step counts to
:class:`~ldmg.benchmarks.cubetouch.sim.env.CubeTouchEnv`
(the reference). Until the first agent-cube contact nothing but the agent moves, so a control
step is the PD law integrated substep by substep, which this backend does for all rows at
once in numpy float64 with the env's own operations in the env's order (IEEE elementwise
arithmetic, hence the same doubles as the env's free-flight fast path and chipmunk).

Contacts are not modelled here. A row whose path comes within reach of a cube at the end of
some substep (the env's own conservative ``_reach2`` test), or whose cubes are not at rest
(the env's ``_cubes_at_rest`` rule), is stepped by a reference ``CubeTouchEnv`` (pymunk's own
contact handling) and its state read back. The reference env of a row is built in the row's
episode start state, as the env's reset builds its space, and kept for the rest of the
episode; before each of its steps the agent's position and velocity are set on its kinematic
body, exactly what the env's free-flight path does after its own numpy-free steps. So its
pymunk space has the reference's history, which matters: chipmunk reports simultaneous
contacts with two cubes in an order that depends on that history (a space rebuilt in the
step's start state reported another first cube in 2 of 5000 late_decision episodes). With
``contact="substep"`` a reference step without contact leaves the cubes untouched and the row
returns to the numpy path; a row that touched a cube, or whose cubes are not at rest, is
stepped by its env only (pinned) until its next reset. With any other contact mode
(``"control_step"``, which ``CubeTouchEnv`` gains as a constructor argument) the mode is
passed to the reference env and a row is pinned after its first reference step, so nothing
about that mode's contact handling is assumed here.

:class:`PymunkBatch` is the same interface over a list of ``CubeTouchEnv`` (one per row), and
:func:`make_batch_env` picks either. ``ldmg bench backends`` compares the
two on many
random episodes and times them.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.utils import seeding

from ldmg.benchmarks.cubetouch.sim.constants import (
    ACC_LIMIT,
    CUBE_CUBE_CLEARANCE,
    CUBE_MARGIN,
    CUBE_NAMES,
    DT,
    KD,
    KP,
    SUBSTEPS,
    WORLD,
)
from ldmg.benchmarks.cubetouch.sim.env import CubeTouchEnv, state_obs
from ldmg.benchmarks.cubetouch.sim.layouts import Layout, get_layout
from ldmg.harness.runner import BatchStep

__all__ = [
    "BACKENDS",
    "CONTACT_MODES",
    "BatchStep",
    "PymunkBatch",
    "VectorCubeTouch",
    "make_batch_env",
]

BACKENDS = ("pymunk", "vector")
CONTACT_MODES = ("substep", "control_step")
_OPTION_KEYS = ("state",)


def reference_env(
    layout: str | Layout,
    max_episode_steps: int = 400,
    contact: str = "substep",
    layout_redraw: bool = True,
    layout_shuffle: bool = True,
) -> CubeTouchEnv:
    """A state-observation ``CubeTouchEnv`` with the given contact mode and layout-draw
    options (see :class:`~ldmg.benchmarks.cubetouch.sim.env.CubeTouchEnv`)."""
    if contact not in CONTACT_MODES:
        raise ValueError(f"contact: expected one of {CONTACT_MODES}, got {contact!r}")
    return CubeTouchEnv(
        "state",
        layout,
        max_episode_steps=max_episode_steps,
        contact=contact,
        layout_redraw=layout_redraw,
        layout_shuffle=layout_shuffle,
    )


def _check_counts(num_envs: int, max_episode_steps: int) -> None:
    if int(num_envs) < 1:
        raise ValueError(f"num_envs: must be >= 1, got {num_envs!r}")
    if int(max_episode_steps) < 1:
        raise ValueError(f"max_episode_steps: must be >= 1, got {max_episode_steps!r}")


def _rows(rows: np.ndarray | None, n: int) -> np.ndarray:
    if rows is None:
        return np.arange(n)
    rows = np.asarray(rows, dtype=np.intp).reshape(-1)
    if len(rows) and (rows.min() < 0 or rows.max() >= n):
        raise ValueError(f"rows: indices must lie in [0, {n}), got {rows.min()}..{rows.max()}")
    if len(np.unique(rows)) != len(rows):
        raise ValueError("rows: each env may appear once")
    return rows


def _reset_args(
    seeds: Sequence[int | None], options: Sequence[dict | None] | None, n: int
) -> list[tuple[int | None, dict]]:
    if len(seeds) != n:
        raise ValueError(f"seeds: expected {n} seeds (one per env reset), got {len(seeds)}")
    if options is None:
        options = [None] * n
    if len(options) != n:
        raise ValueError(f"options: expected {n} entries (one per env), got {len(options)}")
    out = []
    for i, (seed, opt) in enumerate(zip(seeds, options, strict=True)):
        opt = dict(opt or {})
        unknown = sorted(set(opt) - set(_OPTION_KEYS))
        if unknown:
            raise ValueError(
                f"options[{i}]: unknown key {unknown[0]!r} (allowed: {_OPTION_KEYS}; a batch "
                "has one layout)"
            )
        out.append((None if seed is None else int(seed), opt))
    return out


def _step_args(actions: np.ndarray, rows: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    rows = _rows(rows, n)
    actions = np.asarray(actions)
    if actions.shape != (len(rows), 2):
        raise ValueError(
            f"actions: expected shape ({len(rows)}, 2) for {len(rows)} rows, got {actions.shape}"
        )
    return actions, rows


class _BatchOptions:
    """What both batch backends keep of their arguments (validated): the layout, the counts,
    and the reference env's keyword arguments ``env_kwargs``."""

    def __init__(
        self,
        layout: str | Layout,
        num_envs: int,
        max_episode_steps: int,
        contact: str,
        layout_redraw: bool,
        layout_shuffle: bool,
    ) -> None:
        _check_counts(num_envs, max_episode_steps)
        self.layout = get_layout(layout)
        self.num_envs = int(num_envs)
        self.max_episode_steps = int(max_episode_steps)
        self.contact = contact
        self.env_kwargs = {
            "contact": contact,
            "layout_redraw": layout_redraw,
            "layout_shuffle": layout_shuffle,
        }


class VectorCubeTouch:
    """``num_envs`` exact CubeTouch episodes of one layout in numpy (see the module doc).

    Arrays are float64 px: agent position and velocity (N, 2), cube positions (N, 4, 2) and
    angles (N, 4).
    """

    outcome_names = CUBE_NAMES

    def __init__(
        self,
        layout: str | Layout = "random",
        num_envs: int = 1,
        max_episode_steps: int = 400,
        contact: str = "substep",
        layout_redraw: bool = True,
        layout_shuffle: bool = True,
    ) -> None:
        _BatchOptions.__init__(
            self, layout, num_envs, max_episode_steps, contact, layout_redraw, layout_shuffle
        )
        scratch = reference_env(self.layout, self.max_episode_steps, **self.env_kwargs)
        # The env's own reach test (squared px), so that both send the same steps to pymunk.
        self._reach2 = float(scratch._reach2)
        self._spare: list[CubeTouchEnv] = [scratch]
        self._pinned: dict[int, CubeTouchEnv] = {}  # rows stepped only by their own env
        # Rows' reference envs, kept for the episode (their pymunk history is the env's).
        self._attached: dict[int, CubeTouchEnv] = {}
        self._start: dict[int, dict[str, np.ndarray]] = {}  # rows' episode start states
        n = self.num_envs
        self._pos = np.zeros((n, 2))
        self._vel = np.zeros((n, 2))
        self._cube_pos = np.zeros((n, 4, 2))
        self._cube_angle = np.zeros((n, 4))
        self._at_rest = np.zeros(n, dtype=bool)
        self._fast = np.zeros(n, dtype=bool)  # at rest, untouched and not pinned
        self._touched = np.full(n, -1, dtype=np.int64)
        self._steps = np.zeros(n, dtype=np.int64)
        self._ready = np.zeros(n, dtype=bool)  # reset at least once
        self.reference_steps = 0  # row-steps handed to pymunk so far (a diagnostic)

    # ------------------------------------------------------------------ episodes

    def reset(
        self,
        seeds: Sequence[int | None],
        options: Sequence[dict | None] | None = None,
        rows: np.ndarray | None = None,
    ) -> np.ndarray:
        """Start the episodes of ``rows`` (default: all N; m = len(rows)): env ``rows[j]``
        starts where ``CubeTouchEnv("state", layout).reset(seed=seeds[j], options=options[j])``
        does (options may hold ``"state"``). Returns their state observations (m, 10)
        float32; the other envs are left as they are."""
        rows = _rows(rows, self.num_envs)
        args = _reset_args(seeds, options, len(rows))
        for i, (seed, opt) in zip(rows.tolist(), args, strict=True):
            env = self._pinned.pop(i, None) or self._attached.pop(i, None)
            if env is not None:
                self._spare.append(env)
            state = opt.get("state")
            if state is not None:
                self._pos[i] = np.asarray(state["agent_pos"], np.float64).reshape(2)
                vel = state.get("agent_vel", np.zeros(2))
                self._vel[i] = np.asarray(vel, np.float64).reshape(2)
                self._cube_pos[i] = np.asarray(state["cube_pos"], np.float64).reshape(4, 2)
                self._cube_angle[i] = np.asarray(state["cube_angle"], np.float64).reshape(4)
            else:
                rng, _ = seeding.np_random(seed)
                agent, cubes, angles = self.layout.sample(
                    rng,
                    redraw=self.env_kwargs["layout_redraw"],
                    shuffle=self.env_kwargs["layout_shuffle"],
                )
                self._pos[i], self._vel[i] = agent, 0.0
                self._cube_pos[i], self._cube_angle[i] = cubes, angles
            self._start[i] = {
                "agent_pos": self._pos[i].copy(),
                "agent_vel": self._vel[i].copy(),
                "cube_pos": self._cube_pos[i].copy(),
                "cube_angle": self._cube_angle[i].copy(),
            }
        c = self._cube_pos[rows]
        iu = np.triu_indices(4, 1)
        gaps = np.linalg.norm(c[:, :, None] - c[:, None], axis=-1)[:, iu[0], iu[1]]
        self._at_rest[rows] = (
            (gaps.min(axis=1) >= CUBE_CUBE_CLEARANCE)
            & (c.min(axis=(1, 2)) >= CUBE_MARGIN)
            & (c.max(axis=(1, 2)) <= WORLD - CUBE_MARGIN)
        )
        for i in rows[~self._at_rest[rows]].tolist():
            self._pinned[i] = self._reference(i)
        self._fast[rows] = self._at_rest[rows]
        self._touched[rows] = -1
        self._steps[rows] = 0
        self._ready[rows] = True
        return state_obs(self._pos[rows], self._cube_pos[rows])

    def step(self, actions: np.ndarray, rows: np.ndarray) -> BatchStep:
        """Step the envs ``rows`` (m,) with ``actions`` (m, 2) in [-1, 1] (clipped as the env
        does); the other envs do not move. Returns the results of those rows, in order."""
        actions, rows = _step_args(actions, rows, self.num_envs)
        if not self._ready[rows].all():
            raise RuntimeError("call reset() first (for every env that is stepped)")
        a = np.clip(actions.astype(np.float64), -1.0, 1.0)
        target = 0.5 * (a + 1.0) * WORLD
        fast = self._fast[rows]
        near = self._free_flight(rows[fast], target[fast])
        for k in [*np.flatnonzero(~fast), *np.flatnonzero(fast)[near]]:
            self._reference_step(int(rows[k]), a[k])
        self._steps[rows] += 1
        pos = self._pos[rows]
        inside = (pos >= 0.0) & (pos <= WORLD)
        out = ~(inside[:, 0] & inside[:, 1])
        touched = self._touched[rows]
        terminated = (touched >= 0) | out
        steps = self._steps[rows]
        return BatchStep(
            obs=state_obs(pos, self._cube_pos[rows]),
            terminated=terminated,
            truncated=~terminated & (steps >= self.max_episode_steps),
            out_of_bounds=out,
            outcome=touched,
            steps=steps,
        )

    def _free_flight(self, rows: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Integrate the rows' SUBSTEPS PD substeps (the env's fast path, elementwise in the same
        order) and keep the result where no substep end comes within reach of a cube (the
        env's test, run only on rows that a cheap bound does not already clear). Returns that
        ``near`` mask (len(rows),): those rows keep their start state for the reference env.
        x and y are the rows of one (2, m) array; clipping is max then min, as the env's test."""
        p = self._pos[rows].T.copy()
        v = self._vel[rows].T.copy()
        t = target.T
        cubes = self._cube_pos[rows]
        # In one step the agent moves at most sum_k |v0 + k a dt| dt <= 0.1 |v0| + 7.8 px
        # (|a| <= 1000 sqrt 2): rows farther than that (plus 2 px) beyond reach of every cube
        # cannot fail the env's test, which is run on the others only.
        gap = np.sqrt(((cubes - self._pos[rows, None]) ** 2).sum(axis=2)).min(axis=1)
        speed = np.sqrt(v[0] * v[0] + v[1] * v[1])
        check = np.flatnonzero(gap < np.sqrt(self._reach2) + 0.1 * speed + 10.0)
        cx, cy = cubes[check, :, 0], cubes[check, :, 1]
        hit = np.zeros((len(check), 4), dtype=bool)
        for _ in range(SUBSTEPS):
            acc = np.minimum(np.maximum(KP * (t - p) - KD * v, -ACC_LIMIT), ACC_LIMIT)
            v = v + acc * DT
            p = p + v * DT
            if len(check):
                dx = p[0, check, None] - cx
                dy = p[1, check, None] - cy
                hit |= dx * dx + dy * dy < self._reach2
        near = np.zeros(len(rows), dtype=bool)
        near[check] = hit.any(axis=1)
        clear = rows[~near]
        self._pos[clear] = p[:, ~near].T
        self._vel[clear] = v[:, ~near].T
        return near

    def _reference(self, i: int) -> CubeTouchEnv:
        """A reference env built in row i's episode start state, as the env's reset builds
        its pymunk space (chipmunk's order of simultaneous contacts depends on the space's
        history, so a space built elsewhere could report another first cube)."""
        env = (
            self._spare.pop()
            if self._spare
            else reference_env(self.layout, self.max_episode_steps, **self.env_kwargs)
        )
        env.set_full_state(self._start[i])
        return env

    def _reference_step(self, i: int, action: np.ndarray) -> None:
        """Step row i in pymunk (its pinned or attached env, else a new one)."""
        env = self._pinned.get(i) or self._attached.get(i) or self._reference(i)
        if i not in self._pinned:
            # Hand over the agent as the env's own free-flight path does after its numpy-free
            # steps: set position and velocity on the kinematic body (no pymunk step between).
            env._agent.position = (float(self._pos[i, 0]), float(self._pos[i, 1]))
            env._agent.velocity = (float(self._vel[i, 0]), float(self._vel[i, 1]))
            env._state_cache = None
        _, _, _, _, info = env.step(action)
        self.reference_steps += 1
        s = env.get_full_state()
        self._pos[i], self._vel[i] = s["agent_pos"], s["agent_vel"]
        self._cube_pos[i], self._cube_angle[i] = s["cube_pos"], s["cube_angle"]
        self._touched[i] = info["touched_index"]
        if self._touched[i] >= 0 or not self._at_rest[i] or self.contact != "substep":
            self._pinned[i] = env
            self._attached.pop(i, None)
            self._fast[i] = False
        else:
            # No contact, so the cubes did not move: the row goes back to numpy, and keeps
            # the env (and its space's history) for its next step near a cube.
            self._attached[i] = env

    # ------------------------------------------------------------------ state access

    def batch_state(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """The rows' physical states as arrays (m = len(rows)): ``agent_pos``, ``agent_vel``
        (m, 2), ``cube_pos`` (m, 4, 2), ``cube_angle`` (m, 4), float64 copies."""
        rows = np.asarray(rows, dtype=np.intp).reshape(-1)
        return {
            "agent_pos": self._pos[rows],
            "agent_vel": self._vel[rows],
            "cube_pos": self._cube_pos[rows],
            "cube_angle": self._cube_angle[rows],
        }

    def trace(self, rows: np.ndarray) -> np.ndarray:
        """The agents' positions (m, 2) in px: what a recorded trajectory keeps."""
        return self._pos[np.asarray(rows, dtype=np.intp).reshape(-1)].copy()

    def full_states(self, rows: np.ndarray) -> list[dict[str, np.ndarray]]:
        """Per row, the dict ``CubeTouchEnv.get_full_state`` returns (float64 copies)."""
        s = self.batch_state(rows)
        return [{k: v[j].copy() for k, v in s.items()} for j in range(len(s["agent_pos"]))]

    def close(self) -> None:
        for env in [*self._spare, *self._pinned.values(), *self._attached.values()]:
            env.close()
        self._spare, self._pinned, self._attached = [], {}, {}
        self._ready[:] = False


class PymunkBatch:
    """The :class:`VectorCubeTouch` interface over one ``CubeTouchEnv`` per row (the
    reference, and what the evaluation loop stepped one env at a time)."""

    outcome_names = CUBE_NAMES

    def __init__(
        self,
        layout: str | Layout = "random",
        num_envs: int = 1,
        max_episode_steps: int = 400,
        contact: str = "substep",
        layout_redraw: bool = True,
        layout_shuffle: bool = True,
    ) -> None:
        _BatchOptions.__init__(
            self, layout, num_envs, max_episode_steps, contact, layout_redraw, layout_shuffle
        )
        self.envs = [
            reference_env(self.layout, self.max_episode_steps, **self.env_kwargs)
            for _ in range(self.num_envs)
        ]

    def reset(
        self,
        seeds: Sequence[int | None],
        options: Sequence[dict | None] | None = None,
        rows: np.ndarray | None = None,
    ) -> np.ndarray:
        """``envs[rows[j]].reset(seed=seeds[j], options=options[j])`` for the rows (default
        all); their observations (m, 10)."""
        rows = _rows(rows, self.num_envs)
        args = _reset_args(seeds, options, len(rows))
        return np.stack(
            [
                self.envs[i].reset(seed=s, options=o)[0]
                for i, (s, o) in zip(rows.tolist(), args, strict=True)
            ]
        ).reshape(len(rows), 10)

    def step(self, actions: np.ndarray, rows: np.ndarray) -> BatchStep:
        """Step the envs ``rows`` (m,) with ``actions`` (m, 2); results of those rows."""
        actions, rows = _step_args(actions, rows, self.num_envs)
        m = len(rows)
        obs = np.zeros((m, 10), np.float32)
        term, trunc, out = np.zeros(m, bool), np.zeros(m, bool), np.zeros(m, bool)
        outcome, steps = np.zeros(m, np.int64), np.zeros(m, np.int64)
        for k, i in enumerate(rows):
            obs[k], _, term[k], trunc[k], info = self.envs[i].step(actions[k])
            out[k], outcome[k], steps[k] = (
                info["out_of_bounds"],
                info["touched_index"],
                info["steps"],
            )
        return BatchStep(obs, term, trunc, out, outcome, steps)

    def batch_state(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """As :meth:`VectorCubeTouch.batch_state`."""
        states = self.full_states(rows)
        keys = ("agent_pos", "agent_vel", "cube_pos", "cube_angle")
        return {k: np.stack([s[k] for s in states]) for k in keys}

    def trace(self, rows: np.ndarray) -> np.ndarray:
        """The agents' positions (m, 2) in px."""
        return np.stack([self.envs[i].get_full_state()["agent_pos"] for i in np.asarray(rows)])

    def full_states(self, rows: np.ndarray) -> list[dict[str, np.ndarray]]:
        """Per row, ``CubeTouchEnv.get_full_state()``."""
        return [self.envs[i].get_full_state() for i in np.asarray(rows).reshape(-1)]

    def close(self) -> None:
        for env in self.envs:
            env.close()


def make_batch_env(
    backend: str,
    layout: str | Layout,
    num_envs: int,
    max_episode_steps: int = 400,
    contact: str = "substep",
    layout_redraw: bool = True,
    layout_shuffle: bool = True,
) -> VectorCubeTouch | PymunkBatch:
    """``num_envs`` CubeTouch envs of ``layout`` on ``backend`` ("pymunk" or "vector")."""
    kw = {"contact": contact, "layout_redraw": layout_redraw, "layout_shuffle": layout_shuffle}
    if backend == "vector":
        return VectorCubeTouch(layout, num_envs, max_episode_steps, **kw)
    if backend == "pymunk":
        return PymunkBatch(layout, num_envs, max_episode_steps, **kw)
    raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")


# ----------------------------------------------------------------------------- checking

CHECK_LAYOUTS = ("random", "cube_blockade", "diagonal", "early_decision", "late_decision")


def drive(
    env: VectorCubeTouch | PymunkBatch,
    seeds: Sequence[int],
    seed: int,
    skip: float = 0.2,
) -> dict[str, Any]:
    """Run one batch of ``env.num_envs`` episodes to their ends with scripted actions drawn
    from ``seed``: per episode either a random walk of the target or a goal-seeking target on
    a random cube plus a fixed offset (so touches of the goal, of cubes on the way and near
    misses all happen). Each step leaves a random ``skip`` share of the live
    rows unstepped. Actions depend on the observations, so any divergence shows at the end.

    Returns ``outcome``, ``steps``, ``out_of_bounds`` (N,), the final ``agent_pos`` and
    ``agent_vel`` (N, 2), ``env_steps`` and ``cpu_seconds`` (process CPU time spent inside
    the backend's reset and step; CPU rather than wall time, as the machine may be shared).
    """
    n = env.num_envs
    rng = np.random.default_rng(seed)
    seek = rng.random(n) < 0.5
    goal = rng.integers(0, 4, n)
    # Half aim within 26 px of the cube's centre (a touch unless another cube is in the way),
    # half 65 to 90 px from it (beyond reach: they pass cubes but do not hover in reach).
    angle = rng.uniform(-np.pi, np.pi, n)
    radius = np.where(rng.random(n) < 0.5, rng.uniform(0.0, 0.1, n), rng.uniform(0.25, 0.35, n))
    offset = radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    t0 = time.process_time()
    obs = env.reset(seeds)
    seconds = time.process_time() - t0
    prev = obs[:, :2].astype(np.float64)
    live = np.ones(n, dtype=bool)
    outcome = np.full(n, -1, dtype=np.int64)
    steps = np.zeros(n, dtype=np.int64)
    oob = np.zeros(n, dtype=bool)
    env_steps = 0
    while live.any():
        rows = np.flatnonzero(live)
        rows = rows[rng.random(len(rows)) >= skip]
        if len(rows) == 0:
            continue
        m = len(rows)
        walk = np.clip(prev[rows] + rng.normal(0.0, 0.1, (m, 2)), -1.0, 1.0)
        cube = obs[rows[:, None], 2 + 2 * goal[rows, None] + np.arange(2)]
        toward = cube + offset[rows] + rng.uniform(-0.02, 0.02, (m, 2))
        act = np.where(seek[rows, None], toward, walk).astype(np.float32)
        prev[rows] = act
        t0 = time.process_time()
        res = env.step(act, rows)
        seconds += time.process_time() - t0
        env_steps += m
        obs[rows] = res.obs
        outcome[rows], steps[rows], oob[rows] = res.outcome, res.steps, res.out_of_bounds
        live[rows[res.terminated | res.truncated]] = False
    final = env.batch_state(np.arange(n))
    return {
        "outcome": outcome,
        "steps": steps,
        "out_of_bounds": oob,
        "agent_pos": final["agent_pos"],
        "agent_vel": final["agent_vel"],
        "env_steps": env_steps,
        "cpu_seconds": seconds,
    }
