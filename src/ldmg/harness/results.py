"""Cell results, results.json and the markdown tables (benchmark-agnostic).

A cell is one (scene or layout, method, settings, seed) with ``runs`` episodes. Its dict
(``CellResult.to_dict``, the results.json schema) keeps per-outcome ``counts``, ``rates``
over all runs (the paper's Table I) with Wilson 95% intervals ``ci95``, and the same over the
runs that reached some outcome (``rates_touching``, ``ci95_touching``: DynaGuide's analysis).
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

import ldmg
from ldmg.harness.stats import pct, wilson_interval

# Display names of the methods (the registry's rules plus "none").
METHOD_LABELS = {
    "none": "No guidance",
    "positive": "Positive only",
    "additive": "Additive",
    "perp_neg": "Perp-Neg",
    "ldmg": "LDMG",
    "ldmg_inflow": "LDMG (inflow only)",
    "dng": "DNG",
    "itps": "ITPS",
    "best_of_n": "Best-of-N",
}


def method_label(method: str) -> str:
    """The display name of a method (its own name when it has none)."""
    return METHOD_LABELS.get(method, method)


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else ``platform.processor()``."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def environment_info() -> dict[str, Any]:
    """Versions, machine, CPU (model and the vector ISA torch's kernels use: float results,
    and so chaotic rollouts, can differ between ISAs) and thread count, recorded in every
    results.json and every cell file."""
    return {
        "ldmg": ldmg.__version__,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpu": cpu_model(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch_threads": torch.get_num_threads(),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def write_results(path: Path, config: dict[str, Any], cells: Sequence[dict[str, Any]]) -> None:
    """Write ``{"config": ..., "cells": [...]}`` atomically (a temporary file, then a rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"config": config, "cells": list(cells)}, indent=2) + "\n")
    tmp.replace(path)


def outcome_stats(counts: dict[str, int], runs: int) -> dict[str, Any]:
    """Rates and Wilson 95% intervals over all runs and over the runs with an outcome
    (every key but ``"none"``; an empty denominator gives rates 0 and intervals [0, 1])."""
    touching = runs - counts.get("none", 0)
    hit = {k: v for k, v in counts.items() if k != "none"}
    return {
        "rates": {k: v / runs for k, v in counts.items()},
        "ci95": {k: list(wilson_interval(v, runs)) for k, v in counts.items()},
        "touching": touching,
        "rates_touching": {k: (v / touching if touching else 0.0) for k, v in hit.items()},
        "ci95_touching": {
            k: (list(wilson_interval(v, touching)) if touching else [0.0, 1.0])
            for k, v in hit.items()
        },
    }


