"""Layouts: where the agent and the four cubes start, and which cube is the goal.

A :class:`Layout` is a frozen description (nominal positions plus uniform jitter per axis);
:meth:`Layout.sample` turns it into one concrete start state. Built-in layouts live in
:data:`LAYOUTS`; users write their own as JSON files (see :func:`load_layout` and
``docs/cubes.md``) and pass the path wherever a layout name is accepted.

Only numpy is needed here (no pymunk, no gymnasium).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ldmg.benchmarks.cubetouch.sim.constants import (
    AGENT_CUBE_CLEARANCE,
    AGENT_MARGIN,
    CUBE_CUBE_CLEARANCE,
    CUBE_MARGIN,
    CUBE_NAMES,
    WORLD,
)

__all__ = [
    "LAYOUTS",
    "Layout",
    "PointSpec",
    "get_layout",
    "layout_from_dict",
    "load_layout",
]

# The training distribution (DynaGuide's placement randomiser): integer positions in
# [RANDOM_LO, RANDOM_HI), drawn one after the other, each redrawn until it is at least
# RANDOM_SPACING px from all earlier ones (agent first, then the cubes in index order).
RANDOM_LO = 40
RANDOM_HI = 470
RANDOM_SPACING = 60.0

# A jittered draw that leaves the arena or overlaps is redrawn; this many tries at most.
MAX_DRAWS = 2000
# Extra gap (px) kept between the agent and a cube in a drawn start state, so that no episode
# starts in contact.
START_GAP = 2.0

_TOP_KEYS = ("name", "agent", "cubes", "target", "avoid", "shuffle", "description")
_POINT_KEYS = ("xy", "jitter")


@dataclass(frozen=True)
class PointSpec:
    """A nominal position (px, y down) with uniform jitter of +-``jitter[k]`` px on axis k."""

    xy: tuple[float, float]
    jitter: tuple[float, float] = (0.0, 0.0)

    def to_dict(self) -> dict[str, Any]:
        jx, jy = self.jitter
        return {
            "xy": [_num(self.xy[0]), _num(self.xy[1])],
            "jitter": _num(jx) if jx == jy else [_num(jx), _num(jy)],
        }


@dataclass(frozen=True)
class Layout:
    """A start-state distribution plus the goal (``target``) and the obstacles (``avoid``).

    ``cubes`` holds one :class:`PointSpec` per cube in :data:`CUBE_NAMES` order. With
    ``shuffle`` the four cube specs are *slots*: each draw assigns the cubes to the slots in
    a random order (DynaGuide's "cubes shuffled"). With ``random_placement`` the specs are
    ignored and the training distribution is drawn instead (see :data:`RANDOM_LO`).
    """

    name: str
    agent: PointSpec
    cubes: tuple[PointSpec, PointSpec, PointSpec, PointSpec]
    target: str = "blue"
    avoid: tuple[str, ...] = ("red", "green", "yellow")
    shuffle: bool = False
    random_placement: bool = False
    description: str = ""

    @property
    def target_index(self) -> int:
        return CUBE_NAMES.index(self.target)

    @property
    def avoid_indices(self) -> tuple[int, ...]:
        return tuple(CUBE_NAMES.index(c) for c in self.avoid)

    def with_goal(self, target: str, avoid: tuple[str, ...] | list[str] | None = None) -> Layout:
        """The same placement with another goal; ``avoid`` defaults to the other three."""
        if target not in CUBE_NAMES:
            raise ValueError(f"target: unknown colour {target!r} (expected one of {CUBE_NAMES})")
        avoid = tuple(c for c in CUBE_NAMES if c != target) if avoid is None else tuple(avoid)
        return dataclasses.replace(self, target=target, avoid=avoid)

    def sample(
        self, rng: np.random.Generator, redraw: bool = True, shuffle: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One start state: ``agent_xy`` (2,), ``cube_xy`` (4, 2) in px and ``cube_angle`` (4,)
        in radians, uniform in [-pi, pi). Deterministic for a given generator state.

        ``redraw=False`` accepts the first jittered draw as is, even one that leaves the
        walls or overlaps (DynaGuide's evaluation; it is the draw ``redraw=True`` starts
        from). ``shuffle=False`` ignores the layout's ``shuffle``. Neither changes the
        ``random`` placement, whose spacing rule is the distribution itself."""
        if self.random_placement:
            return _sample_random(rng)
        slots = np.array([c.xy for c in self.cubes], dtype=np.float64)
        slot_jitter = np.array([c.jitter for c in self.cubes], dtype=np.float64)
        a_xy = np.array(self.agent.xy, dtype=np.float64)
        a_jit = np.array(self.agent.jitter, dtype=np.float64)
        for _ in range(MAX_DRAWS):
            agent = a_xy + rng.uniform(-1.0, 1.0, size=2) * a_jit
            order = rng.permutation(4) if self.shuffle and shuffle else np.arange(4)
            cubes = slots[order] + rng.uniform(-1.0, 1.0, size=(4, 2)) * slot_jitter[order]
            angles = rng.uniform(-math.pi, math.pi, size=4)
            if not redraw or _valid_start(agent, cubes):
                return agent, cubes, angles
        raise RuntimeError(
            f"layout {self.name!r}: no valid start state in {MAX_DRAWS} draws "
            "(the jitter ranges leave too little room inside the arena or between objects)"
        )

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (the schema :func:`layout_from_dict` reads)."""
        d: dict[str, Any] = {
            "name": self.name,
            "agent": self.agent.to_dict(),
            "cubes": {n: c.to_dict() for n, c in zip(CUBE_NAMES, self.cubes, strict=True)},
            "target": self.target,
            "avoid": list(self.avoid),
        }
        if self.shuffle:
            d["shuffle"] = True
        if self.description:
            d["description"] = self.description
        return d

    def to_json(self, path: str | os.PathLike[str]) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")


def _num(x: float) -> float | int:
    return int(x) if float(x).is_integer() else float(x)


def _valid_start(agent: np.ndarray, cubes: np.ndarray) -> bool:
    lo_a, hi_a = AGENT_MARGIN, WORLD - AGENT_MARGIN
    lo_c, hi_c = CUBE_MARGIN, WORLD - CUBE_MARGIN
    if np.any(agent < lo_a) or np.any(agent > hi_a):
        return False
    if np.any(cubes < lo_c) or np.any(cubes > hi_c):
        return False
    if np.min(np.linalg.norm(cubes - agent, axis=1)) < AGENT_CUBE_CLEARANCE + START_GAP:
        return False
    d = np.linalg.norm(cubes[:, None, :] - cubes[None, :, :], axis=-1)
    return bool(np.min(d[np.triu_indices(4, 1)]) >= CUBE_CUBE_CLEARANCE)


def _sample_random(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    points: list[np.ndarray] = []
    while len(points) < 5:
        cand = rng.integers(RANDOM_LO, RANDOM_HI, size=2).astype(np.float64)
        if all(np.hypot(*(cand - p)) >= RANDOM_SPACING for p in points):
            points.append(cand)
    angles = rng.uniform(-math.pi, math.pi, size=4)
    return points[0], np.stack(points[1:]), angles


# ----------------------------------------------------------------------------- parsing


def _fail(source: str, field: str, message: str) -> ValueError:
    prefix = f"{source}: " if source else ""
    return ValueError(f"{prefix}{field}: {message}")


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _parse_point(obj: Any, field: str, source: str, margin: float, what: str) -> PointSpec:
    if not isinstance(obj, Mapping):
        raise _fail(source, field, 'expected an object like {"xy": [x, y], "jitter": 0}')
    unknown = sorted(set(obj) - set(_POINT_KEYS))
    if unknown:
        raise _fail(source, f"{field}.{unknown[0]}", f"unknown key (allowed: {_POINT_KEYS})")
    if "xy" not in obj:
        raise _fail(source, f"{field}.xy", "missing")
    xy = obj["xy"]
    if not (isinstance(xy, (list, tuple)) and len(xy) == 2 and all(_is_number(v) for v in xy)):
        raise _fail(source, f"{field}.xy", f"expected two finite numbers, got {xy!r}")
    lo, hi = margin, WORLD - margin
    if not all(lo <= v <= hi for v in xy):
        raise _fail(
            source,
            f"{field}.xy",
            f"{list(xy)} is outside the arena ({what} centres must lie in "
            f"[{lo:.1f}, {hi:.1f}] px on both axes)",
        )
    jit = obj.get("jitter", 0)
    if _is_number(jit):
        jit = (jit, jit)
    if not (
        isinstance(jit, (list, tuple))
        and len(jit) == 2
        and all(_is_number(v) and 0 <= v <= WORLD for v in jit)
    ):
        raise _fail(
            source,
            f"{field}.jitter",
            f"expected a number or two numbers in [0, {WORLD}] px, got {obj.get('jitter')!r}",
        )
    return PointSpec(xy=(float(xy[0]), float(xy[1])), jitter=(float(jit[0]), float(jit[1])))


def layout_from_dict(
    d: Mapping[str, Any], source: str = "", default_name: str = "custom"
) -> Layout:
    """Validate a layout given in the JSON schema and build it.

    Raises ``ValueError`` whose message starts with the offending field (``cubes.red.xy``,
    ``agent.jitter``, ``target``, ...), prefixed with ``source`` when given.
    """
    if not isinstance(d, Mapping):
        raise _fail(source, "layout", "expected a JSON object at the top level")
    unknown = sorted(set(d) - set(_TOP_KEYS))
    if unknown:
        raise _fail(source, unknown[0], f"unknown key (allowed: {_TOP_KEYS})")
    name = d.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise _fail(source, "name", f"expected a non-empty string, got {name!r}")
    if not re.fullmatch(r"[A-Za-z0-9_=+-][A-Za-z0-9_.=+-]{0,99}", name):
        # The name names output files (runs/conditions/NAME.json, OUT/cells/NAME__...).
        raise _fail(
            source, "name", f"expected letters, digits and _.=+- (no / or leading .), got {name!r}"
        )
    if "agent" not in d:
        raise _fail(source, "agent", "missing")
    agent = _parse_point(d["agent"], "agent", source, AGENT_MARGIN, "agent")
    if "cubes" not in d:
        raise _fail(source, "cubes", "missing")
    cubes_obj = d["cubes"]
    if not isinstance(cubes_obj, Mapping):
        raise _fail(source, "cubes", f"expected an object with the keys {CUBE_NAMES}")
    for key in cubes_obj:
        if key not in CUBE_NAMES:
            raise _fail(source, f"cubes.{key}", f"unknown colour (expected one of {CUBE_NAMES})")
    for key in CUBE_NAMES:
        if key not in cubes_obj:
            raise _fail(source, f"cubes.{key}", "missing (every layout places all four cubes)")
    cubes = tuple(
        _parse_point(cubes_obj[n], f"cubes.{n}", source, CUBE_MARGIN, "cube") for n in CUBE_NAMES
    )
    for i in range(4):
        for j in range(i):
            dist = math.dist(cubes[i].xy, cubes[j].xy)
            if dist < CUBE_CUBE_CLEARANCE:
                raise _fail(
                    source,
                    f"cubes.{CUBE_NAMES[i]}",
                    f"overlaps cubes.{CUBE_NAMES[j]} (centres {dist:.1f} px apart; cubes need "
                    f">= {CUBE_CUBE_CLEARANCE:.1f} px to be clear at any rotation)",
                )
        dist = math.dist(cubes[i].xy, agent.xy)
        if dist < AGENT_CUBE_CLEARANCE + START_GAP:
            raise _fail(
                source,
                "agent",
                f"overlaps cubes.{CUBE_NAMES[i]} (centres {dist:.1f} px apart; need "
                f">= {AGENT_CUBE_CLEARANCE + START_GAP:.1f} px)",
            )
    target = d.get("target", "blue")
    if not isinstance(target, str) or target not in CUBE_NAMES:
        raise _fail(source, "target", f"unknown colour {target!r} (expected one of {CUBE_NAMES})")
    if "avoid" in d:
        avoid = d["avoid"]
        if not isinstance(avoid, (list, tuple)):
            raise _fail(source, "avoid", f"expected a list of colours, got {avoid!r}")
        for c in avoid:
            if not isinstance(c, str) or c not in CUBE_NAMES:
                raise _fail(source, "avoid", f"unknown colour {c!r} (expected one of {CUBE_NAMES})")
        if target in avoid:
            raise _fail(source, "avoid", f"contains the target {target!r}")
        if len(set(avoid)) != len(avoid):
            raise _fail(source, "avoid", f"lists a colour twice: {list(avoid)}")
        avoid = tuple(avoid)
    else:
        avoid = tuple(c for c in CUBE_NAMES if c != target)
    shuffle = d.get("shuffle", False)
    if not isinstance(shuffle, bool):
        raise _fail(source, "shuffle", f"expected true or false, got {shuffle!r}")
    description = d.get("description", "")
    if not isinstance(description, str):
        raise _fail(source, "description", f"expected a string, got {description!r}")
    layout = Layout(
        name=name,
        agent=agent,
        cubes=cubes,  # type: ignore[arg-type]
        target=target,
        avoid=avoid,
        shuffle=shuffle,
        description=description,
    )
    try:
        layout.sample(np.random.default_rng(0))
    except RuntimeError as exc:
        raise _fail(source, "jitter", str(exc)) from None
    return layout


def load_layout(path: str | os.PathLike[str]) -> Layout:
    """Read and validate a layout JSON file (name defaults to the file's stem)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ValueError(f"{p}: cannot read layout file: {exc}") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not valid JSON: {exc}") from None
    except RecursionError:
        raise ValueError(f"{p}: JSON nested too deeply to be a layout") from None
    return layout_from_dict(d, source=str(p), default_name=p.stem)


def get_layout(name_or_path: str | os.PathLike[str] | Layout) -> Layout:
    """A built-in layout by name, a :class:`Layout` as is, or a layout JSON file by path."""
    if isinstance(name_or_path, Layout):
        return name_or_path
    key = os.fspath(name_or_path)
    if key in LAYOUTS:
        return LAYOUTS[key]
    if key.endswith(".json") or os.path.exists(key):
        return load_layout(key)
    raise ValueError(
        f"layout: unknown layout {key!r}: expected one of {sorted(LAYOUTS)} or a path to a "
        ".json file"
    )


# ----------------------------------------------------------------------------- built-ins

_BUILTIN_SPECS: dict[str, dict[str, Any]] = {
    "cube_blockade": {
        "description": "Red sits between the agent and the Blue goal (DynaGuide).",
        "agent": {"xy": [450, 250], "jitter": 60},
        "cubes": {
            "blue": {"xy": [60, 250], "jitter": 60},
            "red": {"xy": [320, 250], "jitter": 60},
            "green": {"xy": [320, 450], "jitter": 60},
            "yellow": {"xy": [320, 60], "jitter": 60},
        },
    },
    "early_decision": {
        "description": "Cubes in the four quadrants, shuffled; the agent starts in the middle "
        "(DynaGuide).",
        "agent": {"xy": [255, 255], "jitter": 70},
        "cubes": {
            "blue": {"xy": [128, 128], "jitter": 90},
            "red": {"xy": [128, 384], "jitter": 90},
            "green": {"xy": [384, 384], "jitter": 90},
            "yellow": {"xy": [384, 128], "jitter": 90},
        },
        "shuffle": True,
    },
    "late_decision": {
        "description": "Cubes in a tight cluster at the bottom left, shuffled; the agent starts "
        "top right (DynaGuide).",
        "agent": {"xy": [420, 120], "jitter": 70},
        "cubes": {
            "blue": {"xy": [100, 340], "jitter": [0, 25]},
            "red": {"xy": [100, 420], "jitter": [0, 25]},
            "green": {"xy": [150, 460], "jitter": [25, 0]},
            "yellow": {"xy": [230, 460], "jitter": [25, 0]},
        },
        "shuffle": True,
    },
    "diagonal": {
        "description": "Agent and Blue at opposite corners, Red on the diagonal between them, "
        "Yellow and Green beside it (this project's definition; no paper gives numbers).",
        "agent": {"xy": [450, 450], "jitter": 30},
        "cubes": {
            "blue": {"xy": [70, 70], "jitter": 30},
            "red": {"xy": [260, 260], "jitter": 30},
            "green": {"xy": [200, 400], "jitter": 30},
            "yellow": {"xy": [400, 200], "jitter": 30},
        },
    },
    "obstacle_on_line": {
        "description": "One obstacle between agent and goal: Red on the straight line from the "
        "agent to Blue, Green and Yellow in the corners behind the agent (designed for the "
        "scale and sensitivity studies).",
        "agent": {"xy": [430, 256], "jitter": 20},
        "cubes": {
            "blue": {"xy": [70, 256], "jitter": 20},
            "red": {"xy": [250, 256], "jitter": 10},
            "green": {"xy": [440, 460], "jitter": 15},
            "yellow": {"xy": [440, 52], "jitter": 15},
        },
    },
    "two_in_a_row": {
        "description": "Two obstacles in a row on the line from the agent to Blue (Red nearer the "
        "agent, then Green), Yellow in a corner behind the agent (designed for the scale and "
        "sensitivity studies).",
        "agent": {"xy": [450, 256], "jitter": 15},
        "cubes": {
            "blue": {"xy": [55, 256], "jitter": 15},
            "red": {"xy": [330, 256], "jitter": 10},
            "green": {"xy": [190, 256], "jitter": 10},
            "yellow": {"xy": [450, 52], "jitter": 15},
        },
    },
    "wall_of_three": {
        "description": "Blue behind a wall of three: Green, Red and Yellow 60 px apart across "
        "the line from the agent to Blue, too close for the agent to pass between them; the wall "
        "reaches further below the line than above it, so the short way round is over its top "
        "(designed for the scale and sensitivity studies).",
        "agent": {"xy": [440, 256], "jitter": 20},
        "cubes": {
            "blue": {"xy": [70, 256], "jitter": 20},
            "red": {"xy": [255, 286], "jitter": 1},
            "green": {"xy": [255, 226], "jitter": 1},
            "yellow": {"xy": [255, 346], "jitter": 1},
        },
    },
}


def _builtins() -> dict[str, Layout]:
    centre = (RANDOM_LO + RANDOM_HI - 1) / 2.0
    half = (RANDOM_HI - 1 - RANDOM_LO) / 2.0
    spread = PointSpec(xy=(centre, centre), jitter=(half, half))
    out = {
        "random": Layout(
            name="random",
            agent=spread,
            cubes=(spread, spread, spread, spread),
            random_placement=True,
            description="The training distribution: agent and cubes at random integer "
            f"positions in [{RANDOM_LO}, {RANDOM_HI}) px, pairwise >= {RANDOM_SPACING:g} px apart.",
        )
    }
    for name, spec in _BUILTIN_SPECS.items():
        out[name] = layout_from_dict({"name": name, **spec}, source=f"built-in layout {name}")
    return out


LAYOUTS: dict[str, Layout] = _builtins()
