"""``ldmg calvin eval`` and ``ldmg calvin reproduce``: Table II and Fig. 3 on CALVIN table D.

``ldmg calvin eval --methods none,additive,perp_neg,ldmg,positive,ldmg_inflow --runs 50
--seeds 0,1,2 --out DIR`` runs one cell per (method, seed) (see
:mod:`ldmg.benchmarks.calvin.evaluation.rollout`), each written to ``DIR/cells/KEY.json`` when done
(a rerun
skips finished cells with the same spec: resumable), then writes ``DIR/results.json`` (the
harness's schema: per cell ``counts`` / ``rates`` / ``ci95`` with CALVIN's task names and
``none`` as outcome keys, and the seed), ``DIR/table.md`` (Table II: mean +- std over seeds
beside the paper's, and the pooled runs' rates with Wilson 95% intervals) and
``DIR/fig3.png`` (the TCP paths projected on the tabletop, one panel per method).
``ldmg calvin reproduce`` is ``eval`` with the shipped models and the paper's settings
into ``results/calvin``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np

from ldmg.harness.cells import Cell, parse_shard, run_cells
from ldmg.harness.cli import CliError, legacy_argv, parse_typed
from ldmg.harness.results import environment_info, method_label, write_results
from ldmg.harness.stats import wilson_interval

__all__ = [
    "PAPER_TABLE_II",
    "EvalConfig",
    "ReproduceConfig",
    "format_table_ii",
    "main",
    "parse",
    "plot_fig3",
    "run_eval",
]

METHODS = ("none", "additive", "perp_neg", "ldmg", "positive", "ldmg_inflow")
# Table II of the paper (Move-Door / Button-On / Switch-On / None: mean, std over 3 seeds, %)
PAPER_TABLE_II = {
    "none": ((11.3, 4.6), (4.0, 2.0), (4.7, 5.0), (80.0, 8.7)),
    "additive": ((13.3, 3.1), (4.7, 1.2), (3.3, 4.2), (78.7, 2.3)),
    "perp_neg": ((17.3, 6.1), (6.7, 2.3), (2.7, 2.3), (73.3, 4.6)),
    "ldmg": ((26.0, 2.0), (5.0, 4.2), (6.0, 0.0), (63.0, 5.0)),
}
# Table II's columns: name -> the outcome keys summed
COLUMNS = {
    "Move-Door% ↑": ("move_slider_left", "move_slider_right"),
    "Button-On% ↓": ("turn_on_led",),
    "Switch-On% ↓": ("turn_on_lightbulb",),
    "Open-Drawer%": ("open_drawer",),
    "Other tasks%": ("close_drawer", "turn_off_lightbulb", "turn_off_led"),
    "None% ↓": ("none",),
}


@dataclass(frozen=True)
class EvalConfig:
    """Evaluate guidance rules on the CALVIN multi-objective task from the fixed start
    (door the positive, switch-on and button-on two obstacles). Resumable per cell."""

    methods: tuple[str, ...] = METHODS
    """methods, comma-separated: none and the guidance rules"""
    runs: int = 50
    """rollouts per (method, seed) cell"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """seeds, comma-separated (one cell per method and seed)"""
    OUTPUTS: ClassVar[dict[str, str]] = {"out": "dir"}  # checked before any work
    out: Path = Path("runs/calvin/eval")
    """the study directory (cells/, paths/, results.json, table.md, fig3.png)"""
    scale: float = 1.0
    """guidance scale s (eq. 2)"""
    rho: float = 0.5
    """LDMG's rho (eq. 5)"""
    alpha: float = 1.0
    """temperature of the l2 latent distance (DynaGuide's alpha) in phi's units"""
    repeats: int = 4
    """M same-k denoiser calls per DDIM step"""
    horizon: int = 80
    """control steps per episode"""
    n_action_steps: int | None = None
    """actions executed per chunk (None: the policy's)"""
    source: Literal["primitives", "calvin"] = "primitives"
    """geometry: the project's rebuild or CALVIN's files (--data-dir)"""
    data_dir: str | None = None
    """CALVIN's data directory (source calvin)"""
    policy: Path | None = None
    """policy checkpoint directory (None: the shipped one)"""
    dynamics: Path | None = None
    """dynamics checkpoint directory (None: the shipped one)"""
    sets: Path | None = None
    """guidance-sets JSON (None: the shipped one for --phi)"""
    phi: Literal["state", "image"] = "state"
    """the scorer's phi: the scene state, or the image encoder on frames rendered of the
    current observation at each re-plan (--encoder; its own --dynamics and --sets)"""
    encoder: Path | None = None
    """the image phi's checkpoint directory (--phi image; None: the shipped one)"""
    threads: int = 1
    """torch CPU threads"""
    shard: str = "0/1"
    """run every N-th cell from the I-th (I/N): N processes sharing --out split the work;
    a run that finds every cell done writes the table and the figure"""
    figure: bool = True
    """draw fig3.png"""
    progress: bool = True
    """print a line per finished cell"""

    def __post_init__(self) -> None:
        from ldmg.guidance import rule_names

        known = rule_names(with_none=True)
        if not self.methods:
            raise ValueError("methods must name at least one method")
        for m in self.methods:
            if m not in known:
                raise ValueError(f"methods: unknown method {m!r} (one of {', '.join(known)})")
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods must be distinct, got {self.methods}")
        if not 1 <= self.runs <= 1000:
            raise ValueError(f"runs must be in [1, 1000], got {self.runs}")
        if not self.seeds or any(s < 0 for s in self.seeds):
            raise ValueError(f"seeds must be one or more integers >= 0, got {self.seeds}")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct, got {self.seeds}")
        if not 0 <= self.scale < 1e6:
            raise ValueError(f"scale must be in [0, 1e6), got {self.scale}")
        if not 0 < self.rho < 1e3:
            raise ValueError(f"rho must be in (0, 1000), got {self.rho}")
        if not 0 < self.alpha < 1e6:
            raise ValueError(f"alpha must be in (0, 1e6), got {self.alpha}")
        if not 1 <= self.repeats <= 100:
            raise ValueError(f"repeats must be in [1, 100], got {self.repeats}")
        if not 1 <= self.horizon <= 10_000:
            raise ValueError(f"horizon must be in [1, 10000], got {self.horizon}")
        if self.n_action_steps is not None and not 1 <= self.n_action_steps <= 16:
            raise ValueError(f"n_action_steps must be in [1, 16], got {self.n_action_steps}")
        if not 1 <= self.threads <= 256:
            raise ValueError(f"threads must be in [1, 256], got {self.threads}")
        parse_shard(self.shard)
        if self.source == "calvin" and not self.data_dir:
            raise ValueError("data_dir: source calvin needs CALVIN's data directory")
        if self.encoder is not None and self.phi != "image":
            raise ValueError("encoder: only with --phi image")

    def paths(self) -> dict[str, str]:
        from ldmg.benchmarks.calvin.evaluation.rollout import default_paths

        d = default_paths(self.phi)
        got = {"policy": self.policy, "dynamics": self.dynamics, "sets": self.sets}
        if self.phi == "image":
            got["encoder"] = self.encoder
        out = {k: str(v if v is not None else d[k]) for k, v in got.items()}
        for k in [k for k in ("policy", "dynamics", "encoder") if k in out]:
            if not (Path(out[k]) / "config.json").is_file():
                raise FileNotFoundError(f"--{k}: no checkpoint at {out[k]}")
        if not Path(out["sets"]).is_file():
            raise FileNotFoundError(f"--sets: no guidance sets at {out['sets']}")
        return out

    def settings(self) -> dict[str, Any]:
        keys = ("scale", "rho", "alpha", "repeats", "horizon", "n_action_steps")
        out = {k: getattr(self, k) for k in keys}
        if self.source != "primitives":  # the rebuild's cells keep their earlier specs
            out.update(source=self.source, data_dir=self.data_dir)
        if self.phi != "state":  # so do the scene-state phi's
            out["phi"] = self.phi
        return out


