"""Cancellation along rollouts: the sampler's per-call diagnostics grouped by DDIM level k,
one line per method (cos(f, f-), |f|, |f-|, |g|, and which way f points along each
obstacle's normal). The diagnostics come from ``run_cell(collect_diagnostics=True)`` or a
``diagnostics.npz``; this module reduces them per level and draws them.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

from ldmg.benchmarks.cubetouch.figures.common import METHOD_COLOURS, new_figure, save_figure
from ldmg.harness.results import METHOD_LABELS

__all__ = ["load_diagnostics", "plot_cancellation", "toward_shares"]


def load_diagnostics(
    src: str | os.PathLike[str] | Mapping[str, Any],
) -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """Diagnostics as layout -> method -> column -> array, from a ``diagnostics.npz`` path
    or its flat "layout/method/column" mapping (a nested mapping is returned as is)."""
    if isinstance(src, (str, os.PathLike)):
        with np.load(src) as z:
            flat: Mapping[str, Any] = {k: z[k] for k in z.files}
    else:
        flat = src
    if all(isinstance(v, Mapping) for v in flat.values()):
        return {k: dict(v) for k, v in flat.items()}  # type: ignore[misc]
    out: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for key, arr in flat.items():
        lay, method, col = key.rsplit("/", 2)
        out.setdefault(lay, {}).setdefault(method, {})[col] = np.asarray(arr)
    return out


def _per_k(k: np.ndarray, values: np.ndarray, ks: np.ndarray) -> np.ndarray:
    """(len(ks), 3): median, 25th and 75th percentile of ``values`` at each k (NaN: none)."""
    out = np.full((len(ks), 3), np.nan)
    for i, kk in enumerate(ks):
        v = values[(k == kk) & np.isfinite(values)]
        if v.size:
            out[i] = np.percentile(v, [50, 25, 75])
    return out


def _share(k: np.ndarray, flags: np.ndarray, ks: np.ndarray) -> np.ndarray:
    """(len(ks),): the share of True ``flags`` at each k (NaN: none)."""
    return np.array([flags[k == kk].mean() if (k == kk).any() else np.nan for kk in ks])


def toward_shares(
    k: np.ndarray, f_dot_n: np.ndarray, ks: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per level in ``ks``: the share of calls with f . n_j < 0 (f toward obstacle j) and the
    share of the normal component's magnitude, sum |f . n_j| over those calls / sum |f . n_j|.
    k: (R,), f_dot_n: (R,) = |f| cos(f, n_j). Returns two (len(ks),) arrays."""
    calls = _share(k, f_dot_n < 0, ks)
    mag = np.full(len(ks), np.nan)
    for i, kk in enumerate(ks):
        v = f_dot_n[k == kk]
        tot = np.abs(v).sum()
        if v.size and tot > 0:
            mag[i] = np.abs(v[v < 0]).sum() / tot
    return calls, mag


