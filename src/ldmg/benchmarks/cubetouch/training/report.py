"""Look at the trained models: the acceptance numbers and the plots of docs/training.md.

    ldmg cubes report policy [--policy DIR] --runs 200 --out
    docs/img
    ldmg cubes report classifier --data data/cubes.zarr --out
    docs/img \
        --classifier ce=DIR --classifier softmax_ce=DIR --classifier obs_only=DIR

``policy``: unguided rollouts (plain DDIM, 1 denoiser call per step, and DynaGuide's
control with M = 4 same-k repeats at s = 0) on ``random`` (touch rate and per-cube shares)
and ``cube_blockade``; writes ``policy_rollouts.json`` and ``policy_rollouts.png``.
``classifier``: accuracy, mean confidence and ECE by noise level k on held-out layouts;
writes ``classifier_by_noise.json``, ``classifier_accuracy_vs_k.png`` and
``classifier_reliability.png``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import torch
import tyro

from ldmg.benchmarks.cubetouch.figures import arena
from ldmg.benchmarks.cubetouch.figures.common import new_figure, save_figure
from ldmg.harness.cli import CliError, parse_with_config
from ldmg.models.io import default_policy_path, load_classifier, load_policy

NOISE_KS = (0, 5, 10, 15, 20, 25, 30, 40, 50, 60, 70, 80, 90, 95, 99)
PROG = "ldmg cubes report"


def _check_positive(cmd: Any, *names: str) -> None:
    for name in names:
        value = getattr(cmd, name)
        if isinstance(value, int) and value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")


@dataclass(frozen=True)
class PolicyReportCommand:
    """Unguided rollouts of the policy on random and cube_blockade (touch rate, per-cube
    shares); writes OUT/policy_rollouts.json and .png. --config FILE.json supplies any option."""

    policy: Path | None = None
    """checkpoint dir (default: the shipped one)"""
    runs: int = 200
    seed: int = 0
    substeps: tuple[int, ...] = (1, 4)
    """M of each run (the first is plotted)"""
    out: Path = Path("docs/img")
    threads: int = 1
    """torch threads"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        _check_positive(self, "runs", "threads")
        if isinstance(self.substeps, tuple) and (not self.substeps or min(self.substeps) < 1):
            raise ValueError(f"substeps must be >= 1, got {self.substeps}")