@dataclass
class CellResult:
    """Outcome of one cell. ``outcomes[i]`` indexes ``outcome_names`` or is -1 (none).

    outcomes, steps: (runs,) int64; out_of_bounds: (runs,) bool; trajectories: one (L_i, P)
    trace per episode when recorded; diagnostics: flattened per-denoiser-call columns.
    """

    layout: str
    method: str
    runs: int
    seed: int
    outcomes: np.ndarray
    steps: np.ndarray
    out_of_bounds: np.ndarray
    wall_s: float
    outcome_names: tuple[str, ...]
    target: str = ""
    avoid: tuple[str, ...] = ()
    trajectories: list[np.ndarray] | None = None
    diagnostics: dict[str, np.ndarray] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_episodes(
        cls,
        ep: Any,
        *,
        layout: str,
        method: str,
        seed: int,
        outcome_names: tuple[str, ...],
        target: str = "",
        avoid: Sequence[str] = (),
        keep: bool = True,
        extra: dict[str, Any] | None = None,
    ) -> CellResult:
        """The cell of what :func:`ldmg.harness.runner.run_episodes` measured (``ep``).

        keep: also keep its trajectories and diagnostics. extra: default ``plans`` and
        ``denoiser_calls_per_plan``."""
        if extra is None:
            extra = {"plans": ep.plans, "denoiser_calls_per_plan": ep.denoiser_calls / ep.plans}
        return cls(
            layout=layout,
            method=method,
            runs=len(ep.outcomes),
            seed=seed,
            outcomes=ep.outcomes,
            steps=ep.steps,
            out_of_bounds=ep.out_of_bounds,
            wall_s=ep.wall_s,
            outcome_names=tuple(outcome_names),
            target=target,
            avoid=tuple(avoid),
            trajectories=ep.trajectories if keep else None,
            diagnostics=ep.diagnostics if keep else None,
            extra=extra,
        )

    @property
    def counts(self) -> dict[str, int]:
        c = {name: int((self.outcomes == i).sum()) for i, name in enumerate(self.outcome_names)}
        c["none"] = int((self.outcomes < 0).sum())
        return c

    def to_dict(self) -> dict[str, Any]:
        counts = self.counts
        stats = outcome_stats(counts, self.runs)
        return {
            "layout": self.layout,
            "method": self.method,
            "runs": self.runs,
            "seed": self.seed,
            "target": self.target,
            "avoid": list(self.avoid),
            "counts": counts,
            "rates": stats["rates"],
            "ci95": stats["ci95"],
            "rates_touching": stats["rates_touching"],
            "ci95_touching": stats["ci95_touching"],
            "out_of_bounds": int(self.out_of_bounds.sum()),
            "mean_steps": float(self.steps.mean()),
            "wall_s": round(self.wall_s, 3),
            **self.extra,
        }


def find_cell(cells: Sequence[dict], layout: str, method: str) -> dict | None:
    """The first cell of ``layout`` and ``method`` (None if absent)."""
    for c in cells:
        if c["layout"] == layout and c["method"] == method:
            return c
    return None


def _outcome_keys(cells: Sequence[dict], touching: bool) -> list[str]:
    keys = list(cells[0]["counts"])
    return [k for k in keys if k != "none"] if touching else keys


def _header(cells: Sequence[dict], keys: Sequence[str]) -> list[str]:
    c0 = cells[0]
    cols = []
    for name in keys:
        arrow = ""
        if name == c0.get("target"):
            arrow = " ↑"
        elif name in c0.get("avoid", ()):
            arrow = " ↓"
        cols.append(f"{name.capitalize()}%{arrow}")
    return cols


def format_table(
    cells: Sequence[dict[str, Any]],
    layouts: Sequence[str],
    methods: Sequence[str],
    with_ci: bool = False,
    touching: bool = False,
) -> str:
    """Per-outcome rates, one row per method, "A / B" across layouts, in percent.

    ``with_ci``: each entry is "rate [lo, hi]" (Wilson 95%). ``touching``: shares among
    the runs that reached an outcome (no None column) instead of shares of all runs.
    """
    keys = _outcome_keys(cells, touching)
    rate_key, ci_key = ("rates_touching", "ci95_touching") if touching else ("rates", "ci95")
    cols = _header(cells, keys)
    lines = ["| Method | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for m in methods:
        entries = []
        for name in keys:
            parts = []
            for lay in layouts:
                c = find_cell(cells, lay, m)
                if c is None or rate_key not in c:
                    parts.append("–")
                    continue
                r = pct(c[rate_key][name])
                if with_ci:
                    lo, hi = (100 * v for v in c[ci_key][name])
                    parts.append(f"{r} [{lo:.0f}, {hi:.0f}]")
                else:
                    parts.append(r)
            entries.append(" / ".join(parts))
        lines.append(f"| {method_label(m)} | " + " | ".join(entries) + " |")
    return "\n".join(lines)


def table_caption(layouts: Sequence[str], cells: Sequence[dict], touching: bool = False) -> str:
    """The caption of :func:`format_table`'s table."""
    runs = sorted({c["runs"] for c in cells})
    what = "share of the runs that reached an outcome" if touching else "arrival rate"
    return (
        f"Per-outcome {what} (%) reported as "
        + " / ".join(layouts)
        + f" ({', '.join(map(str, runs))} runs per cell)."
    )
