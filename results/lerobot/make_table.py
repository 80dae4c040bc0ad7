"""results/lerobot/{table.md, results.json}: the LeRobot DiffusionPolicy's cells beside the
project's shipped policy's, from the runs' own results.json files (nothing re-measured here).

    python results/lerobot/make_table.py --lerobot DIR... [--lerobot200 DIR200...]
        [--shipped50 FILE ...] [--shipped200 results/table1_200/ldmg/results.json]

DIR, DIR200: ``ldmg eval --policy lerobot:... --out DIR`` outputs (50 and 200 runs per cell);
shipped50: results.json files whose cells are the shipped policy's 50-run cells (the first
file that has a (layout, method) cell wins); shipped200: the shipped policy's 200-run cells.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HERE = Path(__file__).resolve().parent
OUTCOMES = ("blue", "red", "green", "yellow", "none")
NAMES = {
    "none": "No guidance",
    "positive": "Positive",
    "additive": "Additive",
    "perp_neg": "Perp-Neg",
    "ldmg": "LDMG",
    "ldmg_inflow": "LDMG-inflow",
}


def cells_of(paths: list[Path]) -> tuple[dict, list[dict]]:
    """(layout, method) -> cell, first file wins; and each file's config summary."""
    out, configs = {}, []
    for p in paths:
        d = json.loads(Path(p).read_text())
        cfg = d["config"]
        configs.append(
            {
                "file": str(p),
                "settings": cfg.get("settings"),
                "runs": cfg.get("runs"),
                "seed": cfg.get("seed"),
                "policy": {
                    k: cfg["checkpoints"]["policy"].get(k)
                    for k in ("kind", "path", "sha256")
                    if k in cfg["checkpoints"]["policy"]
                },
                "classifier_sha256": cfg["checkpoints"]["classifier"].get("sha256"),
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
    lines = [
        "| Method | Policy | Blue% ↑ (95% CI) | Red% ↓ | Green% ↓ | Yellow% ↓ | None% "
        "| mean steps | s/cell |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for m in methods:
        for label, cells in rows:
            c = cells.get((layout, m))
            if c is None:
                lines.append(f"| {NAMES.get(m, m)} | {label} | - | - | - | - | - | - | - |")
                continue
            vals = [pct(c, "blue", True), *(pct(c, k) for k in OUTCOMES[1:])]
            steps = c.get("mean_steps")
            vals.append("-" if steps is None else f"{steps:.0f}")
            lines.append(
                f"| {NAMES.get(m, m)} | {label} | {' | '.join(vals)} | {c['wall_s']:.0f} |"
            )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--lerobot", type=Path, nargs="+", required=True)
    ap.add_argument("--lerobot200", type=Path, nargs="+", default=[])
    ap.add_argument("--shipped50", type=Path, nargs="+", default=[Path("results/results.json")])
    ap.add_argument("--shipped200", type=Path, default=Path("results/table1_200/ldmg/results.json"))
    ap.add_argument("--header", type=Path, help="markdown put before the tables")
    a = ap.parse_args()
    lr50, lr50_cfg = cells_of([d / "results.json" for d in a.lerobot])
    sh50, sh50_cfg = cells_of(a.shipped50)
    sh200, sh200_cfg = cells_of([a.shipped200])
    lr200, lr200_cfg = cells_of([d / "results.json" for d in a.lerobot200])
    layouts = sorted({k[0] for k in lr50}, key=["cube_blockade", "diagonal"].index)
    methods = [m for m in NAMES if any((lay, m) in lr50 for lay in layouts)]
    text = [a.header.read_text().rstrip() + "\n"] if a.header else []
    for runs, rows in (
        (50, [("shipped", sh50), ("LeRobot", lr50)]),
        (200, [("shipped", sh200), ("LeRobot", lr200)]),
    ):
        if runs == 200 and not lr200:
            continue
        for lay in layouts:
            text.append(f"### {lay}, {runs} runs per cell, seed 0\n")
            text.append(table(lay, methods, rows) + "\n")
    (HERE / "table.md").write_text("\n".join(text))
    keep = lambda cells: [c for c in cells.values() if c["layout"] in layouts]  # noqa: E731
    strip = lambda c: {k: v for k, v in c.items() if k not in ("trajectories", "diagnostics")}  # noqa: E731
    out = {
        "lerobot_50": {"configs": lr50_cfg, "cells": [strip(c) for c in keep(lr50)]},
        "shipped_50": {"configs": sh50_cfg, "cells": [strip(c) for c in keep(sh50)]},
        "shipped_200": {"configs": sh200_cfg, "cells": [strip(c) for c in keep(sh200)]},
    }
    if lr200:
        out["lerobot_200"] = {"configs": lr200_cfg, "cells": [strip(c) for c in keep(lr200)]}
    (HERE / "results.json").write_text(json.dumps(out, indent=1) + "\n")
    print("\n".join(text))


if __name__ == "__main__":
    main()
