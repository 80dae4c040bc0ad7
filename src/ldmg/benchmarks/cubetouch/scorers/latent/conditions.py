"""Guidance conditions from outcome frames: the paper's "guidance images".

For a layout L and an outcome cube c, the scripted expert
(:mod:`ldmg.benchmarks.cubetouch.data.expert`) is run
toward c on jittered instances of L (``L.sample``), and the frame in which a demonstration
*touched c* (the env's state right after the contact, the same frame the dynamics model is
trained to predict) is kept; other demos are discarded. Instances are shared between the
outcomes: instance i is drawn once and demonstrated toward every outcome still short of
``n`` frames, up to ``tries`` expert draws each (as ``ldmg cubes collect`` does).

A :class:`ConditionSet` stores the *states* of those frames (JSON, small, encoder-free), so
one file serves every phi: :meth:`ConditionSet.embed` renders and encodes them. Positives
are the frames of the target cube, and each obstacle j gets the frames of its cube as its
own avoid group (eq. 4).
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ldmg.benchmarks.cubetouch.sim.constants import CUBE_NAMES
from ldmg.benchmarks.cubetouch.sim.layouts import Layout, get_layout, layout_from_dict

FORMAT = "ldmg-conditions"
VERSION = 1
STATE_FIELDS = ("agent_pos", "cube_pos", "cube_angle")
# Layout fields that do not change where things are (ignored when matching a file to a
# layout: the same frames serve any choice of target and obstacles).
_GOAL_FIELDS = ("target", "avoid", "description")


def _placement(layout: Layout) -> dict[str, Any]:
    d = layout.to_dict()
    return {k: v for k, v in d.items() if k not in _GOAL_FIELDS}


@dataclass
class ConditionSet:
    """Outcome frames of one layout. ``states[cube]``: full states of its frames
    (``agent_pos`` (n, 2), ``cube_pos`` (n, 4, 2), ``cube_angle`` (n, 4)); ``steps[cube]``:
    the demo's step of contact; ``stats[cube]``: demos tried and kept."""

    layout: Layout
    n: int
    seed: int
    states: dict[str, dict[str, np.ndarray]]
    steps: dict[str, list[int]] = field(default_factory=dict)
    stats: dict[str, dict[str, int]] = field(default_factory=dict)

    @property
    def outcomes(self) -> tuple[str, ...]:
        return tuple(c for c in CUBE_NAMES if c in self.states)

    def matches(self, layout: Layout) -> bool:
        """Whether these frames were drawn from ``layout``'s placement."""
        return _placement(self.layout) == _placement(layout)

    def embed(self, encoder: Any, outcomes: Iterable[str] | None = None) -> dict[str, torch.Tensor]:
        """phi of each outcome's frames: cube -> (n_c, Z)."""
        out = {}
        for c in outcomes if outcomes is not None else self.outcomes:
            if c not in self.states:
                raise KeyError(
                    f"conditions for layout {self.layout.name!r} have no frames of {c!r} "
                    f"(have {list(self.outcomes)})"
                )
            out[c] = encoder.encode_states(self.states[c])
        return out

    # -- JSON -----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "layout": self.layout.to_dict(),
            "n": self.n,
            "seed": self.seed,
            "outcomes": {
                c: {
                    "states": {k: self.states[c][k].tolist() for k in STATE_FIELDS},
                    "steps": list(self.steps.get(c, [])),
                    **self.stats.get(c, {}),
                }
                for c in self.outcomes
            },
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "") -> ConditionSet:
        if not isinstance(d, dict) or d.get("format") != FORMAT or d.get("version") != VERSION:
            raise ValueError(f"{source}: not an {FORMAT} v{VERSION} file")
        try:
            return cls._from_dict(d, source)
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            if isinstance(e, ValueError) and str(e).startswith(source):
                raise
            raise ValueError(f"{source}: damaged {FORMAT} file ({type(e).__name__}: {e})") from None

    @classmethod
    def _from_dict(cls, d: dict[str, Any], source: str) -> ConditionSet:
        layout = layout_from_dict(d["layout"], source=source)
        states, steps, stats = {}, {}, {}
        for c, rec in d["outcomes"].items():
            if c not in CUBE_NAMES:
                raise ValueError(f"{source}: unknown outcome {c!r}")
            states[c] = {k: np.asarray(rec["states"][k], np.float64) for k in STATE_FIELDS}
            steps[c] = [int(s) for s in rec.get("steps", [])]
            stats[c] = {k: int(rec[k]) for k in ("tried", "kept") if k in rec}
        return cls(layout, int(d["n"]), int(d["seed"]), states, steps, stats)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict()) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> ConditionSet:
        try:
            data = json.loads(Path(path).read_text())
        except (ValueError, RecursionError) as e:
            raise ValueError(f"{path}: not a readable JSON file ({type(e).__name__})") from None
        return cls.from_dict(data, source=str(path))


