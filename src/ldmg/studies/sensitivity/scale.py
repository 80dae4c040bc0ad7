"""A fair scale: each rule at its own best guidance scale s, per scorer.

    ldmg study scale [--scorers classifier,image,oracle]
        [--methods positive,additive,perp_neg,ldmg,ldmg_inflow,dng]
        [--scales 0.25,0.5,1,2,4,8,16]
        [--validation obstacle_on_line,two_in_a_row,wall_of_three]
        [--test cube_blockade,diagonal] [--runs 200] [--test-runs N] [--seed 0]
        [--out results/scale] [--threads 1] [--shard I/N] [--assemble-only]
        [--executor local|ray --workers N]

Rules differ in magnitude (under log-sum-exp negatives Additive is the positive-only
guidance times 1 / (1 - p_t), LDMG's modulation shrinks f), so one shared s favours some.
Stage 1 runs every (scorer, rule, s) on the validation layouts (the designed ones: none of
them is a test layout) and, beside them, every (scorer, rule) at s = 1 on the test layouts
(the paper's shared scale). Each rule's best s per scorer is the argmax of its arrival rate
at the target averaged over the validation layouts (:func:`pick_best_scale`; ties go to the
s nearest 1 on a log scale, then the smaller). Stage 2, once every validation cell is
finished, runs each (scorer, rule) at its best s on the test layouts, and ``none`` once
per test layout as the reference. The other settings are ``EvalSettings``' (``--rho``,
``--substeps``, ...); ``--scale`` is not used: each cell's s comes from ``--scales``.

Scorers: ``classifier`` (Table I's), ``image`` (phi + the endpoint image h_theta, ``ldmg cubes eval
--scorer latent``'s defaults), ``oracle`` (``--scorer oracle``'s defaults), also ``state``.
``dng`` reads the classifier's posterior, so it runs with the classifier only.

Writes OUT/cells/KEY.json per finished cell (resumable; shards split each stage), and from
whatever is finished OUT/results.json (with the validation means and the picks) and
OUT/table.md: "each rule at its own best scale" beside s = 1, and the validation grid.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import tyro

from ldmg.benchmarks.cubetouch.evaluation.evaluate import OracleOptions
from ldmg.benchmarks.cubetouch.evaluation.rollout import METHODS, EvalSettings
from ldmg.benchmarks.cubetouch.sim.layouts import get_layout
from ldmg.harness.cells import Cell, parse_shard, run_cells
from ldmg.harness.cli import parse_with_config, to_jsonable
from ldmg.harness.executors import ExecutorOptions
from ldmg.harness.results import environment_info, method_label, write_results
from ldmg.harness.stats import pct
from ldmg.studies.sensitivity.cells import (
    SCORER_KINDS,
    arrival,
    cell_line,
    executor_for,
    number_slug,
    parse_names,
    parse_numbers,
    run_study_cell,
    same_spec,
    scorer_spec,
)

PROG = "ldmg study scale"
# Every method with a guidance scale (best_of_n and none have none).
SCALED = tuple(m for m in METHODS if m not in ("none", "best_of_n"))
POSTERIOR_METHODS = ("dng",)  # need the classifier's posterior


def pick_best_scale(rates: Mapping[float, float]) -> float:
    """The s with the highest rate; ties go to the s nearest 1 in |log s|, then the
    smaller s. ``rates``: s -> validation arrival rate (non-empty, s > 0)."""
    if not rates:
        raise ValueError("pick_best_scale needs at least one scale")
    if any(not s > 0 for s in rates):
        raise ValueError(f"scales must be > 0, got {sorted(rates)}")
    return min(rates, key=lambda s: (-rates[s], abs(math.log(s)), s))


def validation_means(
    cells: Sequence[dict], layouts: Sequence[str]
) -> dict[str, dict[str, dict[float, float]]]:
    """scorer -> method -> s -> the arrival rate averaged over ``layouts``, for the
    (scorer, method, s) whose validation cells are all present."""
    by: dict[tuple[str, str, float], dict[str, float]] = {}
    for c in cells:
        spec = c["spec"]
        if spec.get("stage") != "validation":
            continue
        key = (spec["scorer"]["kind"], c["method"], float(spec["settings"]["scale"]))
        by.setdefault(key, {})[c["layout"]] = arrival(c)[0]
    out: dict[str, dict[str, dict[float, float]]] = {}
    for (scorer, method, s), per in by.items():
        if all(lay in per for lay in layouts):
            mean = sum(per[lay] for lay in layouts) / len(layouts)
            out.setdefault(scorer, {}).setdefault(method, {})[s] = mean
    return out


@dataclass(frozen=True)
class ScaleCommand:
    """Each rule's best guidance scale per scorer on validation layouts, then evaluated on
    the test layouts beside s = 1. Writes OUT/cells/, OUT/results.json and OUT/table.md.
    --config FILE.json supplies any option; flags given as well override it."""

    OUTPUTS: ClassVar[dict[str, str]] = {"out": "dir"}  # checked before any work
    out: Path = Path("results/scale")
    """output directory"""
    scorers: str = "classifier,image,oracle"
    """comma-separated scorers: classifier, state, image, oracle"""
    methods: str = "positive,additive,perp_neg,ldmg,ldmg_inflow,dng"
    """comma-separated guided methods (dng: classifier only)"""
    scales: str = "0.25,0.5,1,2,4,8,16"
    """the grid of guidance scales s, each in (0, 1000]"""
    validation: str = "obstacle_on_line,two_in_a_row,wall_of_three"
    """comma-separated validation layouts (where s is picked)"""
    test: str = "cube_blockade,diagonal"
    """comma-separated test layouts (where the picks are reported)"""
    runs: int = 200
    """episodes per validation cell"""
    test_runs: int | None = None
    """episodes per test cell (None: --runs)"""
    seed: int = 0
    reference: bool = True
    """also run none (no guidance) once per test layout"""
    settings: EvalSettings = field(default_factory=EvalSettings)
    oracle: OracleOptions = field(default_factory=OracleOptions)
    oracle_variant: Literal["path", "endpoint"] = "path"
    """the oracle's distances from the simulated path or from its endpoint"""
    policy: Path | None = None
    """policy checkpoint directory (default: the bundled one)"""
    threads: int = 0
    """torch threads (0: torch's default; per Ray task: at least 1)"""
    shard: Annotated[str, tyro.conf.arg(metavar="I/N")] = "0/1"
    """run every N-th cell of each stage from the I-th"""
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
        parse_names(self.scorers, "scorers", SCORER_KINDS)
        parse_names(self.methods, "methods", SCALED)
        parse_numbers(self.scales, "scales", 1e-9, 1000.0)
        for name in ("validation", "test"):
            if not names(getattr(self, name)):
                raise ValueError(f"{name} must name at least one layout")
        for name in ("runs", "test_runs"):
            v = getattr(self, name)
            if isinstance(v, int) and v < 1:
                raise ValueError(f"{name} must be >= 1, got {v}")
        if isinstance(self.threads, int) and self.threads < 0:
            raise ValueError(f"threads must be >= 0, got {self.threads}")
        if isinstance(self.shard, str):
            parse_shard(self.shard)

    def pairs(self) -> list[tuple[str, str]]:
        """The (scorer, method) pairs that run: dng with the classifier only."""
        return [
            (sc, m)
            for sc in parse_names(self.scorers, "scorers", SCORER_KINDS)
            for m in parse_names(self.methods, "methods", SCALED)
            if m not in POSTERIOR_METHODS or sc == "classifier"
        ]