@dataclass(frozen=True)
class ReproduceConfig:
    """Table II and Fig. 3 with the shipped models and the paper's settings (50 runs per
    method, seeds 0, 1, 2, rho 0.5, horizon 80) into --out (resumable)."""

    out: Path = Path("results/calvin")
    """the study directory"""
    threads: int = 1
    """torch CPU threads"""
    shard: str = "0/1"
    """run every N-th cell from the I-th (I/N; see eval's --shard)"""
    progress: bool = True
    """print a line per finished cell"""


# The version of what a CALVIN cell computes from its identity (bump it when a code change
# moves a cell's counts, so that older cell files are rerun, not reused). 2: every cell
# runs on fresh pybullet clients (independent of the cells the process ran before).
CELL_PROTOCOL = "calvin-cell/2"


@dataclass(frozen=True)
class CalvinCell:
    """One CALVIN cell as a typed spec: ``spec`` (what the worker needs, paths included) and
    ``ident`` (what decides the outcome: the models' and the sets' sha256, the method, runs,
    seed, settings, :data:`CELL_PROTOCOL`; no machine path)."""

    spec: dict[str, Any]
    ident: dict[str, Any]

    def identity(self) -> dict[str, Any]:
        return self.ident

    def run(self) -> dict[str, Any]:
        from ldmg.benchmarks.calvin.evaluation.rollout import run_cell_spec

        d = run_cell_spec(self.spec)
        d.pop("spec", None)  # its paths are this machine's; the identity names the models
        return d


