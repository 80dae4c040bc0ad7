"""What every figure module shares: a backend-free Figure, saving it, and indexing cells.

Figures are ``matplotlib.figure.Figure`` objects on an Agg canvas, never pyplot's global state,
so drawing never selects or switches the user's matplotlib backend.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeAlias

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

if TYPE_CHECKING:
    from ldmg.benchmarks.cubetouch.evaluation.rollout import CellResult

    # Rollouts to draw: a sequence of cells, or a mapping (layout, method) -> cell, or none.
    CellsArg: TypeAlias = Sequence[CellResult] | Mapping[tuple[str, str], CellResult] | None

__all__ = ["METHOD_COLOURS", "index_cells", "new_figure", "save_figure"]

# Line colours of the methods (Dark2; none of them is a cube colour).
METHOD_COLOURS = {
    "positive": "#666666",
    "additive": "#d95f02",
    "perp_neg": "#7570b3",
    "ldmg": "#1b9e77",
    "ldmg_inflow": "#e7298a",
    "none": "#a6761d",
}


def new_figure(**kwargs: Any) -> Figure:
    """A ``Figure(**kwargs)`` with its own Agg canvas (no pyplot, no backend selection)."""
    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: str | os.PathLike[str], dpi: float | None = None) -> Path:
    """Write ``fig`` to ``path`` (its folder made if missing) and return the path.

    dpi: None keeps the figure's own dpi."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi="figure" if dpi is None else dpi)
    return p


def index_cells(cells: CellsArg) -> dict[tuple[str, str], CellResult]:
    """Cells keyed by (layout, method), from a sequence or a mapping (None: no cells)."""
    if cells is None:
        return {}
    if isinstance(cells, Mapping):
        return dict(cells)
    return {(c.layout, c.method): c for c in cells}
