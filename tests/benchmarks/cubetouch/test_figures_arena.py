"""The shared arena drawer and the backend: ``ldmg cubes show``, the training report and Fig. 2 all
draw the scene through :mod:`ldmg.benchmarks.cubetouch.figures.arena` in its one colour table, and
no
import or plot switches matplotlib's backend."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from types import SimpleNamespace

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from matplotlib.patches import Polygon

from ldmg.benchmarks.cubetouch import figures
from ldmg.benchmarks.cubetouch.evaluation.field import GuidanceField, Scene
from ldmg.benchmarks.cubetouch.evaluation.rollout import CellResult
from ldmg.benchmarks.cubetouch.figures import arena, show
from ldmg.benchmarks.cubetouch.sim.constants import CUBE_NAMES, CUBE_RGB
from ldmg.benchmarks.cubetouch.training import report as training_report

PNG = b"\x89PNG\r\n\x1a\n"


def paths(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.cumsum(rng.normal(0, 6, (15, 2)), axis=0) + 256 for _ in range(n)]


def rollout_result() -> dict:
    """A ``policy_rollouts``-shaped result with synthetic trajectories."""
    cell = {"runs": 5, "rates": {"blue": 0.8, "none": 0.2}}
    return {
        "cells": {
            "cube_blockade": {**cell, "trajectories": paths(5), "outcomes": [0, 1, 2, 3, -1]},
            "random": {**cell, "trajectories": paths(8, 1), "outcomes": [0, 1, 2, 3, -1, 0, 1, 2]},
        }
    }


def classifier_result() -> dict:
    bins = [{"lo": 0.5, "hi": 0.6, "count": 3, "acc": 0.5, "conf": 0.55}]
    level = {"acc": 0.9, "mean_conf": 0.8, "ece": 0.05, "reliability": bins}
    by_k = dict.fromkeys((0, 30, 60, 90), level)
    return {"windows": 10, "models": {"ce": {"by_k": by_k}, "obs_only": {"by_k": by_k}}}


def tiny_dataset() -> SimpleNamespace:
    """What ``plot_demo_paths`` reads of a CubeDataset: two layouts of two demos each."""
    n, t = 4, 10
    rng = np.random.default_rng(0)
    agent = (np.cumsum(rng.normal(0, 5, (n, t, 2)), axis=1) + 256).reshape(-1, 2)
    corners = np.array([[100, 100], [400, 100], [100, 400], [400, 400]], float)
    cubes = np.tile(corners, (n * t, 1, 1))
    return SimpleNamespace(
        layout_ids=np.array([0, 0, 1, 1]),
        labels=np.array([0, 3, 1, 2]),
        n_episodes=n,
        agent_pos=agent,
        cube_pos=cubes,
        cube_angle=np.zeros((n * t, 4)),
        episode_slice=lambda e: slice(e * t, (e + 1) * t),
    )


def synthetic_fields() -> dict[str, dict[str, GuidanceField]]:
    g = 6
    rng = np.random.default_rng(0)
    xs = np.linspace(27.0, 485.0, g)
    blank = np.zeros((g, g))
    row = {}
    for m in ("additive", "perp_neg", "ldmg"):
        row[m] = GuidanceField(
            scene=Scene.nominal("cube_blockade"), method=m, xs=xs, ys=xs,
            valid=np.ones((g, g), bool), magnitude=rng.uniform(0, 1, (g, g)),
            arrow=rng.normal(size=(g, g, 2)), f_norm=blank, fneg_norm=blank, cos_f_fneg=blank,
            k=50, n_noise=1, n_exec=8, negatives="logsumexp",
        )  # fmt: skip
    return {"cube_blockade": row}


def synthetic_cell(method: str) -> CellResult:
    return CellResult(
        layout="cube_blockade", method=method, runs=5, seed=0,
        outcomes=np.array([0, 1, 2, 3, -1]), steps=np.full(5, 14),
        out_of_bounds=np.zeros(5, bool), wall_s=0.0, outcome_names=CUBE_NAMES,
        trajectories=paths(5),
    )  # fmt: skip


def test_colour_table_comes_from_the_constants():
    for name, rgb in CUBE_RGB.items():
        assert arena.CUBE_FACE[name] == pytest.approx(tuple(c / 255 for c in rgb))
        assert arena.CUBE_LINE[name] == pytest.approx(
            tuple(arena.LINE_SHADE * c / 255 for c in rgb)
        )
    assert [arena.outcome_colour(i) for i in range(4)] == [arena.CUBE_LINE[n] for n in CUBE_NAMES]
    assert arena.outcome_colour(-1) == arena.outcome_colour("none") == arena.NONE_LINE
    assert arena.outcome_name(2) == "green" and arena.outcome_name(-1) == "none"


def test_show_report_and_fig2_share_the_arena_drawer(tmp_path, monkeypatch):
    """Every former copy now calls the arena's cube / frame / path drawers, and the patches
    and lines it leaves are in the arena's colours."""
    calls: dict[str, list] = {"cubes": [], "style": [], "path": []}
    draw_cubes, style, draw_path = arena.draw_cubes, arena.style_arena, arena.draw_path

    def spy_cubes(ax, *a, **kw):
        calls["cubes"].append(ax)
        draw_cubes(ax, *a, **kw)

    def spy_style(ax, *a, **kw):
        calls["style"].append(ax)
        style(ax, *a, **kw)

    def spy_path(ax, path, colour, **kw):
        calls["path"].append(colour)
        draw_path(ax, path, colour, **kw)

    monkeypatch.setattr(arena, "draw_cubes", spy_cubes)
    monkeypatch.setattr(arena, "style_arena", spy_style)
    monkeypatch.setattr(arena, "draw_path", spy_path)
    cells = [synthetic_cell(m) for m in ("additive", "perp_neg", "ldmg")]
    faces = {tuple(round(v, 6) for v in c) for c in arena.CUBE_FACE.values()}
    lines = {*arena.CUBE_LINE.values(), arena.NONE_LINE}
    jobs = {
        "show.draw_layout": lambda: show.draw_layout("diagonal", tmp_path / "a.png", draws=2),
        "show.plot_demo_paths": lambda: show.plot_demo_paths(tiny_dataset(), tmp_path / "b.png"),
        "training_report.plot_rollouts": lambda: training_report.plot_rollouts(
            rollout_result(), 0, tmp_path / "c.png"
        ),
        "figures.plot_fig2": lambda: figures.plot_fig2(
            synthetic_fields(), cells, tmp_path / "d.png", dpi=40
        ),
    }
    for who, job in jobs.items():
        for v in calls.values():
            v.clear()
        job()
        assert calls["cubes"] and calls["style"], who
        assert calls["cubes"][0] in calls["style"], who  # cubes and frame on the same axes
        for ax in calls["cubes"]:
            polys = [p for p in ax.patches if isinstance(p, Polygon)]
            assert len(polys) % 4 == 0 and polys, who
            assert {tuple(round(v, 6) for v in p.get_facecolor()[:3]) for p in polys} == faces
        if who != "show.draw_layout":  # the layout picture draws no paths
            coloured = [c for c in calls["path"] if c != "k"]
            assert coloured and {to_rgb(c) for c in coloured} <= lines, who
    for name in ("a", "b", "c", "d"):
        assert (tmp_path / f"{name}.png").read_bytes()[:8] == PNG


