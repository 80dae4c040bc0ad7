"""``ldmg cubes eval --scorer latent``: the scorer options and the scorer factory ``ldmg cubes
eval`` uses.

:class:`ScorerOptions` holds ``--scorer`` (classifier, the default for Table I, latent or
oracle) and the latent options (``ldmg cubes eval`` generates its flags from the fields);
``build_scorer_factory(options)`` returns ``None`` for the classifier and the oracle and
otherwise a :class:`~ldmg.benchmarks.cubetouch.scorers.latent.scorer.LatentScorerFactory` to hand to
``run_cell(..., scorer_factory=...)``; its ``info`` belongs in results.json.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from ldmg.benchmarks.cubetouch.scorers.latent.conditions import ConditionSet
from ldmg.benchmarks.cubetouch.scorers.latent.io import load_latent_models
from ldmg.benchmarks.cubetouch.scorers.latent.scorer import LatentScorerFactory
from ldmg.harness.cli import CliError

SCORERS = (
    "classifier",
    "latent",
    "oracle",
)  # oracle: built by ldmg cubes eval (ldmg.benchmarks.cubetouch.scorers.oracle)


@dataclass(frozen=True)
class ScorerOptions:
    """The scorer, and the latent scorer's options (with ``--scorer latent``)."""

    scorer: str = "classifier"
    """classifier (Table I), latent (phi + h_theta, eqs. 1, 3, 4), oracle (the exact
    simulated future, ldmg.benchmarks.cubetouch.scorers.oracle), or a scorer directory
    fit by `ldmg fit` (with --policy lerobot:DIR)"""
    phi: Literal["image", "state"] = "image"
    """the latent encoder: image or state"""
    variant: Literal["endpoint", "path"] | None = None
    """h_theta predicts the final frame (endpoint, the paper; the latent default) or frames
    along it (path); for --scorer oracle: distances from the path (its default) or its
    endpoint"""
    sigma: float = 0.1
    """sigma of eq. 1 (alpha for l2); latents have E||phi||^2 = 1, outcomes of one layout lie
    about 0.2-0.9 apart in squared distance"""
    metric: Literal["squared", "l2"] = "squared"
    """||e - z||^2 / sigma (eq. 1) or ||e - z|| / sigma (DynaGuide's code)"""
    encoder: Path | None = None
    """latent encoder checkpoint directory"""
    dynamics: Path | None = None
    """latent dynamics checkpoint directory"""
    conditions: Annotated[tuple[Path, ...], tyro.conf.UseAppendAction] = ()
    """an `ldmg cubes conditions` file (repeat); layouts without one get frames built on the fly"""
    n_conditions: int = 20
    """frames per outcome built"""
    conditions_seed: int = 0

    def __post_init__(self) -> None:
        if self.scorer not in SCORERS and not self.fitted:
            raise ValueError(
                f"scorer must be one of {SCORERS} or a directory fit by `ldmg fit` "
                f"(with scorer.json), got {self.scorer!r}"
            )
        if not self.sigma > 0:
            raise ValueError(f"sigma must be > 0, got {self.sigma}")
        if isinstance(self.n_conditions, bool) or self.n_conditions < 1:
            raise ValueError(f"n_conditions must be >= 1, got {self.n_conditions}")

    @property
    def fitted(self) -> bool:
        """Whether ``scorer`` names a scorer directory fit by ``ldmg fit``."""
        return self.scorer not in SCORERS and (Path(self.scorer) / "scorer.json").is_file()


def build_scorer_factory(options: ScorerOptions) -> LatentScorerFactory | None:
    """``None`` unless ``options.scorer == "latent"``; the latent factory otherwise. Raises
    :class:`CliError` with a message when a checkpoint or conditions file is missing or
    unusable."""
    if options.scorer != "latent":
        return None
    try:
        encoder, dynamics = load_latent_models(
            options.encoder, options.dynamics, options.phi, options.variant or "endpoint"
        )
        conditions = [ConditionSet.load(p) for p in options.conditions]
    except (FileNotFoundError, ValueError) as err:
        raise CliError(f"--scorer latent: {err}") from None
    return LatentScorerFactory(
        encoder,
        dynamics,
        conditions,
        sigma=options.sigma,
        metric=options.metric,
        n_conditions=options.n_conditions,
        conditions_seed=options.conditions_seed,
    )
