"""What the sampling loop does to a learned policy's chunks, against the demonstrations.

    ldmg study loop [--policy DIR] [--data data/cubes.zarr]
        [--windows 1024] [--out results/same_k/policy_shipped.json]

The same four loops as :mod:`ldmg.studies.same_k` (plain DDIM, same-k M = 2 and 4,
re-noised M = 4; s = 0), from the same initial noise, on validation windows of the policy's
own dataset (the layouts held out of its training split): the episodes' first steps (the
agent at rest, where the four cubes are four modes) and windows from later in the episodes
(step >= 10, the agent already on its way). Per loop and group: the mean norm of the
executed actions over the demonstrations' on the same windows (the ideal denoiser keeps
it at 1.00, :mod:`ldmg.studies.same_k`), and the RMS distance of the executed actions to
the demonstration's (later steps only, where the demonstration's chunk is nearly the only
mode).

With ``--rollouts N`` it also runs N unguided episodes on ``random`` layouts (``ldmg cubes eval``'s
runner and start states, seed ``--rollout-seed``) under plain DDIM and same-k M = 4 and
describes the episodes that touch nothing within the horizon: where the agent ends (its
distance to the nearest cube centre and to the nearest wall, px) and how far it moved over
its last 100 steps; and the ones that touch: their length, speed (px per step) and
straightness, beside the demonstrations' (:func:`path_stats`). Each loop's counts, shares
among touching runs and mean episode length are those of ``ldmg cubes eval --layout random
--methods none --seed SEED`` (with ``--substeps 1`` for plain DDIM): the same runner,
settings and start states.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ldmg.benchmarks.cubetouch.data.store import load_split
from ldmg.harness.cli import parse_with_config
from ldmg.models.io import default_policy_path, load_policy
from ldmg.sampler import GuidanceConfig, GuidedDDIMSampler
from ldmg.studies.same_k import LOOPS

PROG = "ldmg study loop"


@dataclass(frozen=True)
class LoopCommand:
    """Compare the unguided policy's chunks under plain DDIM, same-k and re-noised repeats
    with the demonstrations. --config FILE.json supplies any option."""

    policy: Path | None = None
    """policy checkpoint directory (default: the shipped one)"""
    data: Path = Path("data/cubes.zarr")
    """the policy's training store (its held-out layouts are used)"""
    windows: int = 1024
    """windows per group (first steps; later steps)"""
    seed: int = 0
    rollouts: int = 0
    """unguided episodes per loop on random layouts (0: none)"""
    rollout_seed: int = 123
    """seed of those episodes (``ldmg cubes eval --seed``)"""
    rollout_horizon: int = 400
    """control steps per episode (``ldmg cubes eval --horizon``)"""
    threads: int = 1
    """torch intra-op threads"""
    out: Path | None = None
    """write the JSON here"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        if isinstance(self.windows, int) and not 8 <= self.windows <= 100_000:
            raise ValueError(f"windows must be in [8, 100000], got {self.windows}")
        if isinstance(self.threads, int) and self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")


def parse(argv: list[str], prog: str = PROG) -> LoopCommand:
    return parse_with_config(LoopCommand, argv, prog)


def run(a: LoopCommand) -> int:
    torch.set_num_threads(a.threads)
    if not a.data.exists():
        raise FileNotFoundError(f"--data: no dataset at {a.data} (ldmg cubes collect writes one)")
    t0 = time.perf_counter()
    policy = load_policy(a.policy).eval()
    cfg = policy.config
    split = load_split(
        str(a.data), 0.1, 0, cfg.obs_horizon, cfg.horizon, action_offset=cfg.chunk_start
    )
    val = split.val
    rng = np.random.default_rng(a.seed)
    steps = val.gather(np.arange(len(val)))["step"]
    groups = {
        "first steps": rng.choice(np.flatnonzero(steps == 0), a.windows, replace=True),
        "later steps (>= 10)": rng.choice(np.flatnonzero(steps >= 10), a.windows, replace=True),
    }
    a0, na = cfg.action_start, cfg.n_action_steps
    out: dict = {"command": {k: str(v) for k, v in asdict(a).items()}, "groups": {}}
    for gname, idx in groups.items():
        batch = val.gather(idx)
        obs = torch.from_numpy(batch["obs"])
        demo = torch.from_numpy(batch["action"])[:, a0 : a0 + na]
        demo_norm = float(demo.norm(dim=-1).mean())
        rows = {}
        for lname, (repeats, mode) in LOOPS.items():
            guidance = GuidanceConfig(rule="none", repeats=repeats, repeat_mode=mode)
            if cfg.objective == "flow":  # the policy's own sampler (Euler, same steps)
                sampler = policy.default_sampler(guidance)
            else:
                sampler = GuidedDDIMSampler(cfg.schedule, guidance)
            gen = torch.Generator().manual_seed(a.seed)
            act = policy.predict_action(obs, sampler=sampler, generator=gen)["action"]
            rows[lname] = {
                "norm_ratio": round(float(act.norm(dim=-1).mean()) / demo_norm, 4),
                "rms_to_demo": round(float(((act - demo) ** 2).sum(-1).mean().sqrt()), 4),
            }
        out["groups"][gname] = {"demo_action_norm": round(demo_norm, 4), "loops": rows}
    if a.rollouts:
        out["rollouts"] = stuck_episodes(policy, a.rollouts, a.rollout_seed, a.rollout_horizon)
        out["demo_paths"] = demo_path_stats(a.data)
        print(f"demonstrations: {out['demo_paths']}")
        for lname, r in out["rollouts"].items():
            print(f"{lname}: {r['untouched']} of {a.rollouts} touch nothing; {r['summary']}")
            print(f"  touching episodes: {r['touching_paths']}; mean steps {r['mean_steps']}")
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    lines = [
        "| windows | loop | action norm / demos' | RMS to the demo's actions |",
        "|---|---|---|---|",
    ]
    for gname, g in out["groups"].items():
        for lname, r in g["loops"].items():
            lines.append(f"| {gname} | {lname} | {r['norm_ratio']:.2f} | {r['rms_to_demo']:.3f} |")
    print("\n".join(lines))
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        out["policy"] = str(a.policy or default_policy_path())
        out["table"] = lines
        a.out.write_text(json.dumps(out, indent=2) + "\n")
    return 0


def stuck_episodes(policy, runs: int, seed: int, horizon: int = 400) -> dict:
    """Per loop (plain DDIM, same-k M = 4): the episodes on ``random`` layouts that touch
    nothing, where they end and how much they still move."""
    from ldmg.benchmarks.cubetouch.evaluation.rollout import EvalSettings, run_cell
    from ldmg.benchmarks.cubetouch.sim.constants import WORLD
    from ldmg.benchmarks.cubetouch.sim.layouts import get_layout
    from ldmg.benchmarks.cubetouch.sim.vector import make_batch_env
    from ldmg.harness.runner import episode_seed

    layout = get_layout("random")
    out = {}
    for lname, substeps in (("plain DDIM (M = 1)", 1), ("same-k M = 4", 4)):
        kind = "flow" if getattr(policy.config, "objective", "ddpm") == "flow" else "ddim"
        s = EvalSettings(substeps=substeps, horizon=horizon, sampler=kind)
        res = run_cell(
            policy, None, layout, "none", runs, seed, s, progress=False, record_trajectories=True
        )
        env = make_batch_env(
            s.backend,
            layout,
            runs,
            s.horizon,
            contact=s.contact,
            layout_redraw=s.layout_redraw,
            layout_shuffle=s.layout_shuffle,
        )
        env.reset([episode_seed(seed, i) for i in range(runs)], None)
        states = env.full_states(np.arange(runs))
        rows = []
        for i in np.flatnonzero(res.outcomes < 0):
            path = np.asarray(res.trajectories[i], np.float64)
            end = path[-1]
            cubes = np.asarray(states[i]["cube_pos"], np.float64).reshape(-1, 2)
            rows.append(
                {
                    "episode": int(i),
                    "end": [round(float(v), 1) for v in end],
                    "to_nearest_cube": round(float(np.linalg.norm(cubes - end, axis=1).min()), 1),
                    "to_nearest_wall": round(float(min(end.min(), WORLD - end.max())), 1),
                    "moved_last_100": round(
                        float(np.linalg.norm(path[-1] - path[max(0, len(path) - 101)])), 1
                    ),
                }
            )
        touched = [
            np.asarray(t, np.float64)
            for t, o in zip(res.trajectories, res.outcomes, strict=True)
            if o >= 0
        ]
        summary = "none"
        if rows:
            med = {
                k: float(np.median([r[k] for r in rows]))
                for k in ("to_nearest_cube", "to_nearest_wall", "moved_last_100")
            }
            summary = (
                f"median end {med['to_nearest_cube']:.0f} px from the nearest cube, "
                f"{med['to_nearest_wall']:.0f} px from the nearest wall, moved "
                f"{med['moved_last_100']:.0f} px over the last 100 steps"
            )
        cell = res.to_dict()
        out[lname] = {
            "untouched": len(rows),
            "summary": summary,
            "counts": cell["counts"],
            "rates_touching": cell["rates_touching"],
            "mean_steps": cell["mean_steps"],
            "touching_paths": path_stats(touched),
            "episodes": rows,
        }
    return out


def path_stats(paths: list[np.ndarray]) -> dict:
    """How the agent moves along the given paths ((L_i, 2) px each): mean number of steps,
    median over paths of the mean px per step, and median straightness (net displacement
    over path length, 1 for a straight line)."""
    if not paths:
        return {"paths": 0}
    speed, straight = [], []
    for p in paths:
        d = np.linalg.norm(np.diff(p, axis=0), axis=1)
        speed.append(d.mean() if len(d) else 0.0)
        straight.append(np.linalg.norm(p[-1] - p[0]) / max(d.sum(), 1e-9))
    return {
        "paths": len(paths),
        "mean_steps": round(float(np.mean([len(p) - 1 for p in paths])), 1),
        "median_px_per_step": round(float(np.median(speed)), 2),
        "median_straightness": round(float(np.median(straight)), 3),
    }


def demo_path_stats(data: Path, episodes: int = 1000) -> dict:
    """:func:`path_stats` of the first ``episodes`` demonstrations of a CubeTouch store
    (their agent positions, start to the state before the last action); ``mean_steps``
    is their mean number of actions, the episode length the env counts."""
    import zarr

    g = zarr.open_group(str(data), mode="r")
    ends = np.asarray(g["meta"]["episode_ends"][:episodes])
    pos = np.asarray(g["data"]["agent_pos"][: int(ends[-1])], np.float64)
    starts = np.concatenate([[0], ends[:-1]])
    stats = path_stats([pos[a:b] for a, b in zip(starts, ends, strict=True)])
    return {**stats, "mean_steps": round(float(np.mean(ends - starts)), 1)}


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg study loop``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
