"""CubeTouch figures (matplotlib ``Figure`` objects on an Agg canvas; never pyplot, never a
backend switch). One module per kind:

- :mod:`~ldmg.benchmarks.cubetouch.figures.arena`: the one drawer of the arena, cubes, agent, start
  regions
  and paths, with the one colour table (used by ``ldmg cubes show`` and the training report too).
- :mod:`~ldmg.benchmarks.cubetouch.figures.fields`: :func:`plot_fig2`, Fig. 2, guidance fields +
  rollouts.
- :mod:`~ldmg.benchmarks.cubetouch.figures.vectors`: :func:`plot_vector_geometry`, Fig. 1 (right).
- :mod:`~ldmg.benchmarks.cubetouch.figures.cancellation`: :func:`plot_cancellation` per DDIM level,
  with
  :func:`load_diagnostics` and :func:`toward_shares`.
- :mod:`~ldmg.benchmarks.cubetouch.figures.gifs`: :func:`write_rollout_gif`.
- :mod:`~ldmg.benchmarks.cubetouch.figures.driver`: :func:`make_figures`, all of them, as ``ldmg
  reproduce``
  calls it (it runs what is missing; the plot modules only draw).

``docs/figures.md`` says exactly how each figure is computed. The public names load their
module on first use, so ``from ldmg.benchmarks.cubetouch.figures import arena`` (``ldmg cubes
show``) does
not
import the evaluation (the harness, pymunk).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ldmg.benchmarks.cubetouch.figures.cancellation import (
        load_diagnostics,
        plot_cancellation,
        toward_shares,
    )
    from ldmg.benchmarks.cubetouch.figures.driver import make_figures
    from ldmg.benchmarks.cubetouch.figures.fields import plot_fig2
    from ldmg.benchmarks.cubetouch.figures.gifs import episode_start, write_rollout_gif
    from ldmg.benchmarks.cubetouch.figures.vectors import plot_vector_geometry

_HOME = {
    "episode_start": "gifs",
    "load_diagnostics": "cancellation",
    "make_figures": "driver",
    "plot_cancellation": "cancellation",
    "plot_fig2": "fields",
    "plot_vector_geometry": "vectors",
    "toward_shares": "cancellation",
    "write_rollout_gif": "gifs",
}

__all__ = [
    "episode_start",
    "load_diagnostics",
    "make_figures",
    "plot_cancellation",
    "plot_fig2",
    "plot_vector_geometry",
    "toward_shares",
    "write_rollout_gif",
]


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
