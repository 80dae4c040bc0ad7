"""The measurement that decides the latent question: every method, classifier mode beside
the four latent modes (state / image phi x endpoint / path h_theta), on Cube Blockade and
Diagonal, plus a sigma sweep, with the distribution of cos(f, n_nearest) along rollouts.

    ldmg study latent [--runs 200] [--out results/latent] [--threads 1]
        [--shard I/N] [--assemble-only] [--part main|sigma|all] [--config FILE.json]
        [--executor local|ray --workers N --address HOST:PORT]

Each finished cell is written to ``OUT/cells/<mode>__s<sigma>__<layout>__<method>.json``
(counts, Wilson intervals, and a summary of the per-denoiser-call diagnostics), so a
killed run resumes and shards run in parallel; every invocation then assembles what is
done into ``OUT/results.json``, ``OUT/table.md`` and ``OUT/cos_f_n.png``.

Settings are the paper's (``EvalSettings()``: s = 1, rho = 0.5, M = 4 same-k repeats,
log-sum-exp negatives) in every mode; only the scorer changes. ``none`` does not call a
scorer, so it is run once (classifier mode) and shared by every mode.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
import torch
import tyro

from ldmg.benchmarks.cubetouch.evaluation.diagnostics import (
    HIST_BINS,
    format_geometry,
    summarize_diagnostics,
)
from ldmg.benchmarks.cubetouch.evaluation.models import load_models
from ldmg.benchmarks.cubetouch.evaluation.rollout import (
    METHODS,
    EvalSettings,
    run_cell,
    spec_models,
)
from ldmg.harness.cells import Cell, parse_shard, run_cells
from ldmg.harness.cli import CliError, parse_with_config, to_jsonable
from ldmg.harness.executors import ExecutorOptions
from ldmg.harness.results import METHOD_LABELS, environment_info, write_results
from ldmg.harness.stats import pct

LAYOUTS = ("cube_blockade", "diagonal")
# mode -> (phi, variant); None is the classifier of Table I.
MODES: dict[str, tuple[str, str] | None] = {
    "classifier": None,
    "state_endpoint": ("state", "endpoint"),
    "state_path": ("state", "path"),
    "image_endpoint": ("image", "endpoint"),
    "image_path": ("image", "path"),
}
GUIDED = ("positive", "additive", "perp_neg", "ldmg", "ldmg_inflow")
SIGMA = 0.1  # the latent scorer's default (see docs/latent.md)
SWEEP_MODE = "image_endpoint"  # the paper's own formulation
SWEEP_SIGMAS = (0.03, 0.3, 1.0)  # with SIGMA itself from the main part
SWEEP_METHODS = ("positive", "additive", "perp_neg", "ldmg")


@dataclasses.dataclass(frozen=True)
class StudyCell:
    """One (mode, sigma, layout, method) cell; sigma is ignored by the classifier mode."""

    mode: str
    sigma: float
    layout: str
    method: str
    part: str = "main"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {tuple(MODES)}, got {self.mode!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if not self.sigma > 0:
            raise ValueError(f"sigma must be > 0, got {self.sigma}")

    @property
    def slug(self) -> str:
        s = f"{self.sigma:g}".replace(".", "p")
        return f"{self.mode}__s{s}__{self.layout}__{self.method}"


def study_cells(
    part: str = "all",
    modes: tuple[str, ...] = tuple(MODES),
    methods: tuple[str, ...] = ("none", *GUIDED),
    layouts: tuple[str, ...] = LAYOUTS,
    sweep_sigmas: tuple[float, ...] = SWEEP_SIGMAS,
) -> list[StudyCell]:
    """Every cell of the study's ``part`` ("main", "sigma" or "all"), in run order."""
    if part not in ("main", "sigma", "all"):
        raise ValueError(f"part must be main, sigma or all, got {part!r}")
    cells: list[StudyCell] = []
    if part in ("main", "all"):
        for lay in layouts:
            if "none" in methods:
                cells.append(StudyCell("classifier", SIGMA, lay, "none"))  # no scorer
            for mode in modes:
                cells += [StudyCell(mode, SIGMA, lay, m) for m in methods if m != "none"]
    if part in ("sigma", "all") and SWEEP_MODE in modes:
        for sigma in sweep_sigmas:
            for lay in layouts:
                cells += [
                    StudyCell(SWEEP_MODE, sigma, lay, m, "sigma")
                    for m in SWEEP_METHODS
                    if m in methods
                ]
    return cells


def _factory(mode: str, sigma: float, cache: dict) -> Any:
    spec = MODES[mode]
    if spec is None:
        return None
    from ldmg.benchmarks.cubetouch.scorers.latent.io import load_latent_models
    from ldmg.benchmarks.cubetouch.scorers.latent.scorer import LatentScorerFactory

    if spec not in cache:
        cache[spec] = load_latent_models(phi=spec[0], variant=spec[1])
    enc, dyn = cache[spec]
    return LatentScorerFactory(enc, dyn, sigma=sigma)


