"""``ldmg study lerobot-table``: a LeRobot DiffusionPolicy's cells beside the project's
shipped policy's, from the runs' own results.json files (nothing is re-measured).

    ldmg study lerobot-table --lerobot runs/lerobot_eval50 \
        --lerobot200 runs/lerobot_eval200_cube_blockade runs/lerobot_eval200_diagonal \
        --shipped50 runs/shipped_eval50/results.json \
        --shipped200 results/table1_200/ldmg/results.json \
        --header results/lerobot/header.md --out results/lerobot

``--lerobot`` / ``--lerobot200``: ``ldmg cubes eval --policy lerobot:... --out DIR`` outputs
(50 and 200 runs per cell); ``--shipped50`` results.json files whose cells are the shipped
policy's 50-run cells (the first file with a (layout, method) cell wins); ``--shipped200``
the shipped policy's 200-run cells. Writes OUT/table.md and OUT/results.json. Method names
are :data:`ldmg.harness.results.METHOD_LABELS`'.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ldmg.harness.cli import CliError, parse_typed
from ldmg.harness.results import METHOD_LABELS, method_label

PROG = "ldmg study lerobot-table"
LAYOUT_ORDER = ("cube_blockade", "diagonal")


@dataclass(frozen=True)
class LeRobotTableCommand:
    """Tabulate a LeRobot policy's eval cells beside the shipped policy's."""

    lerobot: tuple[Path, ...]
    """eval output directories of the LeRobot policy (50 runs per cell)"""
    out: Path = Path("results/lerobot")
    """where table.md and results.json go"""
    lerobot200: tuple[Path, ...] = ()
    """eval output directories of the LeRobot policy (200 runs per cell)"""
    shipped50: tuple[Path, ...] = (Path("results/results.json"),)
    shipped200: Path = Path("results/table1_200/ldmg/results.json")
    header: Path | None = None
    """markdown put before the tables"""


def cells_of(paths: list[Path]) -> tuple[dict, list[dict]]:
    """(layout, method) -> cell, the first file wins; and each file's config summary."""
    out: dict[tuple[str, str], dict] = {}
    configs = []
    for p in paths:
        if not Path(p).is_file():
            raise CliError(f"no such results file {p}")
        d = json.loads(Path(p).read_text())
        cfg = d["config"]
        pol = cfg["checkpoints"]["policy"]
        configs.append(
            {
                "file": str(p),
                "settings": cfg.get("settings"),
                "runs": cfg.get("runs"),
                "seed": cfg.get("seed"),
                "policy": {k: pol.get(k) for k in ("kind", "path", "sha256") if k in pol},
                "classifier_sha256": cfg["checkpoints"]["classifier"].get("sha256"),
                "scorer": cfg.get("scorer"),
                "environment": cfg.get("environment"),
            }
        )
        for c in d["cells"]:
            out.setdefault((c["layout"], c["method"]), c)
    return out, configs


def pct(c: dict, k: str, ci: bool = False) -> str:
    v = f"{100 * c['rates'][k]:.0f}"
    if ci:
        lo, hi = c["ci95"][k]
        v += f" [{100 * lo:.0f}, {100 * hi:.0f}]"
    return v


def table(layout: str, methods: list[str], rows: list[tuple[str, dict]]) -> str:
    """One layout's markdown table: per method, one row per policy."""
    first = next((cells[(layout, m)] for _, cells in rows for m in methods if (layout, m) in cells))
    outcomes = list(first["counts"])
    target, avoid = first.get("target"), first.get("avoid", ())
    marks = {o: " ↑ (95% CI)" if o == target else " ↓" if o in avoid else "" for o in outcomes}
    head = [f"{o.capitalize()}%{marks[o]}" for o in outcomes]
    lines = [
        "| Method | Policy | " + " | ".join(head) + " | mean steps | s/cell |",
        "|---" * (len(head) + 4) + "|",
    ]
    for m in methods:
        for label, cells in rows:
            c = cells.get((layout, m))
            if c is None:
                lines.append(f"| {method_label(m)} | {label} |" + " - |" * (len(head) + 2))
                continue
            vals = [pct(c, o, ci=o == target) for o in outcomes]
            steps = c.get("mean_steps")
            vals.append("-" if steps is None else f"{steps:.0f}")
            lines.append(
                f"| {method_label(m)} | {label} | {' | '.join(vals)} | {c['wall_s']:.0f} |"
            )
    return "\n".join(lines)


def make(cmd: LeRobotTableCommand) -> tuple[str, dict[str, Any]]:
    """(table.md text, results.json data)."""
    lr50, lr50_cfg = cells_of([d / "results.json" for d in cmd.lerobot])
    sh50, sh50_cfg = cells_of(list(cmd.shipped50))
    sh200, sh200_cfg = cells_of([cmd.shipped200]) if cmd.shipped200.is_file() else ({}, [])
    lr200, lr200_cfg = cells_of([d / "results.json" for d in cmd.lerobot200])
    found = {k[0] for k in lr50}
    layouts = [x for x in LAYOUT_ORDER if x in found] + sorted(found - set(LAYOUT_ORDER))
    methods = [m for m in METHOD_LABELS if any((lay, m) in lr50 for lay in layouts)]
    text = [cmd.header.read_text().rstrip() + "\n"] if cmd.header else []
    for runs, rows in (
        (50, [("shipped", sh50), ("LeRobot", lr50)]),
        (200, [("shipped", sh200), ("LeRobot", lr200)]),
    ):
        if runs == 200 and not lr200:
            continue
        for lay in layouts:
            got = sorted({c["runs"] for _, cells in rows for k, c in cells.items() if k[0] == lay})
            seeds = sorted(
                {c["seed"] for _, cells in rows for k, c in cells.items() if k[0] == lay}
            )
            n = " / ".join(map(str, got or [runs]))
            text.append(f"### {lay}, {n} runs per cell, seed {', '.join(map(str, seeds))}\n")
            text.append(table(lay, methods, rows) + "\n")

    def keep(cells: dict) -> list[dict]:
        drop = ("trajectories", "diagnostics")
        return [
            {k: v for k, v in c.items() if k not in drop}
            for c in cells.values()
            if c["layout"] in layouts
        ]

    data = {
        "lerobot_50": {"configs": lr50_cfg, "cells": keep(lr50)},
        "shipped_50": {"configs": sh50_cfg, "cells": keep(sh50)},
        "shipped_200": {"configs": sh200_cfg, "cells": keep(sh200)},
    }
    if lr200:
        data["lerobot_200"] = {"configs": lr200_cfg, "cells": keep(lr200)}
    return "\n".join(text), data


def parse(argv: list[str], prog: str = PROG) -> LeRobotTableCommand:
    return parse_typed(LeRobotTableCommand, argv, prog)


def run(cmd: LeRobotTableCommand) -> int:
    text, data = make(cmd)
    cmd.out.mkdir(parents=True, exist_ok=True)
    (cmd.out / "table.md").write_text(text)
    (cmd.out / "results.json").write_text(json.dumps(data, indent=1) + "\n")
    print(text)
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg study lerobot-table``: a user error is one line on stderr and status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
