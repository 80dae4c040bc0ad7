"""``make_figures``: every figure of ``ldmg cubes reproduce``. The only place here that computes:
it runs the missing rollouts (``run_cell``) and the guidance fields
(:mod:`ldmg.benchmarks.cubetouch.evaluation.field`), then hands the data to the plot modules.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ldmg.benchmarks.cubetouch.evaluation.field import (
    FIELD_METHODS,
    analytic_geometry,
    cube_names_of,
    geometry_vectors,
    guidance_fields,
    most_antiparallel,
)
from ldmg.benchmarks.cubetouch.evaluation.rollout import CellResult, EvalSettings, run_cell
from ldmg.benchmarks.cubetouch.figures.cancellation import load_diagnostics, plot_cancellation
from ldmg.benchmarks.cubetouch.figures.common import index_cells
from ldmg.benchmarks.cubetouch.figures.fields import plot_fig2
from ldmg.benchmarks.cubetouch.figures.gifs import write_rollout_gif
from ldmg.benchmarks.cubetouch.figures.vectors import plot_vector_geometry
from ldmg.benchmarks.cubetouch.sim.layouts import get_layout

if TYPE_CHECKING:
    from ldmg.benchmarks.cubetouch.figures.common import CellsArg

__all__ = ["make_figures"]


def _diag_for(
    layout: str,
    cells: dict[tuple[str, str], CellResult],
    diagnostics: dict[str, dict[str, dict[str, np.ndarray]]] | None,
) -> dict[str, dict[str, np.ndarray]]:
    """The cancellation data of ``layout``: from ``diagnostics`` if given, else the cells'."""
    if diagnostics and layout in diagnostics:
        return diagnostics[layout]
    return {m: c.diagnostics for (lay, m), c in cells.items() if lay == layout and c.diagnostics}


def make_figures(
    policy: Any,
    classifier: torch.nn.Module,
    out_dir: str | os.PathLike[str],
    layouts: Iterable[str] = ("cube_blockade", "diagonal"),
    runs: int = 8,
    seed: int = 0,
    settings: EvalSettings | None = None,
    cells: CellsArg = None,
    diagnostics: str | os.PathLike[str] | Mapping[str, Any] | None = None,
    grid: int = 24,
    k: int = 50,
    n_noise: int = 2,
    gif: bool = True,
    progress: bool = False,
    threads: int | None = 1,
    dpi: int = 110,
) -> list[Path]:
    """Write every figure into ``out_dir`` and return their paths.

    cells: CellResults the caller already has (``run_cell(..., record_trajectories=True,
    collect_diagnostics=True)``); a (layout, method) of Fig. 2 without trajectories is run
    here (``runs`` episodes, ``seed``, ``settings``), recording both. diagnostics: a
    ``diagnostics.npz`` path or mapping (see :func:`load_diagnostics`) for the
    cancellation plot; by default the cells' own. Files: fig2_guidance_field.png,
    fig1_vector_geometry.png, cancellation_<layout>.png, rollouts_<layout>.gif, and
    figures.json (how they were computed, and the wall time of each part; not returned).
    threads: torch CPU threads while it runs (restored after; None keeps the caller's). One
    is the default because on a busy 2-core machine two threads made the field ~5x slower.
    """
    prev_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        return _make_figures(
            policy, classifier, Path(out_dir), list(layouts), runs, seed,
            settings or EvalSettings(), cells, diagnostics, grid, k, n_noise, gif, progress, dpi,
        )  # fmt: skip
    finally:
        torch.set_num_threads(prev_threads)


