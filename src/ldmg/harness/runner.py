"""Batched guided rollouts in any batch of environments (benchmark-agnostic).

All runs of a cell advance together. At each re-planning step the still-running
environments' observation histories are stacked into one batch and the policy is called
once (one batched guided DDIM sample, the denoiser and the scorer once per call on the live
rows only), then every live environment executes the chunk's first ``n_exec`` actions or
until it ends. Episode i always starts from ``reset(seeds=[episode_seed(seed, i)])``, so
the methods of one seed are compared on the same start states (paired).

A benchmark provides a :class:`BatchEnv` (``env_factory(n)``), a policy with
``predict_action(obs (B, To, Do), sampler=, scorer=, generator=, return_diagnostics=)``
returning ``{"action": (B, Ta, Da), ...}``, and either a fixed scorer or a
``scorer_factory(rows)`` built at each re-planning step from the live environments.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from tqdm.auto import tqdm

from ldmg.sampler import GuidedDDIMSampler
from ldmg.scorers import Scorer


@dataclass
class BatchStep:
    """The result of stepping n environments once (n = the rows that were stepped).

    obs: (n, Do) float32; terminated, truncated, out_of_bounds: (n,) bool; outcome: (n,)
    int64, the index of the outcome reached (in ``BatchEnv.outcome_names``) or -1; steps:
    (n,) int64, each environment's step count after this step.
    """

    obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    out_of_bounds: np.ndarray
    outcome: np.ndarray
    steps: np.ndarray


class BatchEnv(Protocol):
    """N environments of one scene, stepped together (a vectorised simulator or a list of
    gymnasium envs behind one interface)."""

    num_envs: int
    outcome_names: tuple[str, ...]

    def reset(
        self, seeds: Sequence[int], options: Sequence[dict | None] | None = None
    ) -> np.ndarray:
        """Start every environment; returns the first observations (N, Do)."""
        ...

    def step(self, actions: np.ndarray, rows: np.ndarray) -> BatchStep:
        """Step environments ``rows`` with ``actions`` (len(rows), Da)."""
        ...

    def full_states(self, rows: np.ndarray) -> list[dict]:
        """Each row's physical state (what a scorer factory or a renderer needs)."""
        ...

    def trace(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows), P): what a trajectory records per step (e.g. the agent's xy)."""
        ...

    def close(self) -> None: ...


EnvFactory = Callable[[int], BatchEnv]
# Builds the scorer at a re-planning step from the environment batch and its live rows.
ScorerFactory = Callable[[BatchEnv, np.ndarray], Scorer]


def episode_seed(seed: int, i: int) -> int:
    """The env seed of episode i of a cell with seed ``seed`` (independent of method)."""
    return int(np.random.SeedSequence([int(seed), int(i)]).generate_state(1)[0])


@dataclass
class Episodes:
    """What :func:`run_episodes` measured. outcomes, steps: (runs,) int64 (-1: none);
    out_of_bounds: (runs,) bool; trajectories: per episode (L_i, P) when recorded;
    diagnostics: per-denoiser-call columns (one row per call and sample) when collected;
    plans: policy calls (re-planning steps of all groups); denoiser_calls: the denoiser calls
    they made (each on the live rows), as the policy reports them (0 if it does not)."""

    outcomes: np.ndarray
    steps: np.ndarray
    out_of_bounds: np.ndarray
    wall_s: float
    trajectories: list[np.ndarray] | None
    diagnostics: dict[str, np.ndarray] | None
    plans: int = 0
    denoiser_calls: int = 0


def _running_rates(names: Sequence[str], outcomes: np.ndarray, done: np.ndarray) -> dict:
    n = max(int(done.sum()), 1)
    out = {nm[0].upper(): f"{(outcomes[done] == i).sum() / n:.0%}" for i, nm in enumerate(names)}
    out["none"] = f"{(outcomes[done] < 0).sum() / n:.0%}"
    return out


def run_episodes(
    env_factory: EnvFactory,
    policy: Any,
    sampler: GuidedDDIMSampler,
    runs: int,
    seed: int = 0,
    *,
    n_exec: int,
    action_start: int = 0,
    obs_horizon: int = 2,
    scorer: Scorer | None = None,
    scorer_factory: ScorerFactory | None = None,
    batch: int = 0,
    episodes: Sequence[int] | None = None,
    options: Sequence[dict | None] | None = None,
    record_trajectories: bool = False,
    collect_diagnostics: bool = False,
    progress: bool = True,
    desc: str = "",
) -> Episodes:
    """Run ``runs`` episodes; see the module docstring.

    n_exec, action_start: the executed actions are ``action_pred[:, action_start :
    action_start + n_exec]`` of the policy's output (its whole predicted chunk).
    batch: episodes advanced together (0: all at once; 1: one at a time). The sampler's
    noise comes from one generator per group of ``batch`` episodes, seeded from
    (seed, group, 1). episodes: the global episode indices of these runs (default
    0 .. runs-1; a shard of a cell passes its own, so shards reproduce the whole cell only
    when batch equals the shard's group size). options: per-episode reset options.
    """
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    guided = sampler.guidance.guided
    if guided and scorer is None and scorer_factory is None:
        raise ValueError(f"rule {sampler.guidance.rule!r} needs a scorer or a scorer_factory")
    ids_all = np.arange(runs) if episodes is None else np.asarray(episodes, np.int64)
    if len(ids_all) != runs:
        raise ValueError(f"episodes must hold {runs} indices, got {len(ids_all)}")
    outcomes = np.full(runs, -1, dtype=np.int64)
    steps = np.zeros(runs, dtype=np.int64)
    oob = np.zeros(runs, dtype=bool)
    done = np.zeros(runs, dtype=bool)
    trajs: list[list[np.ndarray]] = [[] for _ in range(runs)]
    diag_rows: dict[str, list[np.ndarray]] = {}
    group = batch or runs
    names: tuple[str, ...] = ()
    plans = denoiser_calls = 0
    t0 = time.perf_counter()
    bar = tqdm(total=runs, desc=desc, disable=not progress, leave=False)
    for g0 in range(0, runs, group):
        local = np.arange(g0, min(g0 + group, runs))
        # Seeded by the global group index, so a shard made of whole groups draws the same
        # noise as the whole cell.
        g_index = int(ids_all[g0]) // group
        noise = np.random.SeedSequence([int(seed), g_index, 1]).generate_state(1)[0]
        gen = torch.Generator().manual_seed(int(noise))  # the sampler's noise, per group
        env = env_factory(len(local))
        names = env.outcome_names
        opts = None if options is None else [options[int(i)] for i in local]
        first = env.reset([episode_seed(seed, ids_all[i]) for i in local], opts)
        hist = np.repeat(first[:, None], obs_horizon, axis=1).astype(np.float32)  # (n, To, Do)
        all_rows = np.arange(len(local))
        if record_trajectories:
            for j, p in zip(all_rows, env.trace(all_rows), strict=True):
                trajs[local[j]].append(p)
        live = np.ones(len(local), dtype=bool)
        replan = 0
        while live.any():
            rows = np.flatnonzero(live)
            obs = torch.from_numpy(hist[rows])
            if guided and scorer_factory is not None:
                scorer = scorer_factory(env, rows)
            out = policy.predict_action(
                obs,
                sampler=sampler,
                scorer=scorer,
                generator=gen,
                return_diagnostics=collect_diagnostics and guided,
            )
            chunk = out["action_pred"][:, action_start : action_start + n_exec].cpu().numpy()
            if out.get("diagnostics"):
                _append_diagnostics(diag_rows, out["diagnostics"], ids_all[local[rows]], replan)
            replan += 1
            plans += 1
            denoiser_calls += int(out.get("denoiser_calls", 0))
            for t in range(n_exec):
                sel = live[rows]
                step_rows = rows[sel]
                if not len(step_rows):
                    break
                res = env.step(chunk[sel, t], step_rows)
                hist[step_rows, :-1] = hist[step_rows, 1:]
                hist[step_rows, -1] = res.obs
                if record_trajectories:
                    for j, p in zip(step_rows, env.trace(step_rows), strict=True):
                        trajs[local[j]].append(p)
                ended = res.terminated | res.truncated
                for j, o, n, b in zip(
                    step_rows[ended],
                    res.outcome[ended],
                    res.steps[ended],
                    res.out_of_bounds[ended],
                    strict=True,
                ):
                    i = local[j]
                    live[j] = False
                    done[i] = True
                    outcomes[i], steps[i], oob[i] = int(o), int(n), bool(b)
                    bar.update(1)
                if ended.any():
                    bar.set_postfix(_running_rates(names, outcomes, done), refresh=False)
        env.close()
    bar.close()
    diagnostics = {k: np.concatenate(v) for k, v in diag_rows.items()} if diag_rows else None
    return Episodes(
        outcomes=outcomes,
        steps=steps,
        out_of_bounds=oob,
        wall_s=time.perf_counter() - t0,
        trajectories=[np.stack(t) for t in trajs] if record_trajectories else None,
        diagnostics=diagnostics,
        plans=plans,
        denoiser_calls=denoiser_calls,
    )


def _append_diagnostics(
    rows: dict[str, list[np.ndarray]], diags: list[Any], episode: np.ndarray, replan: int
) -> None:
    """Flatten per-call diagnostics into columns, one row per (call, sample)."""
    for call, d in enumerate(diags):
        b = d.f_norm.shape[0]
        cols = {
            "episode": episode,
            "replan": np.full(b, replan),
            "call": np.full(b, call),
            "k": np.full(b, d.k),
            "repeat": np.full(b, d.repeat),
            "f_norm": d.f_norm.numpy(),
            "fneg_norm": d.fneg_norm.numpy(),
            "g_norm": d.g_norm.numpy(),
            "cos_f_fneg": d.cos_f_fneg.numpy(),
            "d_pos": d.d_pos.numpy(),
            "dist": d.dist.numpy(),
            "cos_f_n": d.cos_f_n.numpy(),
        }
        for k, v in cols.items():
            rows.setdefault(k, []).append(np.asarray(v))
