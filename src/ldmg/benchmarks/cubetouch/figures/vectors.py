"""Fig. 1 (right): the rules' vectors at one point, in the plane span(f, f-).

The vectors come from :func:`ldmg.benchmarks.cubetouch.evaluation.field.geometry_vectors` or
:func:`~ldmg.benchmarks.cubetouch.evaluation.field.analytic_geometry`; this module only draws them.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes

from ldmg.benchmarks.cubetouch.evaluation.field import GeometryVectors
from ldmg.benchmarks.cubetouch.figures.common import METHOD_COLOURS, new_figure, save_figure

__all__ = ["plot_vector_geometry"]


def _arrow(
    ax: Axes,
    v: np.ndarray,
    colour: str,
    label: str,
    tip: str = "",
    lw: float = 2.0,
    ls: str = "-",
) -> None:
    """An arrow from the origin to ``v`` with a legend entry and an optional tip label."""
    if tip:
        n = float(np.linalg.norm(v)) or 1.0
        off = v / n * 0.07
        ax.text(float(v[0] + off[0]), float(v[1] + off[1]), tip, color=colour, fontsize=8,
                ha="center", va="center", zorder=6)  # fmt: skip
    ax.annotate(
        "",
        xy=(float(v[0]), float(v[1])),
        xytext=(0.0, 0.0),
        arrowprops={"arrowstyle": "-|>", "color": colour, "lw": lw, "ls": ls, "shrinkA": 0,
                    "shrinkB": 0, "mutation_scale": 12},
        zorder=4,
    )  # fmt: skip
    ax.plot([], [], color=colour, lw=lw, ls=ls, label=label)


def _draw_geometry(ax: Axes, g: GeometryVectors) -> None:
    """One panel: the vectors divided by |f|, construction lines, tangent and normals."""
    scale = float(np.linalg.norm(g.f)) or 1.0
    v = {k: getattr(g, k) / scale for k in ("f", "fneg", "additive", "perp_neg", "ldmg")}
    js = g.j_star
    name = g.obstacle_names[js]
    n_star = g.normals[js]
    pts = [np.zeros(2), *v.values(), 0.7 * n_star, 0.7 * g.tangent, -0.7 * g.tangent]
    # construction lines: the parallelogram of f + f-, and Perp-Neg's added part (orthogonal to f)
    add, perp = METHOD_COLOURS["additive"], METHOD_COLOURS["perp_neg"]
    ax.plot(*np.stack([v["f"], v["additive"]]).T, color=add, lw=0.8, ls=":", zorder=2)
    ax.plot(*np.stack([v["fneg"], v["additive"]]).T, color=add, lw=0.8, ls=":", zorder=2)
    ax.plot(*np.stack([v["f"], v["perp_neg"]]).T, color=perp, lw=0.8, ls=":", zorder=2)
    # the tangent line of obstacle j* through the origin, and its normal
    t = g.tangent
    ax.plot([-0.9 * t[0], 0.9 * t[0]], [-0.9 * t[1], 0.9 * t[1]], color="0.55", lw=1.0, ls="--")
    for j, nj in enumerate(g.normals):
        if j != js:
            ax.annotate("", xy=tuple(0.5 * nj), xytext=(0, 0),
                        arrowprops={"arrowstyle": "->", "color": "0.75", "lw": 0.8})  # fmt: skip
    _arrow(ax, 0.7 * n_star, "0.35", f"n_{name}: unit normal of the nearest obstacle "
           "(points away from it)", "n", lw=1.2, ls="-.")  # fmt: skip
    _arrow(ax, v["f"], "k", "f: positive flow", "f", lw=2.4)
    _arrow(ax, v["fneg"], "#b2182b", f"f-: negative flow ({g.negatives} weights)", "f-", lw=1.8)
    _arrow(ax, v["additive"], add, "Additive: f + f-", "add")
    _arrow(ax, v["perp_neg"], perp, "Perp-Neg: f + (part of f- orthogonal to f)", "perp")
    _arrow(ax, v["ldmg"], METHOD_COLOURS["ldmg"], "LDMG: M f (product over all obstacles)", "M f")
    ax.plot([], [], color="0.55", lw=1.0, ls="--", label=f"tangent of {name} (orthogonal to n)")
    ax.plot([], [], color="0.75", lw=0.8, label="normals of the other obstacles")
    arr = np.stack(pts)
    lo, hi = arr.min(axis=0), arr.max(axis=0)
    pad = 0.15 * max(float((hi - lo).max()), 1e-6)
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.axhline(0, color="0.9", lw=0.6, zorder=0)
    ax.axvline(0, color="0.9", lw=0.6, zorder=0)
    ax.tick_params(labelsize=7)
    shares = ", ".join(
        f"{k} {100 * g.in_plane[k]:.0f}%" for k in ("ldmg", f"n_{name}") if k in g.in_plane
    )
    exact = g.dim == 2 and len(g.obstacle_names) == 1
    dists = ", ".join(f"{n} {d:.2f}" for n, d in zip(g.obstacle_names, g.dist, strict=True))
    sub = (
        "every vector exact (D = 2)"
        if exact
        else f"D = {g.dim} projected on span(f, f-); share in the plane: {shares}"
    )
    ax.set_title(
        f"{g.label}\ncos(f, f-) = {g.cos_f_fneg:.2f}; d_j: {dists}\n{sub}\n"
        "(f, f- and the three g divided by |f|; normals drawn 0.7 long)",
        fontsize=8,
    )
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.07), ncol=1, frameon=False)


def plot_vector_geometry(
    geometries: GeometryVectors | Sequence[GeometryVectors],
    path: str | os.PathLike[str] = "fig1_vector_geometry.png",
    title: str | None = None,
    dpi: int = 110,
) -> Path:
    """Fig. 1 (right): one panel per :class:`GeometryVectors` (from ``geometry_vectors`` or
    ``analytic_geometry``): f, f-, f + f-, Perp-Neg's g, LDMG's M f, the nearest obstacle's
    normal and tangent, in the plane span(f, f-). Writes a PNG and returns its path."""
    geoms = [geometries] if isinstance(geometries, GeometryVectors) else list(geometries)
    if not geoms:
        raise ValueError("no geometry to draw")
    fig = new_figure(figsize=(5.4 * len(geoms), 7.4))
    axes = fig.subplots(1, len(geoms), squeeze=False)[0]
    for ax, g in zip(axes, geoms, strict=True):
        _draw_geometry(ax, g)
    fig.suptitle(title or "Vector geometry of the three composition rules", fontsize=10)
    fig.subplots_adjust(left=0.06, right=0.97, bottom=0.27, top=0.8, wspace=0.2)
    return save_figure(fig, path, dpi)
