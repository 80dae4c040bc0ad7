"""``ldmg cubes reproduce``: Table I and Fig. 2 of the paper, and (``--ablation``) the readings
the paper leaves open.

Default: Cube Blockade and Diagonal, the paper's four methods, 50 runs per cell, the
shipped checkpoints, the paper's settings as written (s = 1, rho = 0.5, 10 DDIM steps,
M = 4, horizon 400, eq. 1's log-sum-exp). Writes results/results.json,
results/table1.md (next to the paper's numbers) and the figures under results/.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np
import torch
import tyro

from ldmg.benchmarks.cubetouch.evaluation.cell import CubeCell, cell_result
from ldmg.benchmarks.cubetouch.evaluation.models import load_models
from ldmg.benchmarks.cubetouch.evaluation.rollout import (
    CellResult,
    EvalSettings,
    spec_models,
)
from ldmg.benchmarks.cubetouch.sim.layouts import get_layout
from ldmg.guidance import RULES
from ldmg.harness.cells import Cell, load_arrays, parse_shard, run_cells
from ldmg.harness.cli import CliError, parse_with_config, to_jsonable
from ldmg.harness.executors import ExecutorOptions
from ldmg.harness.results import (
    METHOD_LABELS,
    environment_info,
    format_table,
    table_caption,
    write_results,
)
from ldmg.harness.stats import pct
from ldmg.models.io import default_classifier_path, load_classifier

LAYOUTS = ("cube_blockade", "diagonal")
PAPER_METHODS = ("none", "additive", "perp_neg", "ldmg")
# The ablation varies the six built-in rules (the baselines have cells of their own).
ABLATION_METHODS = RULES
# Table I of the paper (50 runs per cell), Blockade / Diagonal, in percent.
PAPER_TABLE1 = {
    "none": {
        "blue": (34, 8),
        "red": (44, 38),
        "green": (22, 10),
        "yellow": (0, 42),
        "none": (0, 2),
    },
    "additive": {
        "blue": (38, 40),
        "red": (2, 58),
        "green": (44, 0),
        "yellow": (16, 2),
        "none": (0, 0),
    },
    "perp_neg": {
        "blue": (54, 96),
        "red": (44, 2),
        "green": (0, 0),
        "yellow": (2, 2),
        "none": (0, 0),
    },
    "ldmg": {"blue": (92, 100), "red": (4, 0), "green": (2, 0), "yellow": (2, 0), "none": (0, 0)},
}


@dataclass(frozen=True)
class ReproduceCommand:
    """Reproduce Table I and Fig. 2 of the paper (OUT/results.json, OUT/table1.md, the
    figures), or with --ablation the one-factor-at-a-time ablation (OUT/ablation/).
    --config FILE.json supplies any option (the shape of results.json's config["cli"]);
    flags given as well override it."""

    runs: int | None = None
    """runs per cell (default 50; 200 with --ablation)"""
    seed: int = 0
    OUTPUTS: ClassVar[dict[str, str]] = {"out": "dir"}  # checked before any work
    out: Path = Path("results")
    """output directory"""
    policy: Path | None = None
    """policy checkpoint directory (default: the bundled one)"""
    classifier: Path | None = None
    """classifier checkpoint directory (default: the bundled one)"""
    ablation: bool = False
    """vary one factor at a time over every method (see the README)"""
    figures: bool = True
    """draw the figures (Table I run)"""
    plain_ddim_row: bool = True
    """Table I run: also run the unguided policy under plain DDIM (M = 1), the row beside
    the control loop's (OUT/unguided_plain_ddim.json)"""
    assemble_only: bool = False
    """with --ablation: only assemble the finished cells into the table"""
    shard: Annotated[str, tyro.conf.arg(metavar="I/N")] = "0/1"
    """with --ablation: run every N-th cell starting at I, as I/N (parallel runs)"""
    threads: int = 0
    """torch threads (0, the default: one; torch's own default, a thread per core, waits for
    its threads at every op and runs many times slower beside busy processes, issue 32; the
    counts do not depend on it)"""
    progress: bool = True
    """show progress bars"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""
    execution: ExecutorOptions = field(default_factory=ExecutorOptions)
    """where the cells run (--executor ray: as Ray tasks; same results for the same seed)"""

    def __post_init__(self) -> None:
        if isinstance(self.runs, int) and self.runs < 1:
            raise ValueError(f"runs must be >= 1, got {self.runs}")
        if isinstance(self.threads, int) and self.threads < 0:
            raise ValueError(f"threads must be >= 0, got {self.threads}")
        if isinstance(self.shard, str):
            parse_shard(self.shard)  # "shard must be I/N with 0 <= I < N, got ..."
        if self.ablation is False and (self.shard != "0/1" or self.assemble_only is True):
            flag = "--assemble-only" if self.assemble_only is True else "--shard"
            raise ValueError(f"{flag}: only with --ablation (the Table I run is not sharded)")


PROG = "ldmg cubes reproduce"


def parse(argv: list[str], prog: str = PROG) -> ReproduceCommand:
    """``ldmg cubes reproduce``'s options from ``argv`` (and ``--config``)."""
    return parse_with_config(ReproduceCommand, argv, prog)


def _paper_table() -> str:
    cols = ["Blue% ↑", "Red% ↓", "Green% ↓", "Yellow% ↓", "None%"]
    lines = ["| Method | " + " | ".join(cols) + " |", "|---" * 6 + "|"]
    for m, row in PAPER_TABLE1.items():
        vals = [f"{a} / {b}" for a, b in row.values()]
        lines.append(f"| {METHOD_LABELS[m]} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def _cell(cells: list[dict], layout: str, method: str) -> dict:
    return next(c for c in cells if c["layout"] == layout and c["method"] == method)


def comparison_text(cells: list[dict], layouts: tuple[str, ...] = LAYOUTS) -> str:
    """A plain statement of what was measured against the paper's claims, from the numbers."""
    out = []
    for li, lay in enumerate(layouts):
        blue = {m: _cell(cells, lay, m) for m in PAPER_METHODS}
        parts = []
        for m in PAPER_METHODS:
            c = blue[m]
            lo, hi = (100 * v for v in c["ci95"]["blue"])
            parts.append(
                f"{METHOD_LABELS[m]} {pct(c['rates']['blue'])}% [{lo:.0f}, {hi:.0f}] "
                f"(paper {PAPER_TABLE1[m]['blue'][li]}%)"
            )
        out.append(f"- **{lay}**, Blue% with Wilson 95% CI: " + "; ".join(parts) + ".")
        ld, ad, pn = (blue[m] for m in ("ldmg", "additive", "perp_neg"))
        gap = 100 * (ld["rates"]["blue"] - ad["rates"]["blue"])
        sep = ld["ci95"]["blue"][0] > ad["ci95"]["blue"][1]
        below = ld["ci95"]["blue"][1] < ad["ci95"]["blue"][0]
        verdict = (
            "above Additive with non-overlapping intervals"
            if sep
            else "below Additive with non-overlapping intervals"
            if below
            else "not separable from Additive at this sample size (intervals overlap)"
        )
        order = sorted(("additive", "perp_neg", "ldmg"), key=lambda m: -blue[m]["rates"]["blue"])
        out.append(
            f"  LDMG − Additive = {gap:+.0f} points: {verdict}. Paper's claim on this layout: "
            f"LDMG {PAPER_TABLE1['ldmg']['blue'][li]}% vs Additive "
            f"{PAPER_TABLE1['additive']['blue'][li]}%. Measured order of Blue%: "
            + " > ".join(METHOD_LABELS[m] for m in order)
            + f" (paper: LDMG > Perp-Neg > Additive); Perp-Neg {pct(pn['rates']['blue'])}%."
        )
    return "\n".join(out)


PLAIN_DDIM_LABEL = "No guidance, plain DDIM (M = 1)"


def _plain_ddim_section(cells: list[dict], ddim_cells: list[dict]) -> list[str]:
    """table1.md's lines comparing the unguided row under the control loop (M same-k
    repeats) with the same policy under plain DDIM; none without plain-DDIM cells."""
    if not ddim_cells:
        return []
    loop = [c for c in cells if c["method"] == "none"]
    relabelled = [{**c, "method": PLAIN_DDIM_LABEL} for c in ddim_cells]
    both = loop + relabelled
    methods = ["none", PLAIN_DDIM_LABEL]
    return [
        "The unguided row both ways: under the control loop above and under plain DDIM "
        "(the same policy, seed and start states; `OUT/unguided_plain_ddim.json`):",
        "",
        format_table(both, LAYOUTS, methods, with_ci=True),
        "",
    ]


def _settings_line(s: EvalSettings) -> str:
    return (
        f"s = {s.scale}, rho = {s.rho}, M = {s.substeps} ({s.repeat}), negatives = "
        f"{s.negatives}, horizon {s.horizon}"
    )


def _checkpoint(path: Path | None) -> str | None:
    """A checkpoint directory as a cell spec names it for the worker that loads it
    (absolute: Ray workers have their own working directory); None: the shipped one. Never
    written to a results file: the cells' identities hold the checkpoints' sha256."""
    return None if path is None else str(Path(path).resolve())


def table_cell(spec: dict[str, Any]) -> CellResult:
    """One Table I cell from a dict spec, with the trajectories and diagnostics the figures
    need. spec: "layout", "method", "runs", "seed", "settings" (EvalSettings' fields),
    "policy" / "classifier" (None: shipped), "progress"."""
    return CubeCell(
        layout=get_layout(spec["layout"]),
        method=spec["method"],
        runs=spec["runs"],
        seed=spec["seed"],
        settings=EvalSettings(**spec["settings"]),
        policy=spec.get("policy"),
        classifier=spec.get("classifier"),
        trajectories=True,
        diagnostics=True,
        progress=spec.get("progress", False),
    ).result()


def _shas(ckpts: dict, classifier: str = "classifier") -> tuple[tuple[str, str], ...]:
    return (("policy", ckpts["policy"]["sha256"]), ("classifier", ckpts[classifier]["sha256"]))


def reproduce_main(args: ReproduceCommand) -> int:
    runs = args.runs or 50
    policy, classifier, ckpts = load_models(args.policy, args.classifier)
    settings = EvalSettings()
    t0 = time.perf_counter()
    local = args.execution.executor == "local"
    plain = dataclasses.replace(settings, substeps=1)

    def cell(key: str, lay: str, m: str, s: EvalSettings, record: bool) -> Cell:
        return Cell(
            key,
            CubeCell(
                layout=get_layout(lay),
                method=m,
                runs=runs,
                seed=args.seed,
                settings=s,
                policy=_checkpoint(args.policy),
                classifier=_checkpoint(args.classifier),
                checkpoints=_shas(ckpts),
                trajectories=record,
                diagnostics=record,
                progress=args.progress and local,
            ),
        )

    todo = [cell(f"{lay}__{m}", lay, m, settings, True) for lay in LAYOUTS for m in PAPER_METHODS]
    ddim_todo = [
        cell(f"{lay}__none__plain_ddim", lay, "none", plain, True)
        for lay in LAYOUTS
        if args.plain_ddim_row
    ]
    todo_all = todo + ddim_todo

    def show(c: Cell, d: dict) -> None:
        print(
            f"{d['layout']:>14s} {d['method']:>9s}: Blue {100 * d['rates']['blue']:.0f}% "
            f"({d['wall_s']:.1f} s)",
            flush=True,
        )

    def here(spec: CubeCell) -> dict:
        return spec.run(models=(policy, classifier))

    # Each finished cell is kept in OUT/cells/ (with its traces), so an interrupted run
    # resumes; a cell file with another identity (checkpoints, settings, runs) is rerun.
    with args.execution.open(max(1, args.threads)) as ex:
        dicts, _ = run_cells(todo_all, here if local else None, args.out, executor=ex, on_done=show)
    done = {
        c.key: cell_result(d, load_arrays(args.out, c.key))
        for c, d in zip(todo_all, dicts, strict=True)
    }
    results = [done[c.key] for c in todo]
    cells = [d for c, d in zip(todo_all, dicts, strict=True) if c in todo]
    eval_s = time.perf_counter() - t0
    config = {
        "command": "ldmg cubes reproduce",
        "layouts": list(LAYOUTS),
        "methods": list(PAPER_METHODS),
        "runs": runs,
        "seed": args.seed,
        "settings": settings.to_dict(),
        "schedule": policy.config.schedule.to_dict(),
        "n_action_steps": policy.config.n_action_steps,
        "checkpoints": ckpts,
        "environment": environment_info(),
        "eval_wall_s": round(eval_s, 1),
        "cli": to_jsonable(args, skip=("config",)),  # ldmg cubes reproduce --config reads this back
    }
    out: Path = args.out
    write_results(out / "results.json", config, cells)
    ddim_cells = [d for c, d in zip(todo_all, dicts, strict=True) if c in ddim_todo]
    if ddim_cells:
        write_results(
            out / "unguided_plain_ddim.json",
            {**config, "methods": ["none"], "settings": plain.to_dict()},
            ddim_cells,
        )
    diag = {
        f"{r.layout}/{r.method}/{k}": v
        for r in results
        if r.diagnostics
        for k, v in r.diagnostics.items()
    }
    if diag:
        np.savez_compressed(out / "diagnostics.npz", **diag)
    fig_paths: list[Path] = []
    fig_s = 0.0
    if args.figures:
        from ldmg.benchmarks.cubetouch.figures import make_figures

        t1 = time.perf_counter()
        fig_paths = make_figures(
            policy,
            classifier,
            out,
            layouts=LAYOUTS,
            seed=args.seed,
            settings=settings,
            cells=results,
        )
        fig_s = time.perf_counter() - t1
    text = [
        "# Table I, reproduced",
        "",
        f"Measured by `ldmg cubes reproduce` ({_settings_line(settings)}; {runs} runs per cell, "
        f"seed {args.seed}; evaluation {eval_s:.0f} s, figures {fig_s:.0f} s, on "
        f"{torch.get_num_threads()} CPU thread(s)).",
        "",
        table_caption(list(LAYOUTS), cells),
        "",
        format_table(cells, LAYOUTS, PAPER_METHODS),
        "",
        "With Wilson 95% intervals:",
        "",
        format_table(cells, LAYOUTS, PAPER_METHODS, with_ci=True),
        "",
        table_caption(list(LAYOUTS), cells, touching=True) + " (DynaGuide's analysis)",
        "",
        format_table(cells, LAYOUTS, PAPER_METHODS, with_ci=True, touching=True),
        "",
        *_plain_ddim_section(cells, ddim_cells),
        "## The paper's Table I (50 runs per cell)",
        "",
        _paper_table(),
        "",
        "## Comparison",
        "",
        comparison_text(cells),
        "",
    ]
    if fig_paths:
        text += ["## Figures", ""] + [f"- `{p.as_posix()}`" for p in fig_paths] + [""]
    (out / "table1.md").write_text("\n".join(text))
    print("\n".join(text))
    return 0


def ablation_configs(runs: int) -> list[tuple[str, EvalSettings, str]]:
    """(name, settings, classifier variant): the defaults, then one factor at a time."""
    base = EvalSettings()
    renoise = dataclasses.replace(base, repeat="renoise")
    return [
        ("default", base, "ce"),
        ("negatives=mean", dataclasses.replace(base, negatives="mean"), "ce"),
        ("repeat=renoise", renoise, "ce"),
        ("s=0.5", dataclasses.replace(base, scale=0.5), "ce"),
        ("s=2", dataclasses.replace(base, scale=2.0), "ce"),
        ("classifier=softmax_ce", base, "softmax_ce"),
        # Combinations with the factor that moved the most methods beyond their CI.
        ("renoise+negatives=mean", dataclasses.replace(renoise, negatives="mean"), "ce"),
        ("renoise+s=2", dataclasses.replace(renoise, scale=2.0), "ce"),
        ("renoise+classifier=softmax_ce", renoise, "softmax_ce"),
    ]


def _ablation_cells(runs: int) -> list[tuple[str, EvalSettings, str, str, str]]:
    """Every (config, settings, classifier variant, layout, method) cell of the ablation."""
    cells = []
    for name, settings, variant in ablation_configs(runs):
        for lay in LAYOUTS:
            for m in ABLATION_METHODS:
                # "none" ignores s, the negatives and the classifier: once per repeat mode.
                if m == "none" and name not in ("default", "repeat=renoise"):
                    continue
                cells.append((name, settings, variant, lay, m))
    return cells


def _cell_key(name: str, layout: str, method: str) -> str:
    slug = name.replace("=", "-").replace("+", "_").replace(".", "p")
    return f"{slug}__{layout}__{method}"


def ablation_cell(spec: dict[str, Any]) -> dict[str, Any]:
    """One ablation cell from a dict spec: the cell's dict with its config name, settings
    and classifier variant. spec: "config", "variant", "layout", "method", "runs", "seed",
    "settings" (EvalSettings' fields), "policy" / "classifier" checkpoint directories (None:
    shipped), "progress"."""
    settings = EvalSettings(**spec["settings"])
    _, classifier = spec_models(spec)
    return CubeCell(
        layout=get_layout(spec["layout"]),
        method=spec["method"],
        runs=spec["runs"],
        seed=spec["seed"],
        settings=settings,
        policy=spec.get("policy"),
        classifier=spec.get("classifier"),
        labels=_ablation_labels(spec["config"], settings, spec["variant"], classifier.checkpoint),
        progress=spec.get("progress", False),
    ).run()


def _ablation_labels(
    name: str, settings: EvalSettings, variant: str, checkpoint: dict
) -> tuple[tuple[str, Any], ...]:
    return (
        ("config", name),
        ("settings", settings.to_dict()),
        ("classifier", variant),
        ("classifier_sha256", checkpoint["sha256"]),
    )


def ablation_main(args: ReproduceCommand) -> int:
    """Runs the ablation's cells (this process's shard) through the harness's resumable
    cell runner, on the chosen executor: one JSON file per finished cell, so a killed run
    resumes and shards can run in parallel; results.json and ablation.md are written from
    the finished cells. A cell file of other checkpoints, settings, runs or seed is stale
    and is rerun."""
    runs = args.runs or 200
    try:
        shard = parse_shard(args.shard)
    except ValueError as e:
        raise CliError(f"--shard: {e}") from None
    _, _, ckpts = load_models(args.policy, args.classifier)
    softmax_ce = default_classifier_path("softmax_ce")
    ckpts["classifier_softmax_ce"] = load_classifier(softmax_ce).checkpoint
    classifiers = {"ce": _checkpoint(args.classifier), "softmax_ce": _checkpoint(softmax_ce)}
    roles = {"ce": "classifier", "softmax_ce": "classifier_softmax_ce"}
    out: Path = args.out / "ablation"
    local = args.execution.executor == "local"
    todo = [
        Cell(
            _cell_key(name, lay, m),
            CubeCell(
                layout=get_layout(lay),
                method=m,
                runs=runs,
                seed=args.seed,
                settings=settings,
                policy=_checkpoint(args.policy),
                classifier=classifiers[variant],
                checkpoints=_shas(ckpts, roles[variant]),
                labels=_ablation_labels(name, settings, variant, ckpts[roles[variant]]),
                progress=args.progress and local,
            ),
        )
        for name, settings, variant, lay, m in _ablation_cells(runs)
    ]

    def show(cell: Cell, d: dict) -> None:
        print(
            f"{d['config']:>22s} {d['layout']:>14s} {d['method']:>12s}: Blue "
            f"{100 * d['rates']['blue']:.0f}% ({d['wall_s']:.1f} s)",
            flush=True,
        )

    execution = ExecutorOptions() if args.assemble_only else args.execution
    with execution.open(max(1, args.threads)) as ex:
        cells, complete = run_cells(
            todo,
            None,
            out,
            shard=shard,
            executor=ex,
            assemble_only=args.assemble_only,
            on_done=show,
        )
    wall = sum(c["wall_s"] for c in cells)
    config = {
        "command": "ldmg cubes reproduce --ablation",
        "complete": complete,
        "cells_done": len(cells),
        "cells_total": len(todo),
        "runs": runs,
        "seed": args.seed,
        "configs": {
            n: {"settings": s.to_dict(), "classifier": v} for n, s, v in ablation_configs(runs)
        },
        "checkpoints": ckpts,
        "environment": environment_info(),
        "sum_of_cell_wall_s": round(wall, 1),
        "cli": to_jsonable(args, skip=("config",)),
    }
    write_results(out / "results.json", config, cells)
    table = ablation_table(cells, runs, wall)
    if not complete:
        table = (
            f"**Partial: {len(cells)} of {len(todo)} cells done** (rerun "
            "`ldmg cubes reproduce --ablation` to continue).\n\n" + table
        )
    (out / "ablation.md").write_text(table)
    print(table)
    return 0


def ablation_table(cells: list[dict], runs: int, wall_s: float) -> str:
    """One table: rows (config, method), columns Blue% [CI] per layout and Red% per layout."""
    lines = [
        "# Ablation",
        "",
        f"`ldmg cubes reproduce --ablation`: {runs} runs per cell, one factor varied at a time "
        "from "
        f"the defaults; {wall_s / 60:.0f} min of cell wall time in all. Blue% and Red% with "
        "Wilson 95% intervals.",
        "",
        "| config | method | "
        + " | ".join(f"Blue% {lay}" for lay in LAYOUTS)
        + " | "
        + " | ".join(f"Red% {lay}" for lay in LAYOUTS)
        + " |",
        "|---" * (2 + 2 * len(LAYOUTS)) + "|",
    ]
    configs = list(dict.fromkeys(c["config"] for c in cells))
    for name in configs:
        for m in ABLATION_METHODS:
            row = [c for c in cells if c["config"] == name and c["method"] == m]
            if not row:
                continue
            vals = []
            for outcome in ("blue", "red"):
                for lay in LAYOUTS:
                    c = next((x for x in row if x["layout"] == lay), None)
                    if c is None:
                        vals.append("–")
                        continue
                    lo, hi = (100 * v for v in c["ci95"][outcome])
                    vals.append(f"{pct(c['rates'][outcome])} [{lo:.0f}, {hi:.0f}]")
            lines.append(f"| {name} | {METHOD_LABELS[m]} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def run(args: ReproduceCommand) -> int:
    torch.set_num_threads(args.threads or 1)
    return ablation_main(args) if args.ablation else reproduce_main(args)


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg cubes reproduce``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user
    error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
