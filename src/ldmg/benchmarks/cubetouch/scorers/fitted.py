"""``ldmg cubes eval --policy lerobot:DIR --scorer SCORER_DIR``: a scorer fit by ``ldmg fit`` on
an exported CubeTouch LeRobotDataset, as the evaluation's scorer factory.

Per layout, the scorer's conditions are that layout's target cube and avoided cubes, by
outcome label (the export's ``outcome`` column holds the cube index: 0 blue ... 3 yellow);
a scorer whose conditions were chosen by (episode, frame) keeps them. A ``--phi image``
scorer gets each re-planning step's frames rendered from the running episodes' states by the
benchmark's renderer at the size it was fit on.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ldmg.benchmarks.cubetouch.sim.layouts import Layout
from ldmg.integrations.lerobot.scorer import FittedScorer, load_scorer


class FittedScorerFactory:
    """``factory(layout, full_states) -> FittedScorer``; ``info`` goes into results.json."""

    def __init__(self, scorer: FittedScorer) -> None:
        self.scorer = scorer
        self.info = scorer.info

    def __call__(self, layout: Layout, full_states: Sequence[dict]) -> FittedScorer:
        s = self.scorer
        if s.meta.get("conditions_by") != "frames":
            s = s.with_conditions(layout.target_index, list(layout.avoid_indices))
        if s.phi is not None:
            from ldmg.benchmarks.cubetouch.scorers.latent.scorer import stack_states
            from ldmg.benchmarks.cubetouch.sim.render import render_batch

            st = stack_states(full_states)
            size = int(s.meta["phi"]["image_size"])
            s.observe(render_batch(st["agent_pos"], st["cube_pos"], st["cube_angle"], size))
        return s


def load_fitted_factory(path: str | Path) -> FittedScorerFactory:
    """The factory of the fitted scorer in ``path``; a one-line ValueError otherwise."""
    try:
        return FittedScorerFactory(load_scorer(path))
    except (ValueError, FileNotFoundError) as err:
        raise ValueError(f"--scorer {path}: {str(err).splitlines()[0]}") from None


__all__ = ["FittedScorerFactory", "load_fitted_factory"]