def _check_models(paths: dict[str, str]) -> None:
    """Load the models and the guidance sets once (a worker in this process reuses them),
    so that a damaged or mismatched file is a one-line error before anything is written."""
    from ldmg.benchmarks.calvin.evaluation.rollout import (
        DYNAMICS_KIND,
        _load_once,
        load_guidance_sets,
    )

    _load_once(paths["policy"], "policy")
    _load_once(paths["dynamics"], DYNAMICS_KIND)
    dim = None
    if "encoder" in paths:
        from ldmg.benchmarks.calvin.models.image_phi import ENCODER_KIND

        dim = _load_once(paths["encoder"], ENCODER_KIND).latent_dim
    load_guidance_sets(paths["sets"], *(() if dim is None else (dim,)))


def _portable(path: str) -> str:
    from ldmg.models.io import checkpoint_name

    return checkpoint_name(path)


def _sha256(path: str) -> str:
    from ldmg.models.io import WEIGHTS, file_sha256

    p = Path(path)
    return file_sha256(p / WEIGHTS if p.is_dir() else p)


def cells_of(cfg: EvalConfig) -> list[Cell]:
    paths = cfg.paths()
    shas = {k: _sha256(v) for k, v in paths.items()}
    cells = []
    for seed in cfg.seeds:
        for m in cfg.methods:
            key = f"{m}_seed{seed}"
            spec = {
                "key": key,
                "method": m,
                "runs": cfg.runs,
                "seed": seed,
                "settings": cfg.settings(),
                "threads": cfg.threads,
                "out": str(cfg.out),
                **paths,
            }
            ident = {
                "protocol": CELL_PROTOCOL,
                "method": m,
                "runs": cfg.runs,
                "seed": seed,
                "settings": cfg.settings(),
                "sha256": shas,
            }
            cells.append(Cell(key, CalvinCell(spec, ident)))
    return cells


def _mean_std(values: list[float]) -> tuple[float, float]:
    v = np.asarray(values, float)
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


