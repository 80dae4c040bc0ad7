"""``ldmg calvin frames``: static-camera frames of play data for the image phi.

Every ``stride``-th step (t = 0, stride, 2 stride, ... < T) of each chosen play episode plus
its last frame (t = T, ``meta/final_*``), rendered from the stored states by
:class:`~ldmg.benchmarks.calvin.sim.render.StaticRenderer` (no physics step) at ``size`` x
``size``, written in parts of ``part_size`` episodes (atomic ``.npz`` files; a rerun skips
finished parts, so the command is resumable).
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from ldmg.benchmarks.calvin.data.windows import load_play, window_obs_action
from ldmg.harness.cli import CliError, parse_typed
from ldmg.models.config import check_choice, check_int, from_dict
from ldmg.models.dynamics import DynamicsConfig
from ldmg.models.encoder import ConvAutoencoder, StandardizedLatent, check_image_size
from ldmg.models.io import load_checkpoint, register_model_kind
from ldmg.training.config import TrainCommon
from ldmg.training.data import FrameWindows, Split

__all__ = ['FramesConfig', 'load_frames', 'main', 'parse', 'render_frames']

# --------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class FramesConfig:
    """Render static-camera frames of play data for the image phi (every --stride-th step of
    each episode plus its last frame; resumable by parts)."""

    data: Path = Path("data/calvin_play.zarr")
    """the play data store (``ldmg calvin collect``)"""
    OUTPUTS: ClassVar[dict[str, str]] = {"out": "dir"}  # checked before any work
    out: Path = Path("data/calvin_frames64")
    """the frames directory (parts, manifest.json)"""
    size: int = 64
    """render size (pixels, square; a power of two 16..128, the encoder's image_size)"""
    stride: int = 8
    """render steps 0, stride, 2 stride, ... of each episode (must divide the chunk
    horizon 16) and the episode's last frame"""
    episodes: int | None = None
    """render the first N episodes (None: all)"""
    part_size: int = 50
    """episodes per part file"""
    progress: bool = True
    """print a line per finished part"""

    def __post_init__(self) -> None:
        check_image_size("size", self.size)
        check_choice("stride", self.stride, (1, 2, 4, 8, 16))
        if self.episodes is not None:
            check_int("episodes", self.episodes, 2)
        check_int("part_size", self.part_size, 1, 100_000)

    def params(self, n_episodes: int) -> dict[str, Any]:
        return {
            "size": self.size,
            "stride": self.stride,
            "episodes": n_episodes,
            "part_size": self.part_size,
            "data": str(Path(self.data).resolve()),
        }


def _frame_rows(ends: np.ndarray, episodes: np.ndarray, stride: int):
    """(ep, t, step row or -1 for the final frame) of the frames of ``episodes``."""
    starts = np.concatenate([[0], ends[:-1]])
    ep, t, row = [], [], []
    for e in episodes.tolist():
        n = int(ends[e] - starts[e])
        ts = np.arange(0, n, stride)
        ep += [e] * (len(ts) + 1)
        t += [*ts.tolist(), n]
        row += [*(starts[e] + ts).tolist(), -1]
    return np.array(ep, np.int64), np.array(t, np.int64), np.array(row, np.int64)


def render_frames(cfg: FramesConfig) -> dict[str, Any]:
    """Render the frames of ``cfg`` into ``cfg.out`` (see the module doc); returns a summary
    with the CPU seconds per frame."""
    from ldmg.benchmarks.calvin.sim.render import StaticRenderer
    from ldmg.harness.shards import read_replay_store

    st = read_replay_store(cfg.data)
    data, meta = st["data"], st["meta"]
    ends = np.asarray(meta["episode_ends"], np.int64)
    n = len(ends) if cfg.episodes is None else min(cfg.episodes, len(ends))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    params = cfg.params(n)
    man = out / "manifest.json"
    if man.exists() and json.loads(man.read_text()) != params:
        raise FileExistsError(f"{out} holds frames made with other options; use another --out")
    man.write_text(json.dumps(params, indent=1) + "\n")
    robot = np.asarray(data["robot_obs"], np.float64)
    scene = np.asarray(data["scene_obs"], np.float64)
    f_robot = np.asarray(meta["final_robot_obs"], np.float64)
    f_scene = np.asarray(meta["final_scene_obs"], np.float64)
    renderer = None
    cpu, frames_done, t0 = 0.0, 0, time.time()
    n_parts = -(-n // cfg.part_size)
    for p_i in range(n_parts):
        path = out / f"part{p_i:04d}.npz"
        if path.exists():
            continue
        if renderer is None:
            renderer = StaticRenderer(cfg.size)
        eps = np.arange(p_i * cfg.part_size, min(n, (p_i + 1) * cfg.part_size))
        ep, t, row = _frame_rows(ends, eps, cfg.stride)
        r = np.where(row[:, None] >= 0, robot[np.maximum(row, 0)], f_robot[ep])
        s = np.where(row[:, None] >= 0, scene[np.maximum(row, 0)], f_scene[ep])
        c0 = time.process_time()
        frames = renderer.render(r, s)
        cpu += time.process_time() - c0
        frames_done += len(frames)
        tmp = out / f"part{p_i:04d}.tmp.npz"
        np.savez(tmp, ep=ep, t=t, frames=frames)
        os.replace(tmp, path)
        if cfg.progress:
            print(
                f"part {p_i + 1}/{n_parts}: {len(frames)} frames, "
                f"{1000 * cpu / max(1, frames_done):.1f} CPU ms/frame, {time.time() - t0:.0f} s",
                flush=True,
            )
    if renderer is not None:
        renderer.close()
    summary = {
        **params,
        "frames_this_call": frames_done,
        "cpu_s_this_call": round(cpu, 1),
        "cpu_ms_per_frame": round(1000 * cpu / max(1, frames_done), 2),
        "wall_s_this_call": round(time.time() - t0, 1),
        "loadavg": os.getloadavg(),
    }
    (out / f"summary_{int(time.time())}.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def load_frames(directory: str | Path) -> dict[str, Any]:
    """Every part of a frames directory: ``ep`` (N,), ``t`` (N,), ``frames`` (N, 3, S, S)
    uint8, ``params`` (the manifest). Raises if a part is missing."""
    d = Path(directory)
    man = d / "manifest.json"
    if not man.is_file():
        raise FileNotFoundError(f"no frames at {d} (run `ldmg calvin frames`)")
    params = json.loads(man.read_text())
    n_parts = -(-params["episodes"] // params["part_size"])
    parts = []
    for p_i in range(n_parts):
        path = d / f"part{p_i:04d}.npz"
        if not path.exists():
            raise FileNotFoundError(f"{path} missing (rerun `ldmg calvin frames` to finish)")
        with np.load(path) as z:
            parts.append({k: z[k] for k in ("ep", "t", "frames")})
    return {
        "ep": np.concatenate([p["ep"] for p in parts]),
        "t": np.concatenate([p["t"] for p in parts]),
        "frames": np.concatenate([p["frames"] for p in parts]),
        "params": params,
    }


# --------------------------------------------------------------------------- the frames command


PROG = "ldmg calvin frames"


def parse(argv: list[str], prog: str = PROG) -> FramesConfig:
    return parse_typed(FramesConfig, argv, prog)


def run(cfg: FramesConfig) -> int:
    try:
        res = render_frames(cfg)
    except (FileExistsError, FileNotFoundError) as exc:
        raise CliError(str(exc)) from None
    print(json.dumps(res, default=str))
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg calvin frames``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
