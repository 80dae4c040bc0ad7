"""How much geometry error each rule tolerates: the oracle scorer with perturbed geometry.

    ldmg study sensitivity [--layouts cube_blockade,diagonal]
        [--methods none,positive,additive,perp_neg,ldmg,ldmg_inflow]
        [--angles 0,5,10,20,40,60,90] [--noise 0,0.1,0.25,0.5,1,2] [--grid axes|full]
        [--runs 200] [--seed 0] [--out results/sensitivity] [--angles-json FILE]
        [--threads 1] [--shard I/N] [--assemble-only] [--executor local|ray --workers N]

Every cell is one ``run_cell`` of a rule on a layout with the oracle scorer (``ldmg cubes eval
--scorer oracle``'s defaults: path, 10 px, x0_hat, straight-through) wrapped in
:class:`ldmg.perturb.PerturbedScorer`: every obstacle normal n_j rotated by exactly theta
toward a random orthogonal direction (|grad d_j| kept, so Additive and Perp-Neg, which use
grad d_j = |grad d_j| n_j, see the same rotation) and every d_j multiplied by
exp(N(0, sigma^2)); d+ and f stay exact. ``--grid axes`` (default) runs theta at sigma = 0
and sigma at theta = 0 (the two figures; (0, 0) is shared); ``full`` every pair. ``none``
and ``positive`` read no obstacle geometry, so their outcome is the same at every
perturbation: each runs once per layout, at (0, 0), and is drawn as a level line. ``dng``
is refused: it reads the scorer's posterior p(obstacle | x_k), which the oracle has not.

Writes OUT/cells/KEY.json per finished cell (resumable; ``--shard I/N`` splits the cells),
then, from whatever is finished, OUT/results.json, OUT/table.md, OUT/sensitivity_angle.png
and OUT/sensitivity_noise.png. ``--angles-json`` (the output of
``ldmg study angles``) marks each learned scorer's median angle on the
angle figure.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import tyro

from ldmg.benchmarks.cubetouch.evaluation.evaluate import OracleOptions
from ldmg.benchmarks.cubetouch.evaluation.rollout import EvalSettings
from ldmg.benchmarks.cubetouch.figures.common import save_figure
from ldmg.benchmarks.cubetouch.sim.layouts import get_layout
from ldmg.harness.cells import Cell, parse_shard, run_cells
from ldmg.harness.cli import CliError, parse_with_config, to_jsonable
from ldmg.harness.executors import ExecutorOptions
from ldmg.harness.results import environment_info, method_label, write_results
from ldmg.harness.stats import pct
from ldmg.studies.sensitivity.cells import (
    NO_GEOMETRY,
    arrival,
    cell_line,
    executor_for,
    number_slug,
    parse_numbers,
    parse_oracle_methods,
    perturb_seed,
    run_study_cell,
    same_spec,
    scorer_spec,
)
from ldmg.studies.sensitivity.figures import perturbation_of, plot_sensitivity

PROG = "ldmg study sensitivity"


@dataclass(frozen=True)
class SweepCommand:
    """Arrival rate of every rule with the oracle scorer's n_j rotated by theta and its d_j
    scaled by log-normal noise. Writes OUT/cells/, OUT/results.json, OUT/table.md and the
    two figures. --config FILE.json supplies any option; flags given as well override it."""

    OUTPUTS: ClassVar[dict[str, str]] = {"out": "dir"}  # checked before any work
    out: Path = Path("results/sensitivity")
    """output directory"""
    layouts: str = "cube_blockade,diagonal"
    """comma-separated built-in layouts or layout JSON files"""
    methods: str = "none,positive,additive,perp_neg,ldmg,ldmg_inflow"
    """comma-separated methods (dng refused: the oracle gives no posterior)"""
    angles: str = "0,5,10,20,40,60,90"
    """rotations theta of every n_j, degrees in [0, 180]"""
    noise: str = "0,0.1,0.25,0.5,1,2"
    """sigmas of the log-normal factor exp(N(0, sigma^2)) on every d_j, in [0, 10]"""
    grid: Literal["axes", "full"] = "axes"
    """axes: theta at sigma = 0 and sigma at theta = 0; full: every (theta, sigma) pair"""
    runs: int = 200
    """episodes per cell"""
    seed: int = 0
    settings: EvalSettings = field(default_factory=EvalSettings)
    oracle: OracleOptions = field(default_factory=OracleOptions)
    oracle_variant: Literal["path", "endpoint"] = "path"
    """the oracle's distances from the simulated path or from its endpoint"""
    angles_json: Path | None = None
    """angles.json of ldmg study angles: marks each learned scorer's
    median angle on the angle figure"""
    marker: Literal["all", "nearest"] = "all"
    """which median of angles.json to mark: over every obstacle or the nearest one"""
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
        self.method_list  # noqa: B018  (each property validates its field)
        self.angle_list  # noqa: B018
        self.noise_list  # noqa: B018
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
    def angle_list(self) -> tuple[float, ...]:
        return parse_numbers(self.angles, "angles", 0.0, 180.0)

    @property
    def noise_list(self) -> tuple[float, ...]:
        return parse_numbers(self.noise, "noise", 0.0, 10.0)

    @property
    def layout_list(self) -> list[str]:
        return [s.strip() for s in self.layouts.split(",") if s.strip()]


def parse(argv: list[str], prog: str = PROG) -> SweepCommand:
    """The command's options from ``argv`` (and ``--config``)."""
    return parse_with_config(SweepCommand, argv, prog)