def run_study_cell(
    cell: StudyCell,
    runs: int,
    seed: int,
    policy: Any,
    classifier: Any,
    settings: EvalSettings,
    models: dict,
    progress: bool = True,
) -> dict[str, Any]:
    """Run one cell with diagnostics; returns its JSON dict."""
    factory = _factory(cell.mode, cell.sigma, models)
    r = run_cell(
        policy,
        classifier,
        cell.layout,
        cell.method,
        runs,
        seed,
        settings,
        progress=progress,
        collect_diagnostics=cell.method != "none",
        scorer_factory=factory,
    )
    d = r.to_dict()
    d.update(
        mode=cell.mode,
        sigma=cell.sigma if MODES[cell.mode] is not None else None,
        part=cell.part,
        settings=settings.to_dict(),
        scorer=factory.info if factory is not None else {"kind": "classifier"},
        diagnostics=summarize_diagnostics(r.diagnostics),
    )
    return d


def _fmt(c: dict | None, outcome: str = "blue") -> str:
    if c is None:
        return "–"
    lo, hi = (100 * v for v in c["ci95"][outcome])
    return f"{pct(c['rates'][outcome])} [{lo:.0f}, {hi:.0f}]"


def study_tables(cells: list[dict], runs: int) -> str:
    """The main table (mode x method: Blue% [CI] per layout, and the median cos(f, n_near)
    with the share of calls where f points toward the nearest obstacle) and the sigma sweep."""

    def find(mode: str | None, sigma: float | None, lay: str, m: str, part: str) -> dict | None:
        for c in cells:
            if c["layout"] != lay or c["method"] != m or c.get("part", "main") != part:
                continue
            if m == "none" and part == "main":
                return c
            if c["mode"] == mode and (sigma is None or np.isclose(c["sigma"], sigma)):
                return c
        return None

    lines = [
        "| mode | method | "
        + " | ".join(f"Blue% {lay}" for lay in LAYOUTS)
        + " | "
        + " | ".join(f"Red% {lay}" for lay in LAYOUTS)
        + " | "
        + " | ".join(f"geometry {lay}" for lay in LAYOUTS)
        + " |",
        "|---" * (2 + 3 * len(LAYOUTS)) + "|",
    ]
    none_row = [find(None, None, lay, "none", "main") for lay in LAYOUTS]
    if any(none_row):
        vals = [_fmt(c) for c in none_row] + [_fmt(c, "red") for c in none_row]
        lines.append("| (any) | No guidance | " + " | ".join(vals + ["–"] * len(LAYOUTS)) + " |")
    for mode, spec in MODES.items():
        sig = None if spec is None else SIGMA
        for m in GUIDED:
            row = [find(mode, sig, lay, m, "main") for lay in LAYOUTS]
            if not any(row):
                continue
            vals = [_fmt(c) for c in row] + [_fmt(c, "red") for c in row]
            vals += [format_geometry(c.get("diagnostics") if c else None) for c in row]
            lines.append(f"| {mode} | {METHOD_LABELS[m]} | " + " | ".join(vals) + " |")
    out = [
        f"All methods, {runs} runs per cell, paper settings (s = 1, rho = 0.5, M = 4 same-k "
        f"repeats, log-sum-exp); latent modes at sigma = {SIGMA:g} (squared distance, eq. 1). "
        "Blue% and Red% with Wilson 95% intervals. Geometry, over every denoiser call along "
        "the rollouts: the median cos(f, n_j) for the nearest obstacle j, the share of calls "
        "with that cosine < 0 (f pointing toward the obstacle), and the share with "
        "cos(f, f-) < -0.5 (attraction and repulsion strongly opposed).",
        "",
        *lines,
    ]
    sweep = [c for c in cells if c.get("part") == "sigma"]
    if sweep or any(c.get("mode") == SWEEP_MODE for c in cells):
        sigmas = sorted({SIGMA, *(c["sigma"] for c in sweep)})
        head = " | ".join(f"{METHOD_LABELS[m]}" for m in SWEEP_METHODS)
        out += [
            "",
            f"Sigma sweep ({SWEEP_MODE}): Blue% Blockade / Diagonal, {runs} runs per cell.",
            "",
            f"| sigma | {head} |",
            "|---" * (1 + len(SWEEP_METHODS)) + "|",
        ]
        for s in sigmas:
            part = "main" if np.isclose(s, SIGMA) else "sigma"
            vals = []
            for m in SWEEP_METHODS:
                pair = [find(SWEEP_MODE, s, lay, m, part) for lay in LAYOUTS]
                vals.append(" / ".join("–" if c is None else pct(c["rates"]["blue"]) for c in pair))
            out.append(f"| {s:g} | " + " | ".join(vals) + " |")
    return "\n".join(out) + "\n"


