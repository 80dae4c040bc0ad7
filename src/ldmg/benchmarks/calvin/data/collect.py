"""``ldmg calvin collect``: scripted play data on CALVIN's table D into a zarr store.

Kept episode ``i`` of the run is attempted with skill ``SKILLS[i mod 7]`` (see
:mod:`ldmg.benchmarks.calvin.sim.skills`), from a scene drawn for that skill and the initial arm joints
plus Gaussian jitter, with action noise; an attempt that completes no task within
``max_steps`` is retried (at most ``MAX_TRIES`` times, then the slot is skipped). A kept
demonstration ends at its first completed task and is labelled by the oracle (which may
differ from the skill's task; ``meta/success`` says whether it matched). Shard ``s`` draws
everything from ``SeedSequence([seed, s])``; shards are written and resumed by
:func:`ldmg.harness.shards.run_shards`, then assembled into the store at ``--out``:
``data/robot_obs`` (T, 15), ``data/scene_obs`` (T, 6), ``data/action`` (T, 7),
``meta/episode_ends``, ``meta/label`` (index into ``attrs["outcomes"]``), ``meta/skill``
(index into ``attrs["skills"]``), ``meta/success``, ``meta/start_scene`` (N, 6),
``meta/final_robot_obs`` (N, 15) and ``meta/final_scene_obs`` (N, 6) (the observation
after each demo's last action: its last frame, what h_theta's targets use).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np

from ldmg.benchmarks.calvin.sim.tasks import NONE, OUTCOMES
from ldmg.benchmarks.calvin.sim.scene import INITIAL_JOINTS
from ldmg.benchmarks.calvin.sim.skills import SKILLS, expected_task, run_skill, sample_scene
from ldmg.harness.cli import parse_with_config
from ldmg.harness.shards import (
    check_store_target,
    read_replay_store,
    remove_shards,
    run_shards,
    write_replay_store,
)

__all__ = ["FORMAT_VERSION", "CollectConfig", "collect", "collect_shard", "main", "parse"]

FORMAT_VERSION = 2  # 2: meta/final_robot_obs, meta/final_scene_obs
MAX_TRIES = 5


@dataclass(frozen=True)
class CollectConfig:
    """Collect scripted CALVIN play data into a zarr store (parallel, resumable, deterministic
    per seed). --config FILE.json supplies any option; flags given as well override it."""

    episodes: int = 1000
    """demonstrations to keep"""
    OUTPUTS: ClassVar[dict[str, str]] = {"out": "dir"}  # checked before any work
    out: Path = Path("data/calvin_play.zarr")
    """the zarr store to write"""
    workers: int = 2
    """worker processes"""
    seed: int = 0
    shard_size: int = 70
    """episodes per shard"""
    noise: float = 0.1
    """std of the Gaussian noise on the six motion dimensions of the actions"""
    joint_jitter: float = 0.03
    """std of the Gaussian jitter of the start arm joints (rad)"""
    max_steps: int = 120
    """steps before an attempt counts as failed"""
    source: Literal["primitives", "calvin"] = "primitives"
    """geometry: the project's rebuild or CALVIN's files (--data-dir)"""
    data_dir: str | None = None
    """CALVIN's data directory (source calvin)"""
    keep_shards: bool = False
    """keep OUT.shards/ after assembling"""
    overwrite: bool = False
    """replace an existing store"""
    progress: bool = True
    """print a line per finished shard"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        if not 1 <= self.episodes <= 10_000_000:
            raise ValueError(f"episodes: expected 1..10000000, got {self.episodes}")
        if not 1 <= self.workers <= 256:
            raise ValueError(f"workers: expected 1..256, got {self.workers}")
        if not 1 <= self.shard_size <= 100_000:
            raise ValueError(f"shard_size: expected 1..100000, got {self.shard_size}")
        if not 0.0 <= self.noise <= 1.0:
            raise ValueError(f"noise: expected 0..1, got {self.noise}")
        if not 0.0 <= self.joint_jitter <= 0.5:
            raise ValueError(f"joint_jitter: expected 0..0.5, got {self.joint_jitter}")
        if not 10 <= self.max_steps <= 10_000:
            raise ValueError(f"max_steps: expected 10..10000, got {self.max_steps}")
        if self.source == "calvin" and not self.data_dir:
            raise ValueError("data_dir: source calvin needs CALVIN's data directory")

    def run_params(self) -> dict[str, Any]:
        """What the data depend on (recorded in the store and the shard manifest)."""
        keys = ("episodes", "seed", "shard_size", "noise", "joint_jitter", "max_steps", "source")
        return {"version": FORMAT_VERSION, **{k: getattr(self, k) for k in keys}}


def collect_shard(
    seed: int,
    shard_index: int,
    n_episodes: int,
    noise: float = 0.1,
    joint_jitter: float = 0.03,
    max_steps: int = 120,
    source: str = "primitives",
    data_dir: str | None = None,
    first_episode: int = 0,
) -> dict[str, np.ndarray]:
    """One shard of ``n_episodes`` kept demonstrations (see the module doc): per-step
    ``robot_obs``, ``scene_obs``, ``action``; per-episode ``length``, ``label``, ``skill``,
    ``success``, ``start_scene``; ``attempts`` (7, len(OUTCOMES)) counts every attempt's
    outcome per skill; ``cpu_seconds`` this process's CPU time for the shard. The shard's
    episodes are the run's ``first_episode ..`` (which fixes their skills)."""
    from ldmg.benchmarks.calvin.sim.env import CalvinTableEnv

    t0 = time.process_time()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(shard_index)]))
    env = CalvinTableEnv(source=source, data_dir=data_dir)
    attempts = np.zeros((len(SKILLS), len(OUTCOMES)), np.int64)
    kept = []
    for i in range(n_episodes):
        k = (first_episode + i) % len(SKILLS)
        for _ in range(MAX_TRIES):
            scene = sample_scene(SKILLS[k], rng)
            joints = np.asarray(INITIAL_JOINTS) + joint_jitter * rng.standard_normal(7)
            demo = run_skill(env, SKILLS[k], rng, scene, joints, noise=noise, max_steps=max_steps)
            attempts[k, OUTCOMES.index(demo.outcome)] += 1
            if demo.outcome != NONE:
                kept.append(demo)
                break
    env.close()
    cat = lambda key, width: (  # noqa: E731
        np.concatenate([getattr(d, key) for d in kept]) if kept else np.zeros((0, width))
    )
    return {
        "robot_obs": cat("robot_obs", 15),
        "scene_obs": cat("scene_obs", 6),
        "action": cat("action", 7),
        "length": np.array([d.length for d in kept], np.int64),
        "label": np.array([OUTCOMES.index(d.outcome) for d in kept], np.int64),
        "skill": np.array([SKILLS.index(d.skill) for d in kept], np.int64),
        "success": np.array([d.success for d in kept], bool),
        "start_scene": np.array([d.start_scene for d in kept]).reshape(-1, 6),
        "final_robot_obs": np.array([d.final_robot_obs for d in kept]).reshape(-1, 15),
        "final_scene_obs": np.array([d.final_scene_obs for d in kept]).reshape(-1, 6),
        "attempts": attempts,
        "cpu_seconds": np.array(time.process_time() - t0),
    }