@dataclass(frozen=True)
class ClassifierReportCommand:
    """Accuracy, mean confidence and ECE by noise level k on held-out layouts; writes
    OUT/classifier_by_noise.json and two plots. --config FILE.json supplies any option."""

    classifier: Annotated[
        tuple[str, ...], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="NAME=DIR")
    ]
    """a classifier to report, as NAME=DIR (repeat)"""
    data: Path = Path("data/cubes.zarr")
    windows: int = 50_000
    """held-out windows"""
    seed: int = 4321
    out: Path = Path("docs/img")
    threads: int = 1
    """torch threads"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        _check_positive(self, "windows", "threads")
        if isinstance(self.classifier, tuple):
            if not self.classifier:
                raise ValueError("classifier must be given at least once, as NAME=DIR")
            bad = [c for c in self.classifier if "=" not in c]
            if bad:
                raise ValueError(f"classifier must be NAME=DIR, got {bad}")


REPORTS = {"policy": PolicyReportCommand, "classifier": ClassifierReportCommand}


def parse(argv: list[str], prog: str = PROG) -> PolicyReportCommand | ClassifierReportCommand:
    """``policy`` or ``classifier`` (the first word) and its options."""
    if not argv or argv[0] in ("-h", "--help"):
        print(f"usage: {prog} {{policy,classifier}} [--help] [FLAGS]\n\n{__doc__}")
        raise SystemExit(0 if argv else 2)
    if argv[0] not in REPORTS:
        raise CliError(f"choose policy or classifier, got {argv[0]!r}")
    cls = REPORTS[argv[0]]
    base = cls() if cls is PolicyReportCommand else cls(tyro.MISSING)
    return parse_with_config(cls, argv[1:], f"{prog} {argv[0]}", base)


# -- policy -----------------------------------------------------------------------------
def start_states(layout: str, runs: int, seed: int) -> list[dict]:
    """The start states ``run_cell`` uses for episodes 0..runs-1 of a cell with ``seed``."""
    from ldmg.benchmarks.cubetouch.evaluation.rollout import episode_seed
    from ldmg.benchmarks.cubetouch.sim.env import CubeTouchEnv

    env = CubeTouchEnv("state", layout)
    out = []
    for i in range(runs):
        env.reset(seed=episode_seed(seed, i))
        out.append(env.get_full_state())
    return out


def policy_rollouts(policy: Any, runs: int, seed: int, substeps: int) -> dict[str, Any]:
    from ldmg.benchmarks.cubetouch.evaluation.rollout import EvalSettings, run_cell

    settings = EvalSettings(substeps=substeps, horizon=400)
    result: dict[str, Any] = {"substeps": substeps, "horizon": 400, "cells": {}}
    for layout in ("random", "cube_blockade"):
        t0 = time.perf_counter()
        res = run_cell(policy, None, layout, "none", runs, seed, settings, record_trajectories=True)
        d = res.to_dict()
        d["touch_rate"] = 1.0 - d["rates"]["none"]
        d["wall_s"] = time.perf_counter() - t0
        d["trajectories"] = res.trajectories
        d["outcomes"] = res.outcomes.tolist()
        result["cells"][layout] = d
    return result


def plot_rollouts(result: dict, seed: int, path: Path, n_random: int = 8) -> None:
    """Unguided rollouts: cube_blockade's over its draws (coloured by outcome) and
    ``n_random`` random-layout episodes, one panel each."""
    cells = result["cells"]
    fig = new_figure(figsize=(12, 6.2))
    grid = fig.add_gridspec(2, 6)
    # cube_blockade: all rollouts over the nominal layout's draws, coloured by outcome
    ax = fig.add_subplot(grid[:, :2])
    blk = cells["cube_blockade"]
    states = start_states("cube_blockade", len(blk["outcomes"]), seed)
    for s in states[:12]:
        arena.draw_state(ax, s["agent_pos"], s["cube_pos"], s["cube_angle"], alpha=0.08)
    arena.draw_trajectories(ax, blk["trajectories"], blk["outcomes"], lw=0.7, alpha=0.6)
    rates = ", ".join(f"{k} {100 * v:.0f}%" for k, v in blk["rates"].items())
    arena.style_arena(ax, f"cube_blockade, {blk['runs']} unguided rollouts\n{rates}")
    # random: one panel per episode (each has its own layout)
    rnd = cells["random"]
    states = start_states("random", n_random, seed)
    for i in range(n_random):
        ax = fig.add_subplot(grid[i // 4, 2 + i % 4])
        s = states[i]
        arena.draw_state(ax, s["agent_pos"], s["cube_pos"], s["cube_angle"], alpha=0.9)
        arena.draw_path(ax, rnd["trajectories"][i], "k", lw=1.0, dots=1.5)
        arena.style_arena(ax, f"random #{i}: {arena.outcome_name(rnd['outcomes'][i])}")
    rates = ", ".join(f"{k} {100 * v:.0f}%" for k, v in rnd["rates"].items())
    fig.suptitle(
        f"Base policy, no guidance (plain DDIM, 10 steps). random layouts over {rnd['runs']} "
        f"episodes: {rates}",
        fontsize=9,
    )
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def policy_main(args: PolicyReportCommand) -> int:
    torch.set_num_threads(args.threads)
    policy = load_policy(args.policy or default_policy_path())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"policy": policy.checkpoint, "runs": args.runs, "seed": args.seed}
    for substeps in args.substeps:
        res = policy_rollouts(policy, args.runs, args.seed, substeps)
        if substeps == args.substeps[0]:
            plot_rollouts(res, args.seed, out / "policy_rollouts.png")
        for cell in res["cells"].values():
            cell.pop("trajectories")
        summary[f"substeps_{substeps}"] = res
        for layout, cell in res["cells"].items():
            rates = ", ".join(f"{k} {100 * v:.1f}%" for k, v in cell["rates"].items())
            print(f"M={substeps} {layout}: touch {100 * cell['touch_rate']:.1f}% | {rates}")
    (out / "policy_rollouts.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return 0


# -- classifier -------------------------------------------------------------------------
def classifier_main(args: ClassifierReportCommand) -> int:
    from ldmg.benchmarks.cubetouch.data.store import load_split
    from ldmg.training.data import fixed_indices, to_batch
    from ldmg.training.metrics import metrics_by_noise

    torch.set_num_threads(args.threads)
    models = {}
    for spec in args.classifier:
        name, _, path = spec.partition("=")
        models[name] = load_classifier(path)
    first = next(iter(models.values()))
    tc = first.checkpoint["extra"].get("train_config", {})
    split = load_split(
        args.data, tc.get("val_fraction", 0.1), tc.get("split_seed", 0), 2, first.config.horizon
    )
    idx = fixed_indices(len(split.val), args.windows, args.seed)
    val = to_batch(split.val.gather(idx))
    result: dict[str, Any] = {"windows": len(idx), "split": split.info, "models": {}}
    for name, clf in models.items():
        t0 = time.perf_counter()
        res = metrics_by_noise(clf, val["obs"], val["action"], val["label"], NOISE_KS, args.seed)
        result["models"][name] = {"checkpoint": clf.checkpoint, "by_k": res}
        k0, k99 = res[0], res[99]
        print(
            f"{name}: acc k=0 {100 * k0['acc']:.1f}% (conf {k0['mean_conf']:.3f}, ECE "
            f"{k0['ece']:.3f}); k=99 {100 * k99['acc']:.1f}% (conf {k99['mean_conf']:.3f}) "
            f"[{time.perf_counter() - t0:.1f} s]"
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "classifier_by_noise.json").write_text(json.dumps(result, indent=2, default=str) + "\n")
    plot_classifier(result, out)
    return 0


def plot_classifier(result: dict, out: Path) -> None:
    """Accuracy, confidence and ECE against k, and reliability diagrams at four k."""
    fig = new_figure(figsize=(10, 3.8))
    axes = fig.subplots(1, 2)
    styles = {"ce": "C0", "softmax_ce": "C3", "obs_only": "0.4"}
    for name, m in result["models"].items():
        ks = sorted(int(k) for k in m["by_k"])
        acc = [m["by_k"][k]["acc"] for k in ks]
        conf = [m["by_k"][k]["mean_conf"] for k in ks]
        c = styles.get(name)
        ls = "--" if name == "obs_only" else "-"
        axes[0].plot(ks, acc, ls, color=c, marker="o", ms=3, label=f"{name} accuracy")
        axes[0].plot(ks, conf, ":", color=c, marker="x", ms=3, label=f"{name} mean confidence")
        ece = [m["by_k"][k]["ece"] for k in ks]
        axes[1].plot(ks, ece, ls, color=c, marker="o", ms=3, label=name)
    axes[0].axhline(0.25, color="0.7", lw=0.8)
    axes[0].set_xlabel("noise level k (0 clean, 99 pure noise)")
    axes[0].set_ylabel("held-out layouts")
    axes[0].set_ylim(0, 1.02)
    axes[0].legend(fontsize=7)
    axes[0].set_title(f"Accuracy and confidence vs k ({result['windows']} windows)", fontsize=9)
    axes[1].set_xlabel("noise level k")
    axes[1].set_ylabel("ECE (10 bins)")
    axes[1].legend(fontsize=7)
    axes[1].set_title("Expected calibration error vs k", fontsize=9)
    fig.tight_layout()
    save_figure(fig, out / "classifier_accuracy_vs_k.png", dpi=110)

    show_ks = (0, 30, 60, 90)
    names = [n for n in result["models"] if n != "obs_only"]
    fig = new_figure(figsize=(11, 2.8 * len(names)))
    axes = fig.subplots(len(names), len(show_ks), squeeze=False)
    for r, name in enumerate(names):
        for c, k in enumerate(show_ks):
            ax = axes[r, c]
            rows = [b for b in result["models"][name]["by_k"][k]["reliability"] if b["count"]]
            mid = [(b["lo"] + b["hi"]) / 2 for b in rows]
            ax.bar(mid, [b["acc"] for b in rows], width=0.09, color="C0", alpha=0.7)
            ax.plot([b["conf"] for b in rows], [b["acc"] for b in rows], "k.", ms=4)
            ax.plot([0, 1], [0, 1], color="0.6", lw=0.8)
            ax.set_xlim(0, 1)
            ax.set_ylim(0, 1)
            ece = result["models"][name]["by_k"][k]["ece"]
            ax.set_title(f"{name}, k={k}: ECE {ece:.3f}", fontsize=8)
            ax.set_xlabel("confidence", fontsize=7)
            ax.set_ylabel("accuracy", fontsize=7)
            ax.tick_params(labelsize=6)
    fig.tight_layout()
    save_figure(fig, out / "classifier_reliability.png", dpi=110)


def run(args: PolicyReportCommand | ClassifierReportCommand) -> int:
    return policy_main(args) if isinstance(args, PolicyReportCommand) else classifier_main(args)


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg cubes report``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
