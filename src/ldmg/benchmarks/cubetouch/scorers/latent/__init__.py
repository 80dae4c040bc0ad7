"""The latent-dynamics path of the 2D benchmark: the paper's own formulation.

A frozen observation encoder phi (:mod:`~ldmg.benchmarks.cubetouch.scorers.latent.encoder`: an image
autoencoder on
rendered frames, or the normalised state), a dynamics model h_theta predicting the latent of
the frame where a chunk's demonstration touches its cube (:mod:`~ldmg.models.dynamics`,
endpoint and path variants), outcome frames as guidance conditions
(:mod:`~ldmg.benchmarks.cubetouch.scorers.latent.conditions`, ``ldmg cubes conditions``), and the
scorer
factory that puts
:class:`ldmg.scorers.LatentDynamicsScorer` into the benchmark's rollouts
(:mod:`~ldmg.benchmarks.cubetouch.scorers.latent.scorer`,
:mod:`~ldmg.benchmarks.cubetouch.scorers.latent.options`). Training:
``ldmg cubes train-latent``. See ``docs/latent.md``.
"""

from ldmg.benchmarks.cubetouch.scorers.latent.conditions import ConditionSet, build_conditions
from ldmg.benchmarks.cubetouch.scorers.latent.encoder import EncoderConfig, ObservationEncoder
from ldmg.benchmarks.cubetouch.scorers.latent.io import (
    load_dynamics,
    load_encoder,
    load_latent_models,
)
from ldmg.benchmarks.cubetouch.scorers.latent.scorer import LatentScorerFactory
from ldmg.models.dynamics import DynamicsConfig, LatentDynamics

__all__ = [
    "ConditionSet",
    "DynamicsConfig",
    "EncoderConfig",
    "LatentDynamics",
    "LatentScorerFactory",
    "ObservationEncoder",
    "build_conditions",
    "load_dynamics",
    "load_encoder",
    "load_latent_models",
]
