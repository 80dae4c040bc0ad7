"""The geometry studies' figures: arrival rate against the oracle's perturbation, and the
learned scorers' normal angles per noise level (``ldmg.studies.sensitivity``).

Both take the studies' JSON (cell dicts, the angle summary) and return a ``Figure`` on its own
Agg canvas (:func:`~ldmg.benchmarks.cubetouch.figures.common.new_figure`: no pyplot, no backend
switch).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from matplotlib.figure import Figure

from ldmg.benchmarks.cubetouch.figures.common import METHOD_COLOURS, new_figure
from ldmg.harness.results import method_label

__all__ = ["MODEL_COLOURS", "perturbation_of", "plot_angles", "plot_sensitivity"]

# Line colours of the learned scorers (not the methods' or the cubes' colours).
MODEL_COLOURS = {"classifier": "#e6ab02", "state": "#66a61e", "image": "#1f78b4"}
AXES = {
    "angle": ("angle_deg", "rotation theta of every n_j (degrees)", "d_j exact"),
    "noise": (
        "dist_log_sigma",
        "sigma of the log-normal factor on every d_j",
        "n_j exact",
    ),
}


def perturbation_of(cell: Mapping[str, Any]) -> tuple[float, float]:
    """(angle_deg, dist_log_sigma) of a sweep cell (0, 0 without a perturbation)."""
    p = (cell.get("spec") or {}).get("perturb") or {}
    return float(p.get("angle_deg", 0.0)), float(p.get("dist_log_sigma", 0.0))


def _rate(cell: Mapping[str, Any]) -> tuple[float, float, float]:
    t = cell["target"]
    lo, hi = cell["ci95"][t]
    return 100 * cell["rates"][t], 100 * lo, 100 * hi


def plot_sensitivity(
    cells: Sequence[Mapping[str, Any]],
    axis: str,
    layouts: Sequence[str],
    methods: Sequence[str],
    flat: Sequence[str] = ("none", "positive"),
    markers: Mapping[str, float] | None = None,
) -> Figure:
    """Arrival rate at the target (%) with its Wilson 95% band against the perturbation, one
    panel per layout, one curve per method.

    axis: "angle" (theta, cells with dist_log_sigma = 0) or "noise" (sigma, cells with
    angle_deg = 0). flat: methods that read no obstacle geometry, drawn from their one
    cell as a dashed level line with its band. markers: label -> angle (degrees), drawn as
    vertical dotted lines on the "angle" figure (where each learned scorer sits).
    """
    if axis not in AXES:
        raise ValueError(f"axis must be one of {tuple(AXES)}, got {axis!r}")
    _, xlabel, fixed = AXES[axis]
    fig = new_figure(figsize=(4.6 * len(layouts), 3.9), dpi=130)
    axes = fig.subplots(1, len(layouts), squeeze=False)[0]
    runs = sorted({int(c["runs"]) for c in cells})
    for ax, lay in zip(axes, layouts, strict=True):
        xs_all: list[float] = []
        mine = [c for c in cells if c["layout"] == lay]
        for c in mine:
            a, s = perturbation_of(c)
            if (s if axis == "angle" else a) == 0:
                xs_all.append(a if axis == "angle" else s)
        x_lo, x_hi = (min(xs_all), max(xs_all)) if xs_all else (0.0, 1.0)
        for m in methods:
            colour = METHOD_COLOURS.get(m)
            rows = []
            for c in mine:
                if c["method"] != m:
                    continue
                a, s = perturbation_of(c)
                other = s if axis == "angle" else a
                if other == 0:
                    rows.append((a if axis == "angle" else s, *_rate(c)))
            if not rows:
                continue
            rows.sort()
            if m in flat and len(rows) == 1:
                _, r, lo, hi = rows[0]
                ax.plot([x_lo, x_hi], [r, r], "--", color=colour, label=method_label(m), lw=1.2)
                ax.fill_between([x_lo, x_hi], [lo, lo], [hi, hi], color=colour, alpha=0.1, lw=0)
                continue
            x, r, lo, hi = (list(v) for v in zip(*rows, strict=True))
            (line,) = ax.plot(x, r, "o-", color=colour, label=method_label(m), ms=3.5, lw=1.4)
            ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.15, lw=0)
        if axis == "angle" and markers:
            for i, (label, angle) in enumerate(markers.items()):
                colour = MODEL_COLOURS.get(label, "#444444")
                ax.axvline(angle, color=colour, ls=":", lw=1.3)
                ax.text(
                    angle,
                    98 - 7 * i,
                    f" {label} {angle:.0f}°",
                    color=colour,
                    fontsize=7,
                    va="top",
                    ha="left",
                )
        ax.set_xlabel(xlabel)
        ax.set_ylabel("arrival at the target (%)")
        ax.set_ylim(-2, 102)
        ax.set_title(f"{lay} ({fixed})", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower left")
    what = "normals rotated" if axis == "angle" else "distances scaled"
    fig.suptitle(
        f"Oracle scorer, {what}\narrival with Wilson 95% bands "
        f"({', '.join(map(str, runs))} runs per point)",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def plot_angles(summary: Mapping[str, Any], which: str = "all") -> Figure:
    """The angle between each learned scorer's n_j and the oracle's against the noise level
    k: the median and the 25-75% and 10-90% bands, one panel per layout and one for all of
    them pooled. ``summary``: the ``"models"`` entry of angles.json; which: "all" obstacles
    or the "nearest" one (by the oracle's d_j)."""
    if which not in ("all", "nearest"):
        raise ValueError(f"which must be all or nearest, got {which!r}")
    models = list(summary)
    groups: list[str] = []
    for m in models:
        for g in summary[m]["per_layout"]:
            if g not in groups:
                groups.append(g)
    groups.append("pooled")
    fig = new_figure(figsize=(4.2 * len(groups), 3.6), dpi=130)
    axes = fig.subplots(1, len(groups), squeeze=False)[0]
    for ax, g in zip(axes, groups, strict=True):
        for m in models:
            per_k = summary[m]["pooled"] if g == "pooled" else summary[m]["per_layout"].get(g)
            if not per_k:
                continue
            ks = sorted(per_k, key=int)
            q = [per_k[k][which]["q"] for k in ks]
            ok = [i for i, v in enumerate(q) if v]
            if not ok:
                continue
            k = [int(ks[i]) for i in ok]
            colour = MODEL_COLOURS.get(m)
            col = [[q[i][j] for i in ok] for j in range(5)]  # 10, 25, 50, 75, 90
            (line,) = ax.plot(k, col[2], "o-", color=colour, label=m, ms=3, lw=1.4)
            ax.fill_between(k, col[1], col[3], color=line.get_color(), alpha=0.25, lw=0)
            ax.fill_between(k, col[0], col[4], color=line.get_color(), alpha=0.1, lw=0)
        ax.set_xlabel("noise level k")
        ax.set_ylabel("angle to the oracle's n_j (degrees)")
        ax.set_ylim(0, 180)
        ax.set_yticks(range(0, 181, 30))
        ax.invert_xaxis()  # denoising runs from noisy (left) to clean (right)
        ax.set_title(g, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    what = "every obstacle" if which == "all" else "the nearest obstacle (oracle's d_j)"
    fig.suptitle(
        f"Learned n_j against the oracle's, {what}\nmedian, 25-75% and 10-90%", fontsize=10
    )
    fig.tight_layout()
    return fig
