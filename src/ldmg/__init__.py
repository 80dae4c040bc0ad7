"""ldmg: steer a pretrained diffusion policy at inference time.

The library (``ldmg.guidance``, ``ldmg.scorers``, ``ldmg.sampler``, ``ldmg.schedule``,
``ldmg.perturb``) needs only torch and diffusers. The benchmarks live in ``ldmg.benchmarks``
(the ``bench`` and ``calvin`` extras), the studies in ``ldmg.studies``, speed measurements in
``ldmg.bench``, LeRobot in ``ldmg.integrations.lerobot``. Importing ``ldmg`` has no side
effects: the gymnasium ids are registered when their benchmark package is imported.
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