def test_imports_and_plots_keep_the_users_backend(tmp_path):
    """In a fresh interpreter on the svg backend: import every plotting module and draw with
    each; the backend is still svg (matplotlib.use was called inside library code before)."""
    script = textwrap.dedent(
        f"""
        import matplotlib
        matplotlib.use("svg")
        from pathlib import Path
        import numpy as np
        from ldmg.benchmarks.cubetouch import figures
        from ldmg.benchmarks.cubetouch.figures import show
        from ldmg.benchmarks.cubetouch.training import report as training_report
        from ldmg.benchmarks.cubetouch.evaluation.field import analytic_geometry
        from ldmg.studies import latent as study
        import ldmg.benchmarks.cubetouch.figures.driver, ldmg.benchmarks.cubetouch.figures.gifs
        import importlib.util
        spec = importlib.util.spec_from_file_location("t", {str(__file__)!r})
        t = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(t)  # this file's synthetic data
        assert matplotlib.get_backend() == "svg", "import"
        out = Path({str(tmp_path)!r})
        show.draw_layout("cube_blockade", out / "l.png", draws=2)
        training_report.plot_rollouts(t.rollout_result(), 0, out / "r.png")
        training_report.plot_classifier(t.classifier_result(), out)
        figures.plot_vector_geometry(analytic_geometry(), out / "g.png", dpi=40)
        figures.plot_fig2(t.synthetic_fields(), None, out / "f.png", dpi=40)
        hist = np.ones(study.HIST_BINS).tolist()
        cells = [{{"mode": "classifier", "layout": "cube_blockade", "method": "ldmg",
                  "diagnostics": {{"cos_f_n_nearest_hist": hist}}}}]
        study.plot_cos_distribution(cells, out / "cos.png")
        print("backend", matplotlib.get_backend())
        """
    )
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().endswith("backend svg")
    names = ("l.png", "r.png", "classifier_accuracy_vs_k.png", "classifier_reliability.png",
             "g.png", "f.png", "cos.png")  # fmt: skip
    for name in names:
        assert (tmp_path / name).read_bytes()[:8] == PNG, name
