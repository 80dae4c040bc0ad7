"""How far the primitives rebuild is from CALVIN's own files: a table of world positions.

For each source at the same joint states (all articulations at 0, then at the top of their
ranges): the world origins of the articulated links (from the joints), the landmark points
(:func:`ldmg.benchmarks.calvin.sim.scene.landmarks`: the same link-frame points in both), the
surface a ray
meets when cast at each landmark from the robot's side (the geometry itself: boxes against
CALVIN's meshes), each link's bounding-box centre, and the TCP and fingertip bottom at the
initial arm joints. Run ``ldmg study calvin-compare --data-dir DIR``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ldmg.benchmarks.calvin.sim.scene import (
    ARTICULATIONS,
    INITIAL_JOINTS,
    JOINT_RANGES,
    Scene,
    landmarks,
    load_scene,
)
from ldmg.harness.cli import CliError, parse_typed

__all__ = ["DEFAULT_DATA_DIR", "compare", "format_rows", "measure"]

DEFAULT_DATA_DIR = Path("/work/shared/calvin/scene_D")
# ray directions (world) toward each landmark: from the robot's side / from above
RAYS = {
    "door_handle": (0.0, 1.0, 0.0),
    "drawer_handle": (0.0, 1.0, 0.0),
    "switch": (0.0, 1.0, 0.0),
    "button": (0.0, 0.0, -1.0),
}
LINKS = ("slide_link", "drawer_link", "button_link", "switch_link", "led_link", "light_link")


def _points(p: Any, sc: Scene, top: bool) -> dict[str, np.ndarray]:
    cid = sc.client
    for name in ARTICULATIONS:
        q = JOINT_RANGES[name][1] if top else 0.0
        p.resetJointState(sc.table, sc.joints[name], q, physicsClientId=cid)
    out: dict[str, np.ndarray] = {}
    for name in ARTICULATIONS:
        out[f"{name} origin"] = np.asarray(
            p.getLinkState(sc.table, sc.joints[name], physicsClientId=cid)[4]
        )
    for name, point in landmarks(p, sc).items():
        out[f"{name} point"] = point
        d = np.asarray(RAYS[name])
        hit = p.rayTest(
            (point - 0.3 * d).tolist(), (point + 0.3 * d).tolist(), physicsClientId=cid
        )[0]
        out[f"{name} surface (ray)"] = np.asarray(hit[3]) if hit[0] >= 0 else np.full(3, np.nan)
    for link in LINKS:
        lo, hi = p.getAABB(sc.table, sc.links[link], physicsClientId=cid)
        out[f"{link} box centre"] = 0.5 * (np.asarray(lo) + np.asarray(hi))
        out[f"{link} box size"] = np.asarray(hi) - np.asarray(lo)
    if not top:
        out["tcp"] = np.asarray(
            p.getLinkState(sc.robot, sc.tcp, computeForwardKinematics=True, physicsClientId=cid)[4]
        )
        lows = [p.getAABB(sc.robot, f, physicsClientId=cid)[0][2] for f in sc.fingers]
        out["fingertip bottom z"] = np.array([np.nan, np.nan, min(lows)])
    return out


def measure(source: str, data_dir: Path | None) -> dict[bool, dict[str, np.ndarray]]:
    """Named world points (3,) of one source with every articulation at 0 (key False) and
    at the top of its range (key True), the arm at its initial joints."""
    import pybullet as p

    cid = p.connect(p.DIRECT)
    try:
        sc = load_scene(p, cid, source, data_dir)
        for j, q in zip(sc.arm, INITIAL_JOINTS, strict=True):
            p.resetJointState(sc.robot, j, q, physicsClientId=cid)
        return {top: _points(p, sc, top) for top in (False, True)}
    finally:
        p.disconnect(cid)


def compare(data_dir: Path) -> list[tuple[str, np.ndarray, np.ndarray, float]]:
    """Rows (name, rebuild (3,), CALVIN (3,), distance m) at joints 0 and at range tops
    (for sizes the largest per-axis difference)."""
    a_all, b_all = measure("primitives", None), measure("calvin", data_dir)
    rows = []
    for top in (False, True):
        a, b = a_all[top], b_all[top]
        tag = "q=max" if top else "q=0"
        for k in a:
            diff = np.nan_to_num(a[k] - b[k])
            dist = float(np.abs(diff).max()) if "size" in k else float(np.linalg.norm(diff))
            rows.append((f"{k} ({tag})", a[k], b[k], dist))
    return rows


def format_rows(rows: list[tuple[str, np.ndarray, np.ndarray, float]]) -> str:
    """A markdown table of :func:`compare`'s rows (metres)."""
    fmt = lambda v: "(" + ", ".join("-" if np.isnan(x) else f"{x:+.3f}" for x in v) + ")"  # noqa: E731
    lines = ["| point | rebuild (a) | CALVIN (b) | distance (m) |", "|---|---|---|---|"]
    lines += [f"| {n} | {fmt(a)} | {fmt(b)} | {d:.3f} |" for n, a, b, d in rows]
    return "\n".join(lines)


@dataclass(frozen=True)
class CompareCommand:
    """Print the table of world positions: the primitives rebuild against CALVIN's files."""

    data_dir: Path = DEFAULT_DATA_DIR
    """a CALVIN install's data/ folder (or a copy of scene D's asset files)"""


PROG = "ldmg study calvin-compare"


def parse(argv: list[str], prog: str = PROG) -> CompareCommand:
    return parse_typed(CompareCommand, argv, prog)


def run(cmd: CompareCommand) -> int:
    if not cmd.data_dir.exists():
        raise CliError(f"--data-dir: no such directory {cmd.data_dir}")
    print(format_rows(compare(cmd.data_dir)))
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg study calvin-compare``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user
    error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
