"""Every rule with exact geometry: the oracle scorer on the test and the designed layouts.

    ldmg study oracle-table [--out results/oracle_table]
        [--layouts cube_blockade,diagonal,obstacle_on_line,two_in_a_row,wall_of_three]
        [--methods none,positive,additive,perp_neg,ldmg,ldmg_inflow] [--runs 200]
        [--seed 0] [--threads 1] [--shard I/N] [--assemble-only]
        [--executor local|ray --workers N]

One cell per (layout, method): ``run_cell`` with the oracle scorer (``ldmg cubes eval --scorer
oracle``'s defaults: path, 10 px, x0_hat with eps detached, straight-through clip), no
perturbation, and the geometry diagnostics of every denoiser call along the rollouts,
summarised per cell (:mod:`ldmg.benchmarks.cubetouch.evaluation.diagnostics`): the median cos(f,
n_nearest),
the share of calls where f points toward the nearest obstacle, and the share where
cos(f, f-) < -0.5. The unguided cells call no scorer and record no geometry. Writes
OUT/cells/KEY.json per finished cell (resumable; ``--shard I/N`` splits the cells), then
OUT/results.json and OUT/table.md from whatever is finished. ``dng`` is refused (it reads
the scorer's posterior, which the oracle has not).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import tyro

from ldmg.benchmarks.cubetouch.evaluation.diagnostics import format_geometry
from ldmg.benchmarks.cubetouch.evaluation.evaluate import OracleOptions
from ldmg.benchmarks.cubetouch.evaluation.rollout import EvalSettings
from ldmg.benchmarks.cubetouch.sim.layouts import get_layout
from ldmg.harness.cells import Cell, parse_shard, run_cells
from ldmg.harness.cli import parse_with_config, to_jsonable
from ldmg.harness.executors import ExecutorOptions
from ldmg.harness.results import environment_info, method_label, write_results
from ldmg.harness.stats import pct
from ldmg.studies.sensitivity.cells import (
    cell_line,
    executor_for,
    parse_oracle_methods,
    run_study_cell,
    same_spec,
    scorer_spec,
)

PROG = "ldmg study oracle-table"
DEFAULT_LAYOUTS = "cube_blockade,diagonal,obstacle_on_line,two_in_a_row,wall_of_three"
OUTCOMES = ("blue", "red", "green", "yellow", "none")


@dataclass(frozen=True)
class OracleTableCommand:
    """Arrival rates and guidance geometry of every rule with the oracle scorer. Writes
    OUT/cells/, OUT/results.json and OUT/table.md. --config FILE.json supplies any option;
    flags given as well override it."""

    OUTPUTS: ClassVar[dict[str, str]] = {"out": "dir"}  # checked before any work
    out: Path = Path("results/oracle_table")
    """output directory"""
    layouts: str = DEFAULT_LAYOUTS
    """comma-separated built-in layouts or layout JSON files"""
    methods: str = "none,positive,additive,perp_neg,ldmg,ldmg_inflow"
    """comma-separated methods (dng refused: the oracle gives no posterior)"""
    runs: int = 200
    """episodes per cell"""
    seed: int = 0
    settings: EvalSettings = field(default_factory=EvalSettings)
    oracle: OracleOptions = field(default_factory=OracleOptions)
    oracle_variant: Literal["path", "endpoint"] = "path"
    """the oracle's distances from the simulated path or from its endpoint"""
    policy: Path | None = None
    """policy checkpoint directory (default: the bundled one)"""
    threads: int = 0
    """torch threads (0: torch's default; per Ray task: at least 1)"""
    shard: Annotated[str, tyro.conf.arg(metavar="I/N")] = "0/1"
    """run every N-th cell from the I-th"""
    assemble_only: bool = False
    """run nothing; assemble the finished cells"""
    progress: bool = True
    """print a line per finished cell"""
    execution: ExecutorOptions = field(default_factory=ExecutorOptions)
    """where the cells run (--executor local|ray, --workers N, --address HOST:PORT)"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        if not isinstance(self.methods, str):
            return  # tyro's placeholder while it builds the parser
        self.method_list  # noqa: B018  (the property validates the field)
        if not self.layout_list:
            raise ValueError("layouts must name at least one layout")
        if isinstance(self.runs, int) and self.runs < 1:
            raise ValueError(f"runs must be >= 1, got {self.runs}")
        if isinstance(self.threads, int) and self.threads < 0:
            raise ValueError(f"threads must be >= 0, got {self.threads}")
        if isinstance(self.shard, str):
            parse_shard(self.shard)

    @property
    def method_list(self) -> tuple[str, ...]:
        return parse_oracle_methods(self.methods)

    @property
    def layout_list(self) -> list[str]:
        return [s.strip() for s in self.layouts.split(",") if s.strip()]


def parse(argv: list[str], prog: str = PROG) -> OracleTableCommand:
    """The command's options from ``argv`` (and ``--config``)."""
    return parse_with_config(OracleTableCommand, argv, prog)