def _make_figures(
    policy: Any,
    classifier: torch.nn.Module,
    out: Path,
    layouts: list[str],
    runs: int,
    seed: int,
    settings: EvalSettings,
    cells: CellsArg,
    diagnostics: str | os.PathLike[str] | Mapping[str, Any] | None,
    grid: int,
    k: int,
    n_noise: int,
    gif: bool,
    progress: bool,
    dpi: int,
) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    idx = index_cells(cells)
    diag = load_diagnostics(diagnostics) if diagnostics is not None else None
    layouts = [get_layout(lay).name for lay in layouts]
    timings: dict[str, float] = {}
    paths: list[Path] = []
    t_start = time.perf_counter()

    t0 = time.perf_counter()
    ran = 0
    for lay in layouts:
        for m in FIELD_METHODS:
            c = idx.get((lay, m))
            if c is None or not c.trajectories:
                idx[(lay, m)] = run_cell(
                    policy, classifier, lay, m, runs, seed, settings, progress=progress,
                    record_trajectories=True, collect_diagnostics=True,
                )  # fmt: skip
                ran += 1
    timings["rollouts"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    fields = {
        lay: guidance_fields(
            policy, classifier, lay, FIELD_METHODS, settings, grid, k, n_noise, seed
        )
        for lay in layouts
    }
    timings["fields"] = time.perf_counter() - t0

    n_traj = {idx[(lay, m)].runs for lay in layouts for m in FIELD_METHODS}
    note = (
        f"trajectories: {'/'.join(map(str, sorted(n_traj)))} rollouts per panel from the "
        "layout's jittered draws (not only this scene), coloured by the cube touched"
    )
    paths.append(
        plot_fig2(fields, idx, out / "fig2_guidance_field.png", trajectory_note=note, dpi=dpi)
    )

    # Fig. 1 right: the analytic example and the most anti-parallel real point (mean weights).
    first = fields[layouts[0]][FIELD_METHODS[0]]
    s = first.scores
    assert s is not None and first.points is not None
    i = most_antiparallel(s, "mean")
    pt = first.points[i % len(first.points)]
    real = geometry_vectors(
        s.f[i],
        s.dist[i],
        s.dist_grad[i],
        negatives="mean",
        rho=settings.rho,
        obstacle_names=cube_names_of(first.scene.layout),
        label=(
            f"this classifier, {layouts[0]}: agent at ({pt[0]:.0f}, {pt[1]:.0f}) px, k = "
            f"{first.k}\nthe grid sample with the most negative cos(f, f-) under mean weights"
        ),
    )
    paths.append(
        plot_vector_geometry(
            [analytic_geometry(settings.rho), real],
            out / "fig1_vector_geometry.png",
            title="Fig. 1 (right), rebuilt. f- uses DynaGuide's mean weights: under eq. 1's "
            "log-sum-exp a single softmax\nclassifier gives f- exactly parallel to f "
            "(sum_c p_c grad log p_c = 0), so no anti-parallel point exists in that mode",
            dpi=dpi,
        )
    )

    for lay in layouts:
        d = _diag_for(lay, idx, diag)
        if d:
            paths.append(
                plot_cancellation(
                    d,
                    out / f"cancellation_{lay}.png",
                    obstacle_names=cube_names_of(get_layout(lay)),
                    title=f"Cancellation along rollouts, {lay} (negatives = {settings.negatives}"
                    f", s = {settings.scale}, M = {settings.substeps}): every denoiser call "
                    "grouped by DDIM level k; n_j points away from obstacle j",
                    dpi=dpi,
                )
            )
    if gif:
        t1 = time.perf_counter()
        for lay in layouts:
            # cells run from explicit start states have no known cubes: no GIF for them
            with contextlib.suppress(ValueError):
                paths.append(write_rollout_gif(idx, out / f"rollouts_{lay}.gif", lay))
        timings["gif"] = time.perf_counter() - t1
    timings["total"] = time.perf_counter() - t_start
    meta = {
        "field": {"k": k, "grid": grid, "n_noise": n_noise, "seed": seed, "scene": "nominal"},
        "settings": settings.to_dict(),
        "torch_threads": torch.get_num_threads(),
        "trajectory_cells_run_here": ran,
        "runs_if_run_here": runs,
        "wall_s": {key: round(v, 2) for key, v in timings.items()},
        "files": [p.name for p in paths],
    }
    (out / "figures.json").write_text(json.dumps(meta, indent=2) + "\n")
    return paths