def names(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def parse(argv: list[str], prog: str = PROG) -> ScaleCommand:
    """The command's options from ``argv`` (and ``--config``)."""
    return parse_with_config(ScaleCommand, argv, prog)


def _cell(cmd: ScaleCommand, stage: str, layout: str, scorer: str, method: str, s: float) -> Cell:
    oracle = cmd.oracle.config(cmd.oracle_variant, cmd.settings.n_action_steps)
    runs = cmd.runs if stage == "validation" else (cmd.test_runs or cmd.runs)
    settings = {**cmd.settings.to_dict(), "scale": float(s)}
    spec = {
        "stage": stage,
        "layout": layout,
        "method": method,
        "runs": runs,
        "seed": cmd.seed,
        "settings": settings,
        "scorer": scorer_spec(scorer, oracle),
        "policy": None if cmd.policy is None else str(cmd.policy.resolve()),
        "classifier": None,
    }
    name = get_layout(layout).name
    tag = "val" if stage == "validation" else "test"
    if method == "none":
        return Cell(f"{tag}__none__{name}", {**spec, "scorer": {"kind": "classifier"}})
    return Cell(f"{tag}__{scorer}__{method}__s{number_slug(s)}__{name}", spec)


def stage1_cells(cmd: ScaleCommand) -> list[Cell]:
    """Every validation cell and every test cell at s = 1 (and ``none``)."""
    scales = parse_numbers(cmd.scales, "scales", 1e-9, 1000.0)
    cells = [
        _cell(cmd, "validation", lay, sc, m, s)
        for sc, m in cmd.pairs()
        for s in scales
        for lay in names(cmd.validation)
    ]
    cells += [
        _cell(cmd, "test", lay, sc, m, 1.0) for sc, m in cmd.pairs() for lay in names(cmd.test)
    ]
    if cmd.reference:
        s0 = cmd.settings.scale  # not used by none
        cells += [_cell(cmd, "test", lay, "classifier", "none", s0) for lay in names(cmd.test)]
    return cells


def picks(cmd: ScaleCommand, done: Sequence[dict]) -> dict[str, dict[str, float]]:
    """scorer -> method -> best s, for the pairs whose every validation cell is done."""
    val = [get_layout(v).name for v in names(cmd.validation)]
    scales = parse_numbers(cmd.scales, "scales", 1e-9, 1000.0)
    means = validation_means(done, val)
    out: dict[str, dict[str, float]] = {}
    for sc, m in cmd.pairs():
        rates = means.get(sc, {}).get(m, {})
        if all(float(s) in rates for s in scales):
            out.setdefault(sc, {})[m] = pick_best_scale(rates)
    return out


def stage2_cells(cmd: ScaleCommand, chosen: Mapping[str, Mapping[str, float]]) -> list[Cell]:
    """The test cells at each picked s that is not 1 (s = 1 is in stage 1)."""
    return [
        _cell(cmd, "test", lay, sc, m, s)
        for sc, per in chosen.items()
        for m, s in per.items()
        if s != 1.0
        for lay in names(cmd.test)
    ]


def format_scale_table(cmd: ScaleCommand, done: Sequence[dict]) -> str:
    """The markdown tables: each rule at its own best s beside s = 1 on the test layouts,
    then the validation means per s."""
    test = [get_layout(t).name for t in names(cmd.test)]
    val = [get_layout(v).name for v in names(cmd.validation)]
    scales = parse_numbers(cmd.scales, "scales", 1e-9, 1000.0)
    chosen = picks(cmd, done)
    means = validation_means(done, val)
    index = {}
    for c in done:
        spec = c["spec"]
        if spec.get("stage") == "test":
            if c["method"] == "none":
                index[("none", "none", 0.0, c["layout"])] = c
            else:
                s = float(spec["settings"]["scale"])
                index[(spec["scorer"]["kind"], c["method"], s, c["layout"])] = c

    def entry(c: dict | None) -> str:
        if c is None:
            return "–"
        r, lo, hi = arrival(c)
        return f"{pct(r)} [{100 * lo:.0f}, {100 * hi:.0f}]"

    cols = [f"{t} s = 1 | {t} best s" for t in test]
    head = "| scorer | method | best s (validation %) | " + " | ".join(cols) + " |"
    lines = [
        "Each rule at its own best scale: arrival at the target, % [Wilson 95%] on the test "
        f"layouts, at s = 1 and at the s picked on {', '.join(val)}.",
        "",
        head,
        "|---" * (3 + 2 * len(test)) + "|",
    ]
    if cmd.reference:
        row = [entry(index.get(("none", "none", 0.0, t))) for t in test]
        lines.append("| – | No guidance | – | " + " | ".join(f"{e} | {e}" for e in row) + " |")
    for sc, m in cmd.pairs():
        s = chosen.get(sc, {}).get(m)
        pick = "–" if s is None else f"{s:g} ({pct(means[sc][m][s])})"
        parts = []
        for t in test:
            parts.append(entry(index.get((sc, m, 1.0, t))))
            parts.append("–" if s is None else entry(index.get((sc, m, float(s), t))))
        lines.append(f"| {sc} | {method_label(m)} | {pick} | " + " | ".join(parts) + " |")
    lines += [
        "",
        f"Validation: arrival at the target, % averaged over {', '.join(val)}, per s.",
        "",
        "| scorer | method | " + " | ".join(f"s = {s:g}" for s in scales) + " |",
        "|---" * (2 + len(scales)) + "|",
    ]
    for sc, m in cmd.pairs():
        rates = means.get(sc, {}).get(m, {})
        row = [pct(rates[float(s)]) if float(s) in rates else "–" for s in scales]
        lines.append(f"| {sc} | {method_label(m)} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def run(cmd: ScaleCommand) -> int:
    t0 = time.time()
    shard = parse_shard(cmd.shard)

    def show(cell: Cell, d: dict) -> None:
        if cmd.progress:
            print(f"{cell.key}: {cell_line(d)}", flush=True)

    cells1 = stage1_cells(cmd)
    with executor_for(cmd.execution, cmd.threads) as ex:
        kw = {"shard": shard, "same": same_spec, "executor": ex, "on_done": show}
        done1, complete1 = run_cells(
            cells1, run_study_cell, cmd.out, assemble_only=cmd.assemble_only, **kw
        )
        chosen = picks(cmd, done1)
        cells2 = stage2_cells(cmd, chosen)
        val_done = sum(1 for c in cells1 if c.spec["stage"] == "validation")
        all_picked = len(cmd.pairs()) == sum(len(v) for v in chosen.values())
        done2, complete2 = run_cells(
            cells2,
            run_study_cell,
            cmd.out,
            assemble_only=cmd.assemble_only or not all_picked,
            **kw,
        )
    done = done1 + done2
    config = {
        "command": PROG,
        "cli": to_jsonable(cmd, skip=("config",)),
        "pairs": cmd.pairs(),
        "validation_means": {
            sc: {m: {f"{s:g}": r for s, r in per.items()} for m, per in d.items()}
            for sc, d in validation_means(
                done, [get_layout(v).name for v in names(cmd.validation)]
            ).items()
        },
        "best_scale": chosen,
        "cells_total": len(cells1) + (len(cells2) if all_picked else 0),
        "cells_done": len(done),
        "validation_cells": val_done,
        "environment": environment_info(),
        "seconds_this_call": round(time.time() - t0, 1),
    }
    cmd.out.mkdir(parents=True, exist_ok=True)
    write_results(cmd.out / "results.json", config, done)
    if done:
        (cmd.out / "table.md").write_text(format_scale_table(cmd, done) + "\n")
    if not all_picked:
        print(
            "stage 1 not finished: the best-scale test cells run once every validation cell "
            "is done (rerun this command)",
            flush=True,
        )
    complete = complete1 and all_picked and complete2
    state = "all" if complete else "not all"
    print(f"{len(done)} cells finished ({state}); wrote {cmd.out}", flush=True)
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg study scale``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