def plot_cancellation(
    diagnostics_by_method: Mapping[str, Mapping[str, np.ndarray]],
    path: str | os.PathLike[str] = "cancellation.png",
    obstacle_names: Sequence[str] = ("red", "green", "yellow"),
    title: str | None = None,
    dpi: int = 110,
) -> Path:
    """Cancellation along rollouts, per DDIM level k (x axis, denoising runs left to right)
    and method (one line each), over every denoiser call of every rollout.

    diagnostics_by_method: method -> the flat columns of ``run_cell``'s diagnostics
    (``k`` (R,), ``cos_f_fneg``, ``f_norm``, ``fneg_norm``, ``g_norm`` (R,), ``dist`` and
    ``cos_f_n`` (R, J)). Top row: cos(f, f-), |f|, |f-|, |g| (median and IQR band). Bottom
    row: the share of calls with cos(f, n_j) < 0, i.e. f pointing toward obstacle j (n_j
    points away from it; away = 1 - toward) (solid), and the share of the normal component's
    magnitude |f . n_j| = |f| |cos(f, n_j)| that points toward it (dashed), for the nearest
    obstacle (smallest d_j) and for each obstacle. Writes a PNG and returns its path.
    """
    diags = {m: d for m, d in diagnostics_by_method.items() if d is not None and len(d["k"])}
    if not diags:
        raise ValueError("no diagnostics to plot (run the cells with collect_diagnostics)")
    ks = np.unique(np.concatenate([np.asarray(d["k"]) for d in diags.values()]))[::-1]
    j = next(iter(diags.values()))["cos_f_n"].shape[1]
    names = list(obstacle_names)[:j] + [f"obstacle {i}" for i in range(len(obstacle_names), j)]
    ncol = max(4, 1 + j)
    fig = new_figure(figsize=(3.3 * ncol, 6.6))
    axes = fig.subplots(2, ncol, squeeze=False)
    top = [
        ("cos_f_fneg", "cos(f, f-)", False),
        ("f_norm", "|f|", True),
        ("fneg_norm", "|f-|", True),
        ("g_norm", "|g| (the applied guidance)", True),
    ]
    x = np.arange(len(ks))
    handles = []
    for m, d in diags.items():
        col = METHOD_COLOURS.get(m)
        k = np.asarray(d["k"])
        n_k = len(k) // max(len(ks), 1)
        lab = f"{METHOD_LABELS.get(m, m)} ({n_k} calls per k)"
        for c, (key, _, _) in enumerate(top):
            s = _per_k(k, np.asarray(d[key], np.float64), ks)
            (h,) = axes[0, c].plot(x, s[:, 0], color=col, lw=1.6, marker="o", ms=3, label=lab)
            axes[0, c].fill_between(x, s[:, 1], s[:, 2], color=col, alpha=0.18, lw=0)
        handles.append(h)
        f_dot_n = np.asarray(d["f_norm"], np.float64)[:, None] * np.asarray(
            d["cos_f_n"], np.float64
        )
        dist = np.asarray(d["dist"], np.float64)
        nearest = f_dot_n[np.arange(len(f_dot_n)), np.argmin(dist, axis=1)]
        for c, v in enumerate([nearest, *f_dot_n.T]):
            calls, mag = toward_shares(k, v, ks)
            axes[1, c].plot(x, calls, color=col, lw=1.6, marker="o", ms=3)
            axes[1, c].plot(x, mag, color=col, lw=1.1, ls="--")
    for c, (_, lab, log) in enumerate(top):
        ax = axes[0, c]
        ax.set_title(lab, fontsize=9)
        if log:
            ax.set_yscale("log")
            ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
            ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:.3g}"))
            ax.yaxis.set_minor_formatter(NullFormatter())
        else:
            ax.axhline(0, color="0.6", lw=0.7)
            ax.axhline(-1, color="0.85", lw=0.7, ls="--")
            ax.axhline(1, color="0.85", lw=0.7, ls="--")
            ax.set_ylim(-1.05, 1.05)
    bottom = ["the nearest obstacle (smallest d_j)", *names]
    axes[0, 0].set_ylabel("median, IQR band", fontsize=7.5)
    for r in (0, 1):
        for c in range(ncol):
            ax = axes[r, c]
            if c >= (len(top) if r == 0 else len(bottom)):
                ax.set_visible(False)
                continue
            ax.set_xticks(x)
            ax.set_xticklabels([str(int(kk)) for kk in ks], fontsize=7)
            ax.tick_params(labelsize=7)
            ax.set_xlabel("DDIM level k (denoising runs left to right)", fontsize=7.5)
    for c, name in enumerate(bottom):
        ax = axes[1, c]
        ax.set_title(f"f toward {name}", fontsize=9)
        ax.set_ylabel("share with cos(f, n_j) < 0", fontsize=7.5)
        ax.set_ylim(-0.03, 1.03)
        ax.axhline(0.5, color="0.8", lw=0.7, ls="--")
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.955), ncol=len(handles),
               fontsize=8, frameon=False)  # fmt: skip
    fig.text(0.5, 0.905, "top: median and IQR band over calls; bottom: n_j points away from "
             "obstacle j, so cos(f, n_j) < 0 means f points toward it (away = 1 − toward); solid: "
             "share of calls, dashed: share of the normal component's magnitude |f . n_j|",
             ha="center", fontsize=8)  # fmt: skip
    fig.suptitle(
        title or "Cancellation along rollouts: every denoiser call, grouped by DDIM level k",
        fontsize=10,
    )
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.08, top=0.85, wspace=0.25, hspace=0.38)
    return save_figure(fig, path, dpi)
