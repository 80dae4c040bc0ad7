"""Geometry diagnostics of a cell: what the guidance field did along its rollouts.

:func:`summarize_diagnostics` turns ``run_cell(collect_diagnostics=True)``'s per-denoiser-call
arrays into the small JSON summary the tables print: the distribution of cos(f, n_nearest)
(f the attractive flow, n_j = grad d_j / |grad d_j| pointing away from obstacle j), the share
of calls where f points toward the nearest obstacle, and the distribution of cos(f, f-).
"""

from __future__ import annotations

from typing import Any

import numpy as np

HIST_BINS = 40  # over cos in [-1, 1]


def summarize_diagnostics(diag: dict[str, np.ndarray] | None) -> dict[str, Any] | None:
    """Per-call diagnostics of a cell -> a small JSON summary.

    Rows are (denoiser call, sample) pairs. The nearest obstacle of a row is the one with the
    smallest d_j; ``cos_f_n_nearest`` is cos(f, n_j) for it, where n_j = grad d_j / |grad d_j|
    points away from obstacle j, so a negative cosine means f pushes toward that obstacle.
    """
    if not diag:
        return None
    dist, cos_fn = np.asarray(diag["dist"]), np.asarray(diag["cos_f_n"])
    near = np.argmin(dist, axis=1)
    c = cos_fn[np.arange(len(near)), near]
    cff = np.asarray(diag["cos_f_fneg"])
    ratio = np.asarray(diag["fneg_norm"]) / np.maximum(np.asarray(diag["f_norm"]), 1e-30)
    edges = np.linspace(-1.0, 1.0, HIST_BINS + 1)

    def hist(v: np.ndarray) -> list[int]:
        v = v[np.isfinite(v)]
        return np.histogram(np.clip(v, -1, 1), bins=edges)[0].astype(int).tolist()

    def q(v: np.ndarray) -> list[float]:
        v = v[np.isfinite(v)]
        return (
            [round(float(x), 4) for x in np.percentile(v, [10, 25, 50, 75, 90])] if v.size else []
        )

    fin = np.isfinite(c)
    return {
        "rows": len(c),
        "hist_edges": [-1.0, 1.0, HIST_BINS],
        "cos_f_n_nearest_hist": hist(c),
        "cos_f_n_nearest_q": q(c),
        "toward_nearest_share": float((c[fin] < 0).mean()) if fin.any() else None,
        "cos_f_fneg_hist": hist(cff),
        "cos_f_fneg_q": q(cff),
        "opposed_share": float((cff[np.isfinite(cff)] < -0.5).mean()) if cff.size else None,
        "fneg_over_f_q": q(ratio),
    }


def format_geometry(summary: dict[str, Any] | None) -> str:
    """``median cos(f, n_near) / % of calls toward the nearest obstacle / % with
    cos(f, f-) < -0.5`` of a summary, or "–" without one."""
    if not summary or not summary.get("cos_f_n_nearest_q"):
        return "–"
    toward = summary.get("toward_nearest_share")
    opposed = summary.get("opposed_share")
    return (
        f"{summary['cos_f_n_nearest_q'][2]:+.2f} / "
        f"{'–' if toward is None else f'{100 * toward:.0f}%'} / "
        f"{'–' if opposed is None else f'{100 * opposed:.0f}%'}"
    )