def plot_cos_distribution(cells: list[dict], path: Path, methods: tuple[str, ...] = GUIDED) -> Path:
    """Density of cos(f, n_nearest) along rollouts: rows = methods, columns = layouts, one
    line per scorer mode (main part only)."""
    from ldmg.benchmarks.cubetouch.figures.common import new_figure, save_figure

    main = [c for c in cells if c.get("part", "main") == "main" and c.get("diagnostics")]
    methods = tuple(m for m in methods if any(c["method"] == m for c in main))
    if not methods:
        raise ValueError("no cell with diagnostics to plot")
    edges = np.linspace(-1, 1, HIST_BINS + 1)
    mid = 0.5 * (edges[1:] + edges[:-1])
    fig = new_figure(figsize=(5 * len(LAYOUTS), 2.3 * len(methods)))
    axes = fig.subplots(len(methods), len(LAYOUTS), squeeze=False)
    colors = dict(zip(MODES, ("k", "tab:blue", "tab:cyan", "tab:red", "tab:orange"), strict=True))
    for i, m in enumerate(methods):
        for j, lay in enumerate(LAYOUTS):
            ax = axes[i, j]
            for mode in MODES:
                c = next(
                    (
                        x
                        for x in main
                        if x["mode"] == mode and x["layout"] == lay and x["method"] == m
                    ),
                    None,
                )
                if c is None:
                    continue
                h = np.asarray(c["diagnostics"]["cos_f_n_nearest_hist"], float)
                if h.sum() == 0:
                    continue
                ax.step(mid, h / h.sum(), where="mid", color=colors[mode], label=mode, lw=1.3)
            ax.axvline(0, color="0.6", lw=0.8, ls=":")
            ax.set_xlim(-1, 1)
            if i == 0:
                ax.set_title(lay)
            if j == 0:
                ax.set_ylabel(f"{METHOD_LABELS[m]}\nshare of calls")
            if i == len(methods) - 1:
                ax.set_xlabel("cos(f, n_j), j = nearest obstacle (< 0: f toward it)")
    labelled = [ax for ax in axes.flat if ax.get_legend_handles_labels()[0]]
    if labelled:
        labelled[0].legend(fontsize=7, loc="upper left")
    fig.suptitle("Target gradient f against the nearest obstacle's normal, along rollouts")
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


@dataclasses.dataclass(frozen=True)
class StudyCommand:
    """Every method in classifier and latent modes on Cube Blockade and Diagonal, the sigma
    sweep and the cos(f, n_j) figure; one file per finished cell in OUT/cells/ (a killed run
    resumes). --config FILE.json supplies any option; flags given as well override it."""

    runs: int = 200
    """episodes per cell"""
    seed: int = 0
    OUTPUTS: ClassVar[dict[str, str]] = {"out": "dir"}  # checked before any work
    out: Path = Path("results/latent")
    part: Literal["main", "sigma", "all"] = "all"
    modes: str = ",".join(MODES)
    """comma-separated scorer modes"""
    methods: str = ",".join(("none", *GUIDED))
    """comma-separated methods"""
    layouts: str = ",".join(LAYOUTS)
    """comma-separated layouts"""
    horizon: int = 400
    """control steps per episode"""
    shard: Annotated[str, tyro.conf.arg(metavar="I/N")] = "0/1"
    """run every N-th cell from I"""
    assemble_only: bool = False
    """only assemble the finished cells"""
    figure: bool = True
    """draw OUT/cos_f_n.png"""
    threads: int = 1
    """torch threads (0: torch's default)"""
    progress: bool = True
    """show progress bars"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""
    execution: ExecutorOptions = dataclasses.field(default_factory=ExecutorOptions)
    """where the cells run (--executor ray: as Ray tasks; same results for the same seed)"""

    def __post_init__(self) -> None:
        if isinstance(self.runs, int) and self.runs < 1:
            raise ValueError(f"runs must be >= 1, got {self.runs}")
        if isinstance(self.horizon, int) and self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if isinstance(self.threads, int) and self.threads < 0:
            raise ValueError(f"threads must be >= 0, got {self.threads}")
        if isinstance(self.shard, str):
            parse_shard(self.shard)  # "shard must be I/N with 0 <= I < N, got ..."
        if isinstance(self.modes, str):
            _split(self.modes, tuple(MODES), "modes")
        if isinstance(self.methods, str):
            _split(self.methods, METHODS, "methods")
        if isinstance(self.layouts, str):
            _split(self.layouts, LAYOUTS, "layouts")


PROG = "ldmg study latent"


def parse(argv: list[str], prog: str = PROG) -> StudyCommand:
    """The study's options from ``argv`` (and ``--config``)."""
    return parse_with_config(StudyCommand, argv, prog)


