"""Fig. 2: the guidance field of Additive, Perp-Neg and LDMG (heatmap of |g|, arrows of g's
push on the executed targets) with rollout trajectories overlaid, one row per layout.

The fields are computed by :mod:`ldmg.benchmarks.cubetouch.evaluation.field`; this module only draws
them.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.axes import Axes

from ldmg.benchmarks.cubetouch.evaluation.field import FIELD_METHODS
from ldmg.benchmarks.cubetouch.figures import arena
from ldmg.benchmarks.cubetouch.figures.common import index_cells, new_figure, save_figure
from ldmg.harness.results import METHOD_LABELS

if TYPE_CHECKING:
    from ldmg.benchmarks.cubetouch.evaluation.field import GuidanceField, Scene
    from ldmg.benchmarks.cubetouch.evaluation.rollout import CellResult
    from ldmg.benchmarks.cubetouch.figures.common import CellsArg

__all__ = ["FIELD_CMAP", "plot_fig2"]

FIELD_CMAP = "Purples"


def _draw_scene(ax: Axes, scene: Scene) -> None:
    """The layout's start regions and the field's cubes (outlined, above the heatmap)."""
    arena.draw_start_regions(ax, scene.layout)
    arena.draw_cubes(ax, scene.cube_xy, scene.cube_angle, edge=0.8, zorder=5)


def _draw_trajectories(ax: Axes, cell: CellResult, max_n: int) -> str:
    """The cell's first ``max_n`` trajectories coloured by the touched cube; returns the
    counts line."""
    trajs = cell.trajectories or []
    shown = min(len(trajs), max_n)
    arena.draw_trajectories(ax, trajs[:shown], cell.outcomes[:shown], lw=0.9, alpha=0.55,
                            end_size=2.2, zorder=6)  # fmt: skip
    counts = cell.counts
    parts = [f"{k[0].upper()} {v}" for k, v in counts.items() if k != "none"]
    parts.append(f"none {counts['none']}")
    head = f"{shown} of {cell.runs} runs" if shown < cell.runs else f"{cell.runs} runs"
    return f"{head}: " + ", ".join(parts)


def _draw_field(ax: Axes, field: GuidanceField, vmax: float, stride: int = 1) -> Any:
    """Heatmap of |g| (0..vmax) and unit arrows along ``field.arrow`` at every ``stride``-th
    grid point; returns the image for the colour bar."""
    xs, ys = field.xs, field.ys
    h = 0.5 * (xs[1] - xs[0])
    mag = np.ma.masked_invalid(field.magnitude)
    im = ax.imshow(
        mag,
        extent=(xs[0] - h, xs[-1] + h, ys[-1] + h, ys[0] - h),
        origin="upper",
        cmap=FIELD_CMAP,
        vmin=0.0,
        vmax=vmax,
        interpolation="nearest",
        zorder=1,
    )
    gx, gy = np.meshgrid(xs, ys)
    a = field.arrow
    norm = np.linalg.norm(a, axis=-1)
    top = np.nanmax(norm) if np.isfinite(norm).any() else 0.0
    ok = field.valid & np.isfinite(norm) & (norm > 1e-3 * top) & (top > 0)
    sub = np.zeros_like(ok)
    off = (stride - 1) // 2
    sub[off::stride, off::stride] = True
    ok &= sub
    if ok.any():
        u = np.where(ok, a[..., 0] / np.where(ok, norm, 1.0), 0.0)
        v = np.where(ok, a[..., 1] / np.where(ok, norm, 1.0), 0.0)
        ln = 1.4 * h * stride
        ax.quiver(
            gx[ok] - 0.5 * ln * u[ok],
            gy[ok] - 0.5 * ln * v[ok],
            ln * u[ok],
            ln * v[ok],
            angles="xy",
            scale_units="xy",
            scale=1.0,
            color="k",
            edgecolor="w",
            linewidth=0.4,
            width=0.005,
            headwidth=3.5,
            headlength=4.0,
            zorder=3,
        )
    return im


def plot_fig2(
    fields: Mapping[str, Mapping[str, GuidanceField]],
    cells: CellsArg = None,
    path: str | os.PathLike[str] = "fig2_guidance_field.png",
    methods: Sequence[str] = FIELD_METHODS,
    max_trajectories: int = 50,
    trajectory_note: str | None = None,
    arrow_stride: int = 2,
    dpi: int = 110,
) -> Path:
    """Fig. 2: rows = layouts (the keys of ``fields``), columns = ``methods``.

    fields: layout -> method -> :class:`GuidanceField` (from ``guidance_fields``); cells:
    the rollouts to overlay (a CellResult per (layout, method) with ``trajectories``), or
    None. The heatmap of |g| shares one colour scale per row (0 to the row's 99th
    percentile); arrows are unit vectors along the field's ``arrow`` (its direction only),
    at every ``arrow_stride``-th grid point. Writes a PNG and returns its path.
    """
    idx = index_cells(cells)
    layouts = list(fields)
    if not layouts:
        raise ValueError("fields is empty")
    nr, nc = len(layouts), len(methods)
    fig = new_figure(figsize=(4.0 * nc + 0.7, 4.3 * nr + 1.0))
    grid = fig.add_gridspec(nr, nc + 1, width_ratios=[1.0] * nc + [0.045])
    any_f = fields[layouts[0]][methods[0]]
    for r, lay in enumerate(layouts):
        row = fields[lay]
        mags = np.concatenate([row[m].magnitude[row[m].valid] for m in methods])
        vmax = float(np.nanpercentile(mags, 99)) if mags.size else 1.0
        vmax = vmax if vmax > 0 else 1.0
        im = None
        for c, m in enumerate(methods):
            ax = fig.add_subplot(grid[r, c])
            fld = row[m]
            im = _draw_field(ax, fld, vmax, arrow_stride)
            _draw_scene(ax, fld.scene)
            cell = idx.get((lay, m))
            sub = ""
            if cell is not None and cell.trajectories:
                sub = "\n" + _draw_trajectories(ax, cell, max_trajectories)
            med = float(np.nanmedian(fld.magnitude))
            title = f"{METHOD_LABELS.get(m, m)} — {lay}  (median |g| {med:.3g}){sub}"
            arena.style_arena(ax, title, walls=False, labelsize=7, title_size=8.5)
        cax = fig.add_subplot(grid[r, nc])
        cb = fig.colorbar(im, cax=cax)
        cb.set_label("|g| (norm over the 32-d chunk, mean over noise seeds)", fontsize=7.5)
        cb.ax.tick_params(labelsize=7)
    note = trajectory_note or "trajectories: the cells' rollouts, coloured by the cube touched"
    fig.suptitle(
        f"Guidance field at DDIM level k = {any_f.k}: x_k from the policy's unguided sampler, "
        f"{any_f.n_noise} noise seed(s), negatives = {any_f.negatives}.\n"
        f"Heatmap |g|; arrows: direction of g's (x, y) averaged over the {any_f.n_exec} executed "
        f"steps (where the guidance pushes the next targets). Cubes: the field's scene "
        f"({any_f.scene.kind}).\nDotted: cube jitter ranges; dashed: agent start region; "
        f"{note}.",
        fontsize=9,
    )
    fig.subplots_adjust(left=0.04, right=0.95, bottom=0.04, top=0.84, wspace=0.14, hspace=0.3)
    return save_figure(fig, path, dpi)