def table_rows(cells: list[dict], methods: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """Per method and Table II column: per-seed rates (%), mean, std (ddof 1), pooled count,
    runs and Wilson 95% interval."""
    rows = {}
    for m in methods:
        mc = sorted((c for c in cells if c["method"] == m), key=lambda c: c["seed"])
        if not mc:
            continue
        row = {}
        for col, keys in COLUMNS.items():
            per = [100.0 * sum(c["counts"].get(k, 0) for k in keys) / c["runs"] for c in mc]
            hits = sum(sum(c["counts"].get(k, 0) for k in keys) for c in mc)
            n = sum(c["runs"] for c in mc)
            mean, std = _mean_std(per)
            lo, hi = wilson_interval(hits, n)
            row[col] = {
                "per_seed": per,
                "mean": mean,
                "std": std,
                "count": hits,
                "runs": n,
                "ci95": [lo, hi],
            }
        rows[m] = row
    return rows


def format_table_ii(cells: list[dict], methods: tuple[str, ...]) -> str:
    """Table II (mean +- std over seeds, with the paper's Move-Door / Button-On / Switch-On /
    None beside) and the pooled rates with Wilson 95% intervals, as markdown."""
    rows = table_rows(cells, methods)
    seeds = sorted({c["seed"] for c in cells})
    runs = sorted({c["runs"] for c in cells})
    cols = list(COLUMNS)
    out = [
        f"Behaviour distribution from the fixed start, {'/'.join(map(str, runs))} runs per "
        f"cell, mean ± std (ddof 1) over seeds {', '.join(map(str, seeds))} (%).",
        "",
        "| Method | " + " | ".join(cols) + " | paper: Move-Door / Button-On / Switch-On / None |",
        "|---" * (len(cols) + 2) + "|",
    ]
    for m, row in rows.items():
        ent = [f"{row[c]['mean']:.1f} ± {row[c]['std']:.1f}" for c in cols]
        paper = PAPER_TABLE_II.get(m)
        ptxt = " / ".join(f"{a:.1f} ± {b:.1f}" for a, b in paper) if paper else "–"
        out.append(f"| {method_label(m)} | " + " | ".join(ent) + f" | {ptxt} |")
    pooled = sorted({row[cols[0]]["runs"] for row in rows.values()})
    out += [
        "",
        f"Pooled over the seeds ({'/'.join(map(str, pooled))} runs per method): rate % "
        "[Wilson 95% interval].",
        "",
        "| Method | " + " | ".join(cols) + " |",
        "|---" * (len(cols) + 1) + "|",
    ]
    for m, row in rows.items():
        ent = []
        for c in cols:
            r = row[c]
            lo, hi = (100 * v for v in r["ci95"])
            ent.append(f"{100 * r['count'] / r['runs']:.1f} [{lo:.1f}, {hi:.1f}]")
        out.append(f"| {method_label(m)} | " + " | ".join(ent) + " |")
    return "\n".join(out) + "\n"


OUTCOME_COLORS = {
    "move_slider_left": "tab:blue",
    "move_slider_right": "tab:cyan",
    "open_drawer": "tab:green",
    "close_drawer": "tab:olive",
    "turn_on_lightbulb": "gold",
    "turn_off_lightbulb": "tab:brown",
    "turn_on_led": "tab:red",
    "turn_off_led": "tab:pink",
    "none": "0.6",
}


def plot_fig3(out: Path, cells: list[dict], methods: tuple[str, ...], seed: int) -> Path:
    """Fig. 3: the TCP paths of seed ``seed``'s runs of each method projected on the
    tabletop (x, y), coloured by outcome; the start and the landmarks marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ldmg.benchmarks.calvin.sim.env import CalvinTableEnv
    from ldmg.benchmarks.calvin.sim.tasks import OUTCOMES

    env = CalvinTableEnv()
    env.reset()
    marks = env.landmarks()
    start = env.robot_obs()[:3]
    env.close()
    n = len(methods)
    ncol = min(n, 3)
    nrow = -(-n // ncol)
    fig, axes = plt.subplots(
        nrow, ncol, figsize=(3.4 * ncol, 3.3 * nrow + 0.5), sharex=True, sharey=True, squeeze=False
    )
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    for ax, m in zip(axes.ravel(), methods, strict=False):
        f = Path(out) / "paths" / f"{m}_seed{seed}.npz"
        if not f.exists():
            ax.set_title(f"{method_label(m)} (missing)")
            continue
        z = np.load(f)
        outcomes = z["outcomes"]
        runs = sorted(k for k in z.files if k.startswith("run"))
        for k in runs:
            o = int(outcomes[int(k[3:])])
            name = OUTCOMES[o] if o >= 0 else "none"
            p = z[k].astype(np.float32) / 1000.0  # stored in mm
            ax.plot(p[:, 0], p[:, 1], color=OUTCOME_COLORS[name], lw=0.8, alpha=0.7)
        for name, pos in marks.items():
            ax.plot(pos[0], pos[1], "k^", ms=6)
            ax.annotate(
                name.replace("_", " "),
                pos[:2],
                fontsize=6,
                xytext=(3, 3),
                textcoords="offset points",
            )
        ax.plot(start[0], start[1], "ko", ms=5)
        c = next((c for c in cells if c["method"] == m and c["seed"] == seed), None)
        rate = ""
        if c is not None:
            door = c["counts"].get("move_slider_left", 0) + c["counts"].get("move_slider_right", 0)
            rate = f"\ndoor {door}/{c['runs']}"
        ax.set_title(f"{method_label(m)}{rate}", fontsize=9)
        ax.set_aspect("equal")
    for ax in axes[-1]:
        ax.set_xlabel("x (m)")
    for ax in axes[:, 0]:
        ax.set_ylabel("y (m)")
    handles = [
        plt.Line2D([], [], color=OUTCOME_COLORS[o], label=o)
        for o in OUTCOMES
        if any(c["counts"].get(o, 0) for c in cells if c["seed"] == seed and c["method"] in methods)
    ]
    fig.legend(
        handles=handles,
        loc="lower center",
        ncol=min(5, max(1, len(handles))),
        fontsize=7,
        frameon=False,
    )
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    path = Path(out) / "fig3.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run_eval(cfg: EvalConfig) -> dict[str, Any]:
    """Run (or resume) every cell of ``cfg``; write results.json, table.md and fig3.png."""
    out = Path(cfg.out)
    cells = cells_of(cfg)  # checks the checkpoints before anything is written
    _check_models(cfg.paths())
    out.mkdir(parents=True, exist_ok=True)
    t0, c0 = time.perf_counter(), time.process_time()
    load0 = os.getloadavg()

    def on_done(cell: Cell, result: dict) -> None:
        if cfg.progress:
            counts = ", ".join(f"{k} {v}" for k, v in result["counts"].items() if v)
            print(f"{cell.key}: {counts} ({result['wall_s']:.0f} s)", flush=True)

    done, complete = run_cells(cells, None, out, shard=parse_shard(cfg.shard), on_done=on_done)
    summary = {
        "wall_s_this_call": round(time.perf_counter() - t0, 1),
        "cpu_s_this_call": round(time.process_time() - c0, 1),
        "loadavg_start": [round(x, 2) for x in load0],
        "loadavg_end": [round(x, 2) for x in os.getloadavg()],
        "cores": os.cpu_count(),
    }
    config = {
        "benchmark": "calvin",
        "layout": "fixed_start",
        "target": "move door (move_slider_left / move_slider_right)",
        "avoid": ["turn_on_lightbulb", "turn_on_led"],
        **{
            k: v
            for k, v in dataclasses.asdict(cfg).items()
            if k not in ("out", "policy", "dynamics", "sets", "encoder")
        },
        "models": {k: {"path": _portable(v), "sha256": _sha256(v)} for k, v in cfg.paths().items()},
        "environment": environment_info(),
        "timing": summary,
    }
    config = json.loads(json.dumps(config, default=str))
    write_results(out / "results.json", config, done)
    if complete:
        head = f"phi = {cfg.phi}" + (" (the image encoder)" if cfg.phi == "image" else "")
        (out / "table.md").write_text(f"{head}.\n\n" + format_table_ii(done, cfg.methods))
        if cfg.figure:
            plot_fig3(out, done, cfg.methods, cfg.seeds[0])
    return {"complete": complete, "cells": len(done), **summary}


PROG = "ldmg calvin eval"


def parse(argv: list[str], prog: str = PROG) -> EvalConfig | ReproduceConfig:
    """``ldmg calvin eval``'s (or, with ``prog`` ending in reproduce, ``reproduce``'s)
    options."""
    argv = legacy_argv(argv, {}, ("--methods", "--seeds"))
    if prog.endswith("reproduce"):
        return parse_typed(ReproduceConfig, argv, prog)
    return parse_typed(EvalConfig, argv, prog)


def run(cfg: EvalConfig | ReproduceConfig) -> int:
    if isinstance(cfg, ReproduceConfig):
        cfg = EvalConfig(out=cfg.out, threads=cfg.threads, shard=cfg.shard, progress=cfg.progress)
    res = run_eval(cfg)
    if not res["complete"]:
        if cfg.shard != "0/1":  # another shard finishes the rest
            print(json.dumps(res))
            return 0
        raise CliError(f"{cfg.out}: only {res['cells']} cells finished")
    print((Path(cfg.out) / "table.md").read_text())
    print(json.dumps(res))
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg calvin eval``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