# Latent models loaded by this process (a worker runs many cells), keyed by (phi, variant).
_LATENT: dict = {}


def study_cell_spec(spec: dict[str, Any]) -> dict[str, Any]:
    """One study cell from its spec (what an executor's worker runs): spec "mode",
    "sigma", "layout", "method", "part", "runs", "seed", "settings" (EvalSettings' fields),
    "progress"; the shipped policy, classifier and latent models, loaded once per process."""
    policy, classifier = spec_models({})
    cell = StudyCell(spec["mode"], spec["sigma"], spec["layout"], spec["method"], spec["part"])
    settings = EvalSettings(**spec["settings"])
    return run_study_cell(
        cell,
        spec["runs"],
        spec["seed"],
        policy,
        classifier,
        settings,
        _LATENT,
        spec.get("progress", False),
    )


def _split(text: str, allowed: tuple[str, ...], what: str) -> tuple[str, ...]:
    items = tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [x for x in items if x not in allowed]
    if bad or not items:
        raise CliError(f"--{what}: unknown {bad or 'empty'}; choose from {', '.join(allowed)}")
    return items


def run(a: StudyCommand) -> int:
    """Run this shard's unfinished cells on ``a.execution``, then assemble what is done."""
    shard = parse_shard(a.shard)
    if a.threads:
        torch.set_num_threads(a.threads)
    modes = _split(a.modes, tuple(MODES), "modes")
    methods = _split(a.methods, METHODS, "methods")
    layouts = _split(a.layouts, LAYOUTS, "layouts")
    settings = EvalSettings(horizon=a.horizon)
    todo = study_cells(a.part, modes, methods, layouts)
    _, _, ckpts = load_models(None, None)
    t0 = time.perf_counter()
    local = a.execution.executor == "local"
    specs = [
        Cell(
            c.slug,
            {
                **dataclasses.asdict(c),
                "runs": a.runs,
                "seed": a.seed,
                "settings": settings.to_dict(),
                "progress": a.progress and local,
            },
        )
        for c in todo
    ]

    def show(cell: Cell, d: dict) -> None:
        diag = d["diagnostics"]
        cos = f", cos(f,n_near) median {diag['cos_f_n_nearest_q'][2]:+.2f}" if diag else ""
        c = cell.spec
        print(
            f"{c['mode']:>15s} s={c['sigma']:<5g} {c['layout']:>14s} {c['method']:>12s}: "
            f"Blue {100 * d['rates']['blue']:.0f}%{cos} ({d['wall_s']:.0f} s)",
            flush=True,
        )

    same = lambda d, c: d["runs"] == a.runs and d["seed"] == a.seed  # noqa: E731
    execution = ExecutorOptions() if a.assemble_only else a.execution
    with execution.open(max(1, a.threads)) as ex:
        cells, _ = run_cells(
            specs,
            study_cell_spec,
            a.out,
            shard=shard,
            same=same,
            executor=ex,
            assemble_only=a.assemble_only,
            on_done=show,
        )
    cells = [c for c in cells if same(c, None)]

    complete = len(cells) == len(todo)
    config = {
        "command": "ldmg study latent",
        "complete": complete,
        "cells_done": len(cells),
        "cells_total": len(todo),
        "runs": a.runs,
        "seed": a.seed,
        "settings": settings.to_dict(),
        "modes": {
            m: (None if s is None else {"phi": s[0], "variant": s[1]}) for m, s in MODES.items()
        },
        "sigma": SIGMA,
        "sweep": {"mode": SWEEP_MODE, "sigmas": list(SWEEP_SIGMAS), "methods": list(SWEEP_METHODS)},
        "checkpoints": ckpts,
        "environment": environment_info(),
        "sum_of_cell_wall_s": round(sum(c["wall_s"] for c in cells), 1),
        "this_invocation_s": round(time.perf_counter() - t0, 1),
        "cli": to_jsonable(a, skip=("config",)),  # --config reads this back
    }
    if not cells:
        print("no finished cells yet")
        return 0
    write_results(a.out / "results.json", config, cells)
    text = study_tables(cells, a.runs)
    if not complete:
        text = f"**Partial: {len(cells)} of {len(todo)} cells done.**\n\n" + text
    wall = config["sum_of_cell_wall_s"]
    text = (
        f"# Latent-dynamics guidance vs the classifier\n\n{text}\n"
        f"Cell wall time in all: {wall / 60:.0f} min.\n"
    )
    (a.out / "table.md").write_text(text)
    if a.figure and any(c.get("diagnostics") and c.get("part", "main") == "main" for c in cells):
        plot_cos_distribution(cells, a.out / "cos_f_n.png")
    print(text)
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg study latent``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
