"""ldmg: steer a pretrained diffusion policy at inference time.

The core (``ldmg.guidance``, ``ldmg.scorers``, ``ldmg.sampler``, ``ldmg.schedule``)
needs only torch and diffusers. The CubeTouch benchmark lives in ``ldmg.cubes`` and
needs the ``bench`` extra; its gymnasium id ``ldmg/CubeTouch-v0`` is registered here
when gymnasium is installed (registration does not import pymunk).
"""

from ldmg.flow import FlowConfig, GuidedFlowSampler
from ldmg.guidance import (
    DNG,
    LDMG,
    RULES,
    Additive,
    GuidanceRule,
    LDMGInflow,
    PerpNeg,
    Positive,
    additive,
    ldmg,
    make_rule,
    perp_neg,
    positive,
)
from ldmg.sampler import GuidanceConfig, GuidedDDIMSampler
from ldmg.schedule import NoiseScheduleConfig
from ldmg.scorers import ClassifierScorer, LatentDynamicsScorer, Scores

__version__ = "0.1.0"

__all__ = [
    "DNG",
    "LDMG",
    "RULES",
    "Additive",
    "ClassifierScorer",
    "FlowConfig",
    "GuidanceConfig",
    "GuidanceRule",
    "GuidedDDIMSampler",
    "GuidedFlowSampler",
    "LDMGInflow",
    "LatentDynamicsScorer",
    "NoiseScheduleConfig",
    "PerpNeg",
    "Positive",
    "Scores",
    "__version__",
    "additive",
    "ldmg",
    "make_rule",
    "perp_neg",
    "positive",
]


def _register() -> None:
    try:
        from ldmg.cubes import register_envs
    except ImportError:  # the bench extra is not installed
        return
    register_envs()


_register()