def table_cells(cmd: OracleTableCommand) -> list[Cell]:
    """One cell per (layout, method), layouts outer, in the command's order."""
    oracle = cmd.oracle.config(cmd.oracle_variant, cmd.settings.n_action_steps)
    settings = cmd.settings.to_dict()
    cells = []
    for lay in cmd.layout_list:
        name = get_layout(lay).name
        for m in cmd.method_list:
            spec = {
                "layout": lay,
                "method": m,
                "runs": cmd.runs,
                "seed": cmd.seed,
                "settings": settings,
                "scorer": scorer_spec("oracle", oracle),
                "policy": None if cmd.policy is None else str(cmd.policy.resolve()),
                "classifier": None,
                "diagnostics": True,
            }
            cells.append(Cell(f"{name}__{m}", spec))
    return cells


def format_oracle_table(cells: list[dict], methods: tuple[str, ...]) -> str:
    """Markdown, one block per layout: each outcome's % of all runs (the target's with its
    Wilson 95% interval, in bold) and the geometry column of :func:`format_geometry`."""
    layouts: list[str] = []
    for c in cells:
        if c["layout"] not in layouts:
            layouts.append(c["layout"])
    blocks = []
    for lay in layouts:
        mine = {c["method"]: c for c in cells if c["layout"] == lay}
        first = next(iter(mine.values()))
        target, avoid = first["target"], first.get("avoid", [])
        heads = []
        for o in OUTCOMES:
            tag = " (target)" if o == target else " (avoid)" if o in avoid else ""
            heads.append(f"{o.capitalize()}%{tag}")
        lines = [
            f"**{lay}** ({first['runs']} runs per cell)",
            "",
            "| method | " + " | ".join(heads) + " | cos(f, n_near) / toward / opposed |",
            "|---" * (len(OUTCOMES) + 2) + "|",
        ]
        for m in methods:
            c = mine.get(m)
            if c is None:
                continue
            row = []
            for o in OUTCOMES:
                if o == target:
                    lo, hi = c["ci95"][o]
                    row.append(f"**{pct(c['rates'][o])}** [{100 * lo:.0f}, {100 * hi:.0f}]")
                else:
                    row.append(pct(c["rates"][o]))
            row.append(format_geometry(c.get("diagnostics")))
            lines.append(f"| {method_label(m)} | " + " | ".join(row) + " |")
        blocks.append("\n".join(lines))
    note = (
        "Oracle scorer (exact CubeTouch geometry). Outcomes are % of all runs; the target "
        "with its Wilson 95% interval. Geometry, over every denoiser call along the rollouts: "
        "the median cos(f, n_j) for the nearest obstacle j (n_j points away from it), the "
        "share of calls with that cosine < 0 (f toward the obstacle), and the share with "
        "cos(f, f-) < -0.5 (attraction and repulsion opposed)."
    )
    return note + "\n\n" + "\n\n".join(blocks)


def run(cmd: OracleTableCommand) -> int:
    cells = table_cells(cmd)
    t0 = time.time()

    def show(cell: Cell, d: dict) -> None:
        if cmd.progress:
            print(cell_line(d), flush=True)

    with executor_for(cmd.execution, cmd.threads) as ex:
        done, complete = run_cells(
            cells,
            run_study_cell,
            cmd.out,
            shard=parse_shard(cmd.shard),
            same=same_spec,
            executor=ex,
            assemble_only=cmd.assemble_only,
            on_done=show,
        )
    config = {
        "command": PROG,
        "cli": to_jsonable(cmd, skip=("config",)),
        "cells_total": len(cells),
        "cells_done": len(done),
        "environment": environment_info(),
        "seconds_this_call": round(time.time() - t0, 1),
    }
    cmd.out.mkdir(parents=True, exist_ok=True)
    write_results(cmd.out / "results.json", config, done)
    if done:
        (cmd.out / "table.md").write_text(format_oracle_table(done, cmd.method_list) + "\n")
    state = "all" if complete else "not all"
    print(f"{len(done)} of {len(cells)} cells finished ({state}); wrote {cmd.out}", flush=True)
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg study oracle-table``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user
    error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
