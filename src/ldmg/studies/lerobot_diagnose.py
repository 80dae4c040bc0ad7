"""``ldmg study lerobot-diagnose``: two diagnostics of a LeRobot DiffusionPolicy on CubeTouch
(LeRobot environment), printed as JSON.

    ldmg study lerobot-diagnose --data data/cubes.zarr \
        --policy lerobot:runs/lerobot/checkpoints/last/pretrained_model_ema

1. The executed actions' MSE to the held-out demonstrations (``--windows`` validation
   windows of the project's layout split, one draw), the LeRobot policy against the
   project's (``--baseline``, default the shipped one); 2. where ``--episodes`` unguided
   episodes on ``--layout`` go: motion per step and net displacement over their last 100
   steps (a policy that dithers moves but gets nowhere).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ldmg.harness.cli import CliError, parse_typed

PROG = "ldmg study lerobot-diagnose"


@dataclass(frozen=True)
class DiagnoseCommand:
    """Action MSE to held-out demonstrations, and where unguided episodes go."""

    policy: str
    """the LeRobot policy, lerobot:DIR"""
    data: Path = Path("data/cubes.zarr")
    """the demonstration store (its held-out layouts: val_fraction 0.1, split seed 0)"""
    baseline: Path | None = None
    """the project's policy checkpoint compared (default: the shipped one)"""
    windows: int = 100
    """held-out windows (every 40th of the first 40 x N)"""
    max_episodes: int = 2000
    layout: str = "diagonal"
    episodes: int = 8
    seed: int = 0
    threads: int = 1

    def __post_init__(self) -> None:
        if self.windows < 1 or self.episodes < 1:
            raise ValueError("windows and episodes must be >= 1")


def diagnose(cmd: DiagnoseCommand) -> dict[str, Any]:
    from ldmg.benchmarks.cubetouch.data.store import load_split
    from ldmg.benchmarks.cubetouch.evaluation.rollout import EvalSettings, run_cell
    from ldmg.integrations.lerobot.eval_policy import is_lerobot_spec, load_lerobot_policy
    from ldmg.models.io import default_policy_path, load_policy

    if not is_lerobot_spec(cmd.policy):
        raise CliError(f"--policy: expected lerobot:DIR, got {cmd.policy!r}")
    if not cmd.data.exists():
        raise CliError(f"--data: no such store {cmd.data}")
    torch.set_num_threads(cmd.threads)
    lerobot = load_lerobot_policy(cmd.policy)
    shipped = load_policy(cmd.baseline or default_policy_path())
    split = load_split(str(cmd.data), 0.1, 0, 2, 16, cmd.max_episodes, action_offset=-1)
    idx = np.arange(0, 40 * cmd.windows, 40)
    idx = idx[idx < len(split.val)]
    w = split.val.gather(idx)
    obs = torch.from_numpy(w["obs"])
    truth = torch.from_numpy(w["action"])[:, 1:15]  # steps t ... t+13 (chunk t-1 ... t+14)
    out: dict[str, Any] = {"windows": len(idx), "mse": {}}
    for name, pol in (("lerobot", lerobot), ("baseline", shipped)):
        gen = torch.Generator().manual_seed(cmd.seed)
        a = pol.predict_action(obs, generator=gen)["action"][:, :14]
        out["mse"][name] = float(((a - truth) ** 2).mean())
    r = run_cell(
        lerobot,
        None,
        cmd.layout,
        "none",
        cmd.episodes,
        cmd.seed,
        EvalSettings(),
        progress=False,
        record_trajectories=True,
    )
    rows = []
    for t in r.trajectories or []:
        d = np.linalg.norm(np.diff(t, axis=0), axis=1)
        tail = min(100, len(t) - 1)
        rows.append(
            {
                "steps": len(t) - 1,
                "px_per_step_last100": float(d[-tail:].mean()) if tail else 0.0,
                "net_px_last100": float(np.linalg.norm(t[-1] - t[-1 - tail])),
            }
        )
    out["episodes"] = rows
    out["policy"] = {k: lerobot.checkpoint.get(k) for k in ("kind", "sha256")}
    out["baseline_sha256"] = shipped.checkpoint["sha256"]
    return out


def parse(argv: list[str], prog: str = PROG) -> DiagnoseCommand:
    return parse_typed(DiagnoseCommand, argv, prog)


def run(cmd: DiagnoseCommand) -> int:
    print(json.dumps(diagnose(cmd), indent=2))
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg study lerobot-diagnose``: a user error is one line on stderr and status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