def _stats(parts: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    attempts = sum(p["attempts"] for p in parts)
    labels = np.concatenate([p["label"] for p in parts])
    lengths = np.concatenate([p["length"] for p in parts])
    per_skill = {}
    for k, name in enumerate(SKILLS):
        row = attempts[k]
        n = int(row.sum())
        # the skill's own task: press_button's depends on the LED, so count both LED tasks
        own = (
            ("turn_on_led", "turn_off_led")
            if name == "press_button"
            else (expected_task(name, np.zeros(6)),)
        )
        ok = int(sum(row[OUTCOMES.index(t)] for t in own))
        per_skill[name] = {
            "attempts": n,
            "success": ok,
            "success_rate": ok / n if n else None,
            "wrong_task": int(n - ok - row[OUTCOMES.index(NONE)]),
            "timeout": int(row[OUTCOMES.index(NONE)]),
        }
    cpu = float(sum(float(p["cpu_seconds"]) for p in parts))
    n_attempts = int(attempts.sum())
    return {
        "episodes": len(labels),
        "steps": int(lengths.sum()),
        "mean_episode_length": float(lengths.mean()) if len(lengths) else 0.0,
        "label_counts": {o: int((labels == i).sum()) for i, o in enumerate(OUTCOMES)},
        "per_skill": per_skill,
        "attempts": n_attempts,
        "cpu_seconds": cpu,
        "cpu_seconds_per_attempt": cpu / max(1, n_attempts),
    }


def collect(cfg: CollectConfig) -> dict[str, Any]:
    """Collect ``cfg.episodes`` demonstrations into ``cfg.out`` (see the module doc); returns
    the store's stats plus ``seconds`` (this call's wall time)."""
    t0 = time.time()
    out = Path(cfg.out)
    params = cfg.run_params()
    check_store_target(out, cfg.overwrite)  # not a file, not a directory this tool did not make
    if out.exists() and any(out.iterdir()):
        attrs = read_replay_store(out)["attrs"] if (out / "zarr.json").exists() else {}
        if not cfg.overwrite and attrs.get("params") == params:
            print(f"{out} is already complete for these arguments; nothing to do")
            return {**attrs["stats"], "seconds": 0.0}
        if not cfg.overwrite:
            raise FileExistsError(
                f"{out} exists and was made with other arguments; pass --overwrite"
            )
    full, rest = divmod(cfg.episodes, cfg.shard_size)
    sizes = [cfg.shard_size] * full + ([rest] if rest else [])
    args = [
        (
            cfg.seed,
            s,
            n,
            cfg.noise,
            cfg.joint_jitter,
            cfg.max_steps,
            cfg.source,
            cfg.data_dir,
            s * cfg.shard_size,
        )
        for s, n in enumerate(sizes)
    ]
    shard_dir = out.with_name(out.name + ".shards")
    done = [0]

    def on_done(s: int) -> None:
        done[0] += 1
        if cfg.progress:
            print(f"shard {s} done ({done[0]} this run, {len(sizes)} in all)", flush=True)

    parts = run_shards(collect_shard, args, shard_dir, params, cfg.workers, on_done)
    ends = np.cumsum(np.concatenate([p["length"] for p in parts])).astype(np.int64)
    stats = _stats(parts)
    write_replay_store(
        out,
        {k: np.concatenate([p[k] for p in parts]) for k in ("robot_obs", "scene_obs", "action")},
        ends,
        meta={
            k: np.concatenate([p[k] for p in parts])
            for k in (
                "label",
                "skill",
                "success",
                "start_scene",
                "final_robot_obs",
                "final_scene_obs",
            )
        },
        attrs={
            "format": "ldmg-calvin-play",
            "params": params,
            "outcomes": list(OUTCOMES),
            "skills": list(SKILLS),
            "stats": stats,
        },
    )
    if not cfg.keep_shards:
        remove_shards(shard_dir)
    return {**stats, "seconds": time.time() - t0}


PROG = "ldmg calvin collect"


def parse(argv: list[str], prog: str = PROG) -> CollectConfig:
    """``ldmg calvin collect``'s options from ``argv`` (and ``--config``)."""
    return parse_with_config(CollectConfig, argv, prog)


def run(cfg: CollectConfig) -> int:
    try:
        stats = collect(cfg)
    except (FileExistsError, RuntimeError) as exc:
        print(f"ldmg calvin collect: error: {exc}", file=sys.stderr)
        return 2
    shares = ", ".join(
        f"{k} {100 * v / max(1, stats['episodes']):.1f}%"
        for k, v in stats["label_counts"].items()
        if v
    )
    rates = ", ".join(
        f"{k} {100 * v['success_rate']:.0f}%"
        for k, v in stats["per_skill"].items()
        if v["attempts"]
    )
    print(
        f"{stats['episodes']} episodes, {stats['steps']} steps (mean length "
        f"{stats['mean_episode_length']:.1f}); labels {shares}; expert success {rates}; "
        f"{stats['cpu_seconds_per_attempt']:.2f} CPU s per attempt; {stats['seconds']:.0f} s"
    )
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg calvin collect``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