def grid_points(
    angles: tuple[float, ...], noise: tuple[float, ...], grid: str = "axes"
) -> list[tuple[float, float]]:
    """The (angle_deg, dist_log_sigma) points of the sweep, (0, 0) first."""
    if grid == "full":
        pts = [(a, s) for a in angles for s in noise]
    elif grid == "axes":
        pts = [(a, 0.0) for a in angles] + [(0.0, s) for s in noise]
    else:
        raise ValueError(f"grid must be axes or full, got {grid!r}")
    out = [(0.0, 0.0)]
    for p in pts:
        if p not in out:
            out.append(p)
    return out


def sweep_cells(cmd: SweepCommand) -> list[Cell]:
    """Every cell of the sweep, in run order (see the module docstring)."""
    oracle = cmd.oracle.config(cmd.oracle_variant, cmd.settings.n_action_steps)
    settings = cmd.settings.to_dict()
    points = grid_points(cmd.angle_list, cmd.noise_list, cmd.grid)
    cells = []
    for lay in cmd.layout_list:
        name = get_layout(lay).name
        for m in cmd.method_list:
            for a, s in points[:1] if m in NO_GEOMETRY else points:
                spec = {
                    "layout": lay,
                    "method": m,
                    "runs": cmd.runs,
                    "seed": cmd.seed,
                    "settings": settings,
                    "scorer": scorer_spec("oracle", oracle),
                    "perturb": {
                        "angle_deg": a,
                        "dist_log_sigma": s,
                        "seed": perturb_seed(cmd.seed, a, s),
                    },
                    "policy": None if cmd.policy is None else str(cmd.policy.resolve()),
                    "classifier": None,
                }
                key = f"{name}__{m}__a{number_slug(a)}__n{number_slug(s)}"
                cells.append(Cell(key, spec))
    return cells


def format_sweep_table(cells: list[dict], layouts: list[str], methods: tuple[str, ...]) -> str:
    """Markdown: per layout, arrival % [Wilson 95%] per method (rows) and point (columns)."""
    points = sorted({perturbation_of(c) for c in cells}, key=lambda p: (p[1], p[0]))
    blocks = []
    for lay in layouts:
        mine = {(c["method"], perturbation_of(c)): c for c in cells if c["layout"] == lay}
        if not mine:
            continue
        cols = [f"theta {a:g}, sigma {s:g}" for a, s in points]
        lines = [
            f"**{lay}**: arrival at the target, % [Wilson 95%]",
            "",
            "| method | " + " | ".join(cols) + " |",
            "|---" * (len(cols) + 1) + "|",
        ]
        for m in methods:
            row = []
            for p in points:
                c = mine.get((m, p)) or (mine.get((m, (0.0, 0.0))) if m in NO_GEOMETRY else None)
                if c is None:
                    row.append("–")
                    continue
                r, lo, hi = arrival(c)
                row.append(f"{pct(r)} [{100 * lo:.0f}, {100 * hi:.0f}]")
            lines.append(f"| {method_label(m)} | " + " | ".join(row) + " |")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def read_markers(path: Path, which: str = "all") -> dict[str, float]:
    """model -> median angle (degrees) from an angles.json (``which``: all or nearest)."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise CliError(f"--angles-json: no such file {path}") from None
    except json.JSONDecodeError as err:
        raise CliError(f"--angles-json {path}: not JSON ({err})") from None
    models = data.get("models") if isinstance(data, dict) else None
    if not isinstance(models, dict):
        raise CliError(f"--angles-json {path}: no 'models' entry (not an angles.json)")
    out = {}
    for m, d in models.items():
        v = d.get(f"median_{which}")
        if v is not None:
            out[m] = float(v)
    return out


def run(cmd: SweepCommand) -> int:
    cells = sweep_cells(cmd)
    markers = read_markers(cmd.angles_json, cmd.marker) if cmd.angles_json else None
    t0 = time.time()

    def show(cell: Cell, d: dict) -> None:
        if cmd.progress:
            a, s = perturbation_of(d)
            print(f"{cell_line(d)}  theta {a:g} sigma {s:g}", flush=True)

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
    names = [get_layout(lay).name for lay in cmd.layout_list]
    config = {
        "command": PROG,
        "cli": to_jsonable(cmd, skip=("config",)),
        "points": grid_points(cmd.angle_list, cmd.noise_list, cmd.grid),
        "cells_total": len(cells),
        "cells_done": len(done),
        "environment": environment_info(),
        "seconds_this_call": round(time.time() - t0, 1),
    }
    if markers:
        config["markers"] = {"file": str(cmd.angles_json), "which": cmd.marker, **markers}
    cmd.out.mkdir(parents=True, exist_ok=True)
    write_results(cmd.out / "results.json", config, done)
    if done:
        table = format_sweep_table(done, names, cmd.method_list)
        (cmd.out / "table.md").write_text(table + "\n")
        for axis in ("angle", "noise"):
            fig = plot_sensitivity(
                done,
                axis,
                names,
                cmd.method_list,
                NO_GEOMETRY,
                markers if axis == "angle" else None,
            )
            save_figure(fig, cmd.out / f"sensitivity_{axis}.png")
    state = "all" if complete else "not all"
    print(f"{len(done)} of {len(cells)} cells finished ({state}); wrote {cmd.out}", flush=True)
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg study sensitivity``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user
    error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
