"""The latent dynamics model h_theta lives in :mod:`ldmg.models.dynamics` (shared with the
CALVIN benchmark); this module keeps the cubes' import path."""

from ldmg.models.dynamics import DynamicsConfig, LatentDynamics

__all__ = ["DynamicsConfig", "LatentDynamics"]