def build_conditions(
    layout: str | Layout,
    outcomes: Iterable[str] = CUBE_NAMES,
    n: int = 20,
    seed: int = 0,
    tries: int = 10,
    max_instances: int | None = None,
) -> ConditionSet:
    """Outcome frames of ``layout`` for each of ``outcomes`` (``n`` each), see the module
    docstring. Deterministic in (layout placement name, seed). Raises RuntimeError when some
    outcome cannot be reached ``n`` times within ``max_instances`` instances (default 50 n)."""
    from ldmg.benchmarks.cubetouch.data.expert import BezierExpert, run_demo
    from ldmg.benchmarks.cubetouch.sim.env import CubeTouchEnv

    layout = get_layout(layout)
    wanted = set(outcomes)
    if not wanted or wanted - set(CUBE_NAMES):
        raise ValueError(f"outcomes must be a non-empty subset of {CUBE_NAMES}, got {wanted}")
    outcomes = [c for c in CUBE_NAMES if c in wanted]
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    max_instances = max_instances or 50 * n
    base = [int(seed), zlib.crc32(layout.name.encode())]
    env = CubeTouchEnv("state", layout, max_episode_steps=400)
    expert = BezierExpert()
    frames: dict[str, list[dict[str, np.ndarray]]] = {c: [] for c in outcomes}
    steps: dict[str, list[int]] = {c: [] for c in outcomes}
    tried = dict.fromkeys(outcomes, 0)
    for i in range(max_instances):
        todo = [c for c in outcomes if len(frames[c]) < n]
        if not todo:
            break
        agent, cubes, angles = layout.sample(np.random.default_rng([*base, i]))
        start = {"agent_pos": agent, "agent_vel": np.zeros(2), "cube_pos": cubes}
        start["cube_angle"] = angles
        for c in todo:
            target = CUBE_NAMES.index(c)
            rng = np.random.default_rng([*base, i, target])
            for _ in range(tries):
                demo = run_demo(env, target, rng, expert, start_state=start)
                tried[c] += 1
                if demo.success:
                    s = env.get_full_state()  # the frame of contact with cube c
                    frames[c].append({k: s[k] for k in STATE_FIELDS})
                    steps[c].append(demo.length)
                    break
    env.close()
    short = {c: len(f) for c, f in frames.items() if len(f) < n}
    if short:
        raise RuntimeError(
            f"layout {layout.name!r}: only {short} of {n} demos reached their cube in "
            f"{max_instances} instances"
        )
    states = {c: {k: np.stack([f[k] for f in frames[c]]) for k in STATE_FIELDS} for c in outcomes}
    stats = {c: {"tried": tried[c], "kept": len(frames[c])} for c in outcomes}
    return ConditionSet(layout, n, int(seed), states, steps, stats)


def distance_table(embeddings: dict[str, torch.Tensor]) -> dict[str, dict[str, float]]:
    """Mean squared latent distance between the frames of every pair of outcomes (the
    diagonal: within an outcome, excluding a frame's distance to itself)."""
    out: dict[str, dict[str, float]] = {}
    for a, za in embeddings.items():
        out[a] = {}
        for b, zb in embeddings.items():
            d = torch.cdist(za.double(), zb.double()).pow(2)
            if a == b:
                m = len(za)
                val = float(d.sum() / max(1, m * (m - 1)))
            else:
                val = float(d.mean())
            out[a][b] = val
    return out
