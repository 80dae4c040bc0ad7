"""``ldmg cubes export-lerobot``: CubeTouch demonstrations as a LeRobotDataset on disk.

    ldmg cubes export-lerobot --data data/cubes.zarr --out data/cubes_lerobot --split train
    ldmg cubes export-lerobot --data data/cubes.zarr --out data/cubes_img --images --image-size 32

Written through LeRobot's own dataset API (``LeRobotDataset.create``, ``add_frame`` per step,
``save_episode`` per episode, ``finalize``), so LeRobot's readers, statistics and
``lerobot-train`` take it as they take any local dataset (``--dataset.root DIR``; nothing
goes to the hub). Needs LeRobot's ``dataset`` extra (the LeRobot environment).

Columns, per step, in the env's [-1, 1] frame (``(px / 512 - 0.5) 2``, as the project's state
policy sees it):

- ``observation.state`` (2,): the agent's xy; ``observation.environment_state`` (8,): the
  four cubes' xy (blue, red, green, yellow): the split :mod:`ldmg.integrations.lerobot.eval_policy`
  expects of a ``--policy lerobot:DIR`` checkpoint;
- ``action`` (2,): the commanded target in [-1, 1];
- ``outcome`` (1,) int64: the cube the episode touched (0 blue, 1 red, 2 green, 3 yellow),
  the same on every step of an episode; ``layout_id`` (1,) int64: the store's layout;
- with ``--images``: ``observation.images.top`` (S, S, 3) uint8, the benchmark's renderer
  (:func:`ldmg.benchmarks.cubetouch.sim.render.render_batch`) at ``--image-size`` S.

``meta/ldmg.json`` records the source store, the split and the outcome names. The task
string of every frame is ``"touch a cube"`` (the demonstrations are not conditioned on
the target). ``--split train`` keeps the project's training layouts (``split_by_layout``
with ``--val-fraction 0.1``, seed 0: the shipped policy's split), ``val`` the held-out ones.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ldmg.harness.cli import CliError, parse_typed

PROG = "ldmg cubes export-lerobot"
TASK = "touch a cube"
IMAGE_KEY = "observation.images.top"
FPS = 10  # CubeTouch's control rate (sim.constants.CONTROL_HZ)
OUTCOME_NAMES = ("blue", "red", "green", "yellow")


@dataclass(frozen=True)
class ExportCommand:
    """Write CubeTouch demonstrations as a LeRobotDataset (LeRobot's dataset API)."""

    data: Path
    """the demonstration store (ldmg cubes collect)"""
    out: Path
    """the dataset root to create (must not exist, unless --overwrite)"""
    split: Literal["all", "train", "val"] = "all"
    """which episodes: all, or the project's training / held-out layouts"""
    val_fraction: float = 0.1
    split_seed: int = 0
    max_episodes: int | None = None
    """only the first N episodes of the split (None: all)"""
    images: bool = False
    """also write observation.images.top, rendered by the benchmark's renderer"""
    image_size: int = 32
    repo_id: str = "ldmg/cubetouch"
    """the dataset's name inside its metadata (nothing is pushed)"""
    overwrite: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        if self.max_episodes is not None and self.max_episodes < 1:
            raise ValueError(f"max_episodes must be >= 1, got {self.max_episodes}")
        if self.image_size not in (16, 32, 64, 128, 256, 512):
            raise ValueError(
                f"image_size must be 16, 32, 64, 128, 256 or 512, got {self.image_size}"
            )


def features(images: bool, image_size: int) -> dict[str, dict[str, Any]]:
    """The LeRobotDataset features of an export."""
    cubes = [f"{c}_{a}" for c in OUTCOME_NAMES for a in "xy"]
    out: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["agent_x", "agent_y"]},
        "observation.environment_state": {"dtype": "float32", "shape": (8,), "names": cubes},
        "action": {"dtype": "float32", "shape": (2,), "names": ["target_x", "target_y"]},
        "outcome": {"dtype": "int64", "shape": (1,), "names": None},
        "layout_id": {"dtype": "int64", "shape": (1,), "names": None},
    }
    if images:
        out[IMAGE_KEY] = {
            "dtype": "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        }
    return out


def select_episodes(ds: Any, cmd: ExportCommand) -> np.ndarray:
    """The store's episode indices an export writes."""
    from ldmg.benchmarks.cubetouch.data.store import split_by_layout

    if cmd.split == "all":
        eps = np.arange(ds.n_episodes)
    else:
        train, val = split_by_layout(ds, cmd.val_fraction, cmd.split_seed)
        eps = train if cmd.split == "train" else val
    return eps[: cmd.max_episodes] if cmd.max_episodes is not None else eps


def export(cmd: ExportCommand) -> dict[str, Any]:
    """Write the dataset; returns the summary also written to ``meta/ldmg.json``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    from ldmg.benchmarks.cubetouch.data.store import CubeDataset
    from ldmg.benchmarks.cubetouch.sim.render import render_batch

    t0 = time.perf_counter()
    ds = CubeDataset(cmd.data)
    eps = select_episodes(ds, cmd)
    if len(eps) == 0:
        raise CliError(f"--split {cmd.split}: no episodes in {cmd.data}")
    obs = ds.state_obs()
    out = LeRobotDataset.create(
        repo_id=cmd.repo_id,
        fps=FPS,
        features=features(cmd.images, cmd.image_size),
        root=cmd.out,
        robot_type="cubetouch",
        use_videos=False,
    )
    try:
        for e in tqdm(eps, disable=not cmd.progress, desc="export", dynamic_ncols=True):
            sl = ds.episode_slice(int(e))
            o, a = obs[sl], ds.action[sl]
            label = np.array([ds.labels[e]], np.int64)
            layout = np.array([ds.layout_ids[e]], np.int64)
            img = None
            if cmd.images:
                img = render_batch(
                    ds.agent_pos[sl], ds.cube_pos[sl], ds.cube_angle[sl], cmd.image_size
                )
            for t in range(len(a)):
                frame = {
                    "observation.state": o[t, :2],
                    "observation.environment_state": o[t, 2:],
                    "action": a[t],
                    "outcome": label,
                    "layout_id": layout,
                    "task": TASK,
                }
                if img is not None:
                    frame[IMAGE_KEY] = img[t]
                out.add_frame(frame)
            out.save_episode()
    finally:
        out.finalize()
    summary = {
        "source": str(cmd.data),
        "source_attrs": {k: v for k, v in ds.attrs.items() if isinstance(v, str | int | float)},
        "split": cmd.split,
        "val_fraction": cmd.val_fraction,
        "split_seed": cmd.split_seed,
        "episodes": len(eps),
        "frames": int(ds.episode_lengths[eps].sum()),
        "outcome_key": "outcome",
        "outcome_names": list(OUTCOME_NAMES),
        "images": cmd.images,
        "image_size": cmd.image_size if cmd.images else None,
        "seconds": round(time.perf_counter() - t0, 2),
    }
    (Path(cmd.out) / "meta" / "ldmg.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def parse(argv: list[str], prog: str = PROG) -> ExportCommand:
    return parse_typed(ExportCommand, argv, prog)


def run(cmd: ExportCommand) -> int:
    try:
        import lerobot.datasets.lerobot_dataset  # noqa: F401
    except ImportError as err:
        raise CliError(
            f"lerobot (with its dataset extra) is not installed ({err}): "
            "pip install 'ldmg[lerobot]' (Python >= 3.12)"
        ) from None
    if not Path(cmd.data).exists():
        raise CliError(f"--data: no such store {cmd.data}")
    if Path(cmd.out).exists():
        if not cmd.overwrite:
            raise CliError(f"--out: {cmd.out} exists (use --overwrite to replace it)")
        shutil.rmtree(cmd.out)
    try:
        summary = export(cmd)
    except BaseException:
        shutil.rmtree(cmd.out, ignore_errors=True)  # nothing half-written is left
        raise
    print(json.dumps(summary, indent=2))
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg cubes export-lerobot``: a user error is one line on stderr and status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
